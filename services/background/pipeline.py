"""The background stage: ``schema.Scan`` (+ ``schema.Odom``, ``schema.Verified``) in, ``schema.Moving`` out.

Per scan k (paper section I.B–C):

1. the odometry pose of the laser at the scan stamp: ``Scan.odom`` if the scan carries it, else the
   buffered ``Odom`` at that stamp, else interpolated between the two buffered Odoms around it (at most
   ``odom_max_gap_s`` apart); none of these: the step runs on ICP alone (``odom_source = "icp_only"``) from
   a constant-velocity guess (the previous step's motion);
2. the frame-to-frame motion Δ_k (pose of laser k in laser k-1): the odometry motion
   ``odom_{k-1}⁻¹ ⊕ odom_k`` (eq. 1) as initial guess, refined by kiss-icp (``registration.py``); a poor
   ICP match falls back to the guess (``icp_fallback``). A scan without odometry registers without the
   recent verified targets (``registration.static_only_without_odometry``): nothing else holds ICP to the
   world when people drag it;
3. attenuation (eq. 2–6) with that Δ_k, veiling points and returns attached to the robot (its body, seen
   at the same range scan after scan while it moves; ``background.attached``) never moving, and the
   occlusion freeze from the ``Verified`` of scan k-1 (and of the scans before it, up to
   ``freeze_hold_frames``); the occluded spans are kept as bearings in the odometry
   frame and put back into beams by the current heading, so the freeze follows a turning observer; with
   ``background.static_memory.enabled``, moving beams on structure that recent scans held static in the
   world frame are not moving (static_memory.py; with ``veto_births`` they stay moving and are marked,
   ``Moving.on_structure``, for the tracker; the returns of the tracker's tracks, ``Verified.tracked``, are
   not remembered);
4. the pose of eq. 5: ``pose_k = pose_{k-1} ⊕ Δ_k`` — the odometry pose corrected, step by step, by the
   ICP refinement of each frame-to-frame motion. ``pose_0`` (and the pose right after a map reset) is the
   odometry pose of that scan, or, with no odometry, the last pose (the origin at start). ``Moving.pose`` is
   this pose and ``Moving.points`` are the moving beams in its frame. ``Moving.pose_sigma`` says how well Δ_k
   is known, by where it came from (ICP, odometry, or the constant-velocity guess;
   ``background.pose_uncertainty``): the tracker uses it to tell a target's motion from the apparent motion
   that pose errors give static structure.

A duplicated or late scan (by ``Scan.seq``: common/scan_order.py) is dropped before anything, counted
(``order.stats``), and gives no output (``on_scan`` returns None): the map, the pose and the odometry
pairing are untouched. Resets (the map starts again from the scan, nothing moving): the first scan, a change
of beam count or geometry, and a stamp earlier than the previous scan's in a scan that is not late by its
seq (a clock set back). ``diagnostics["reset"]`` names the reason.
"""

from __future__ import annotations

import bisect
import math
from collections import Counter
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import schema
from common.config import BackgroundParams, MotionSigma, OdometryParams, Params
from common.geometry import column_pairs, compose, relative, wrap_angle
from common.scan_order import DROPPED, RESTART, ScanOrder
from common.scan_rate import ScanRate, scaled_count
from services.background.attenuation import (
    BackgroundMap,
    FrameResult,
    attenuate_background,
    beam_trig,
    initialise_background,
    moving_points,
    occlusion_mask,
    returns_mask,
)
from services.background.deskew import beam_ages, beam_poses, beam_time_s, bin_motion
from services.background.registration import FrameRegistration, RegistrationResult
from services.background.scan_filters import attached_returns, fill_dropouts, veiling_points
from services.background.static_memory import StaticMemory, memory_acts, veto_static
from services.background.surfaces import complete_verified

F64 = NDArray[np.float64]

ODOM_SOURCES = ("odom", "interpolated", "extrapolated", "icp_only")
#: Odometry is extrapolated with its velocity over at least this long (OdometryBuffer.pose_at).
EXTRAPOLATION_BASELINE_S = 0.1


class OdometryBuffer:
    """Recent odometry poses by stamp; gives the pose at a scan stamp (exact or interpolated).

    It keeps ``buffer_s`` of odometry before the last scan it paired (not before the newest odometry; all
    of it before the first scan): when scans queue up behind odometry (a burst, a slow driver), the poses
    they need are still there. At most ``max_poses`` are kept (the oldest go first, counted in
    ``dropped``)."""

    def __init__(self, config: OdometryParams, max_poses: int = 100_000) -> None:
        self.config, self.max_poses = config, max_poses
        self._stamps: list[float] = []
        self._poses: list[F64] = []
        self._paired = -math.inf  # stamp of the last scan paired (none yet: everything is kept)
        self.dropped = 0

    def clear(self) -> None:
        self._stamps.clear()
        self._poses.clear()
        self._paired = -math.inf

    @property
    def latest_stamp(self) -> float:
        return self._stamps[-1] if self._stamps else -math.inf

    def add(self, stamp: float, pose: F64) -> None:
        if not all(map(math.isfinite, (stamp, *pose))):
            return
        if self._stamps and stamp < self._stamps[-1]:
            self.clear()  # odometry went back in time (a replay restarted): the old history is void
        if self._stamps and stamp == self._stamps[-1]:
            self._poses[-1] = np.asarray(pose, dtype=float)
            return
        self._stamps.append(float(stamp))
        self._poses.append(np.asarray(pose, dtype=float))
        cut = min(stamp, self._paired) - self.config.buffer_s
        drop = 0
        while drop < len(self._stamps) - 2 and self._stamps[drop] < cut:
            drop += 1
        over = len(self._stamps) - drop - self.max_poses
        if over > 0:
            self.dropped += over
            drop += over
        if drop:
            del self._stamps[:drop], self._poses[:drop]

    def pose_at(self, stamp: float) -> tuple[F64 | None, str]:
        """The odometry pose at ``stamp`` and how it was found ("odom", "interpolated", "extrapolated" or
        "icp_only"). Past the newest Odom by at most ``extrapolate_s`` (odometry that arrives late, or at a
        lower rate than the scans), the motion of the last 0.1 s or more of Odoms is carried on at constant
        velocity: a guess for ICP to refine, better than none."""
        if math.isfinite(stamp):
            self._paired = stamp
        if not self._stamps:
            return None, "icp_only"
        # the stamps (Python floats, finite and increasing: add) searched by bisect on the list, np.searchsorted's
        # index on their array (a NaN stamp sorts after all); the arithmetic in doubles, as on that array's
        t, stamp_ = self._stamps, float(stamp)
        i = bisect.bisect_left(t, stamp_) if not math.isnan(stamp_) else len(t)
        for j in (i - 1, i):
            if 0 <= j < len(t) and abs(t[j] - stamp_) <= self.config.match_s:
                return self._poses[j].copy(), "odom"
        if 0 < i < len(t) and t[i] - t[i - 1] <= self.config.max_gap_s:
            a, b = self._poses[i - 1], self._poses[i]
            f = (stamp_ - t[i - 1]) / (t[i] - t[i - 1])
            dth = float(wrap_angle(b[2] - a[2]))
            return np.array([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]),
                             float(wrap_angle(a[2] + f * dth))]), "interpolated"
        if i < len(t) or not stamp_ - t[-1] <= self.config.extrapolate_s:  # NaN stamps too
            return None, "icp_only"
        # the velocity over at least EXTRAPOLATION_BASELINE_S: two Odoms of a 50 Hz stream 20 ms apart carry
        # their noise into the velocity, multiplied by how far past them the scan is
        j = max(bisect.bisect_right(t, t[-1] - EXTRAPOLATION_BASELINE_S) - 1, 0)
        if not 0.0 < t[-1] - t[j] <= self.config.max_gap_s:
            return None, "icp_only"
        f = (stamp_ - t[-1]) / (t[-1] - t[j])
        # the step from Odom j to the newest, in the newest's frame, carried on f times (a constant twist, to
        # first order)
        return compose(self._poses[-1], f * relative(self._poses[j], self._poses[-1])), "extrapolated"


@dataclass
class ScanReading:
    """One scan as the stage reads it (BackgroundStage._read)."""

    ranges: F64  # (n,) as received
    n: int
    bearings: F64
    max_range: float  # the nearer of the tree's limit and the scan's range_max
    valid: NDArray[np.bool_]  # beams with a return
    veil: NDArray[np.bool_] | None  # veiling points (None: the filter is off)
    registered: NDArray[np.bool_]  # the beams ICP registers
    points: F64  # (m, 2) their points in the laser frame
    clean: F64  # (n,) ranges, NaN for no return
    trig: tuple[F64, F64]  # cos and sin of the bearings (read-only, shared by the scans of one geometry)


class BackgroundStage:
    """Stationary background attenuation as a pipeline stage (docs/architecture.md, the stage interface)."""

    def __init__(self, params: Params | None = None) -> None:
        self.params = params or Params()
        self.config = self.params.background
        self.max_range_m = self.params.scanner.max_range_m  # section I.A: readings beyond are ignored
        self.odometry = OdometryBuffer(self.config.odometry, self.params.limits.max_odometry)
        self.registration = FrameRegistration(self.config.registration)
        self.map: BackgroundMap | None = None
        self.pose = np.zeros(3)
        self.resets = 0
        self.icp_fallbacks = 0
        self.icp_retries = 0  # scans registered from the last motion after ICP from odometry failed
        self.odometry_jumps = 0  # odometry steps beyond registration.odometry_max_*, registered without odometry
        self.odom_sources: Counter[str] = Counter()
        self._last_stamp = -math.inf
        self._dt = math.nan  # stamp of this scan minus the previous one's
        self._scan_rate = ScanRate()  # for the time base (at_scan_rate)
        self._last_seq: int | None = None
        self.order = ScanOrder(self.params.limits.max_late_frames)
        self._last_odom: F64 | None = None
        self._last_delta = np.zeros(3)
        self._last_dt = math.nan  # seconds of the frame Δ_{k-1} (NaN: none since the map started)
        #: squared error (m², rad²) of the constant-velocity guess on the recent frames whose ICP it started
        #: (no odometry): what a frame left on that guess is measured by (``pose_uncertainty.guess_window``)
        self._guess_errors: list[tuple[float, float]] = []
        self._verified: tuple[int, NDArray[np.int32]] | None = None
        #: (scan_seq, first and last occluded bearing (n_spans, 2) in the odometry frame, per span: its track
        #: travelled ``free_range_min_travel_m``) of recent Verifieds
        self._occluded: list[tuple[int, F64, NDArray[np.bool_]]] = []
        self._headings: dict[int, float] = {}  # pose heading θ of recent scans, by seq
        self._keyframe_pose = np.zeros(3)  # pose of the registration's reference scan
        self._keyframe_age = 0  # scans since it was taken (0: it is the previous scan)
        self.last_frame: FrameResult | None = None  # what eq. 2–6 found in the last scan (diagnostics)
        #: clean ranges of the last scans and the laser's motion (translation m, |rotation| rad) into each
        self._recent: list[F64] = []
        self._recent_motion: list[tuple[float, float]] = []
        self._register_static = self.config.registration.static_only  # this scan registers static beams only
        self._attached_range: F64 | None = None  # per beam: the range it was found attached at (NaN: not)
        self.static_memory = StaticMemory(self.config.static_memory)  # static_memory.py (used when enabled)
        #: the latest Verified's track positions that the static memory leaves out (``_tracked_of``); None:
        #: none known
        self._tracked: F64 | None = None

    # ---- inputs

    def on_odom(self, msg: schema.Odom) -> None:
        """Buffer an odometry pose (paired with scans by stamp)."""
        self.odometry.add(msg.stamp, np.array([msg.x, msg.y, msg.theta], dtype=float))

    def on_verified(self, msg: schema.Verified) -> None:
        """Keep the occluded beam spans of scan ``scan_seq``; they freeze weights on the next scan."""
        schema.check_bounds(msg, self.params.limits)
        spans = np.asarray(msg.occluded, dtype=np.int32).reshape(-1, 2)
        self._verified = (int(msg.scan_seq), spans)
        self._tracked = self._tracked_of(msg)
        theta = self._headings.get(int(msg.scan_seq))
        if theta is not None and self.map is not None and spans.shape[0]:
            bearings = self.map.angle_min + self.map.angle_increment * spans.astype(np.float64) + theta
            travelled = (np.zeros(0) if msg.travelled is None else np.asarray(msg.travelled, dtype=np.float64))
            proved = (travelled >= self.config.verified.free_range_min_travel_m if travelled.shape[0] == spans.shape[0]
                      else np.zeros(spans.shape[0], dtype=bool))
            self._occluded = [o for o in self._occluded if o[0] != int(msg.scan_seq)]
            self._occluded.append((int(msg.scan_seq), bearings, proved))

    def _tracked_of(self, msg: schema.Verified) -> F64 | None:
        """``Verified.tracked`` as the static memory takes it: the tracks resuming a lost one, the proved and
        the lost ones, and the others once they travelled ``static_memory.track_min_travel_m`` (None: absent,
        an old-form message)."""
        if msg.tracked is None:
            return None
        xy = np.asarray(msg.tracked, dtype=np.float64).reshape(-1, 2)
        k = xy.shape[0]
        kind = np.asarray(msg.tracked_kind if msg.tracked_kind is not None else (), dtype=np.int8).reshape(-1)
        travel = np.asarray(msg.tracked_travelled if msg.tracked_travelled is not None else (),
                            dtype=np.float64).reshape(-1)
        kind = kind if kind.shape[0] == k else np.full(k, schema.TRACK_TENTATIVE, np.int8)
        travel = travel if travel.shape[0] == k else np.zeros(k)
        # np.isin(kind, (RESUMING, PROVED, LOST)) by one comparison each (isin sorts: several times slower)
        surely = (kind == schema.TRACK_RESUMING) | (kind == schema.TRACK_PROVED) | (kind == schema.TRACK_LOST)
        return xy[surely | (travel >= self.config.static_memory.track_min_travel_m)]

    def _frozen_mask(self, n: int, theta: float, proved: bool = False) -> NDArray[np.bool_] | None:
        """Bins of this scan (heading ``theta``) occluded by the verified targets of the last
        ``freeze_hold_frames`` scans (eq. 6); with ``proved``, only by those whose track travelled
        ``free_range_min_travel_m`` (the last free range, attenuation.py)."""
        assert self.map is not None and self._last_seq is not None
        first = self._last_seq - max(self.config.verified.freeze_hold_frames, 1) + 1
        self._occluded = [o for o in self._occluded if o[0] >= first]
        spans = [o[1][o[2]] if proved else o[1] for o in self._occluded]
        if not any(s.shape[0] for s in spans):
            return None
        bearings = np.concatenate(spans)
        inc = self.map.angle_increment
        mid = self.map.angle_min + 0.5 * inc * (n - 1)
        rel = np.asarray(wrap_angle(bearings - theta - mid)) + mid
        idx = np.rint((rel - self.map.angle_min) / inc).astype(np.int64)
        idx.sort(axis=1)  # in place: np.sort's copy, without it
        return occlusion_mask(idx, n)

    # ---- the frame

    def _scan_odometry(self, msg: schema.Scan) -> tuple[F64 | None, str]:
        if msg.odom is not None and np.all(np.isfinite(msg.odom)):
            return np.asarray(msg.odom, dtype=float).copy(), "odom"
        return self.odometry.pose_at(msg.stamp)

    def _reset_reason(self, msg: schema.Scan, n: int, max_range: float) -> str:
        if self.map is None:
            return "first_scan"
        if not self.map.same_geometry(n, msg.angle_min, msg.angle_increment, max_range,
                                      self.config.geometry_tol):
            return "geometry"
        if msg.stamp < self._last_stamp:
            return "time_backwards"
        return ""

    def reset(self) -> None:
        """Forget the map (the next scan starts a new one)."""
        self.map = None
        self.registration.reset()
        self._last_odom = None
        self._last_delta = np.zeros(3)
        self._last_dt = math.nan
        self._guess_errors = []
        self._verified = None
        self._occluded = []
        self._headings = {}
        self._recent, self._recent_motion, self._attached_range = [], [], None
        self.static_memory.clear()
        self._tracked = None

    def _renumber(self, d: int) -> None:
        """The driver numbers scans anew (restart, wrap): what is kept by scan seq follows (scan_order.py)."""
        if self._last_seq is not None:
            self._last_seq += d
        if self._verified is not None:
            self._verified = (self._verified[0] + d, self._verified[1])
        self._occluded = [(k + d, b, p) for k, b, p in self._occluded]
        self._headings = {k + d: th for k, th in self._headings.items()}

    def on_scan(self, msg: schema.Scan) -> schema.Moving | None:
        """Attenuate the background of one scan and return its moving points (eq. 5): read the scan, pair
        it with odometry, register it, attenuate the background (eq. 2–6) and complete the verified
        targets' surfaces. None for a duplicated or late scan (dropped, counted in ``order``)."""
        schema.check_bounds(msg, self.params.limits)  # LimitError before any work
        verdict = self.order.admit(msg.seq, msg.stamp)
        if verdict in DROPPED:
            return None
        if verdict == RESTART:
            self._renumber(self.order.shift)
        scan = self._read(msg)
        if scan is None:
            return self._unusable(msg)
        odom, source = self._scan_odometry(msg)
        self.odom_sources[source] += 1
        diag: dict[str, Any] = {"odom_source": source, "reset": "", "inliers": math.nan, "residual": math.nan,
                                "icp_reason": "", "valid": int(np.count_nonzero(scan.valid))}
        reason = self._reset_reason(msg, scan.n, scan.max_range)
        beam_pose = None
        on_structure = None  # the static memory's marks (veto_births)
        if reason:
            moving, reg, pose_sigma = self._start_map(msg, scan, odom, reason), None, np.zeros(2)
            diag["reset"] = reason
        else:
            self._dt = float(msg.stamp - self._last_stamp)
            self._follow_scan_rate()
            timing = self._timing(msg, scan.n)
            delta, reg, pose_sigma = self._register(scan, odom, diag)
            new_pose = compose(self.pose, delta)
            frozen = self._frozen_mask(scan.n, float(new_pose[2]))
            never = self._never_moving(scan, delta, frozen, diag)
            sm = self.config.static_memory
            proved_frozen = (self._frozen_mask(scan.n, float(new_pose[2]), proved=True)
                             if self.config.verified.free_range_frames > 0 or (sm.enabled and sm.proved_only)
                             else None)
            proved = None
            if self.config.verified.free_range_frames > 0:  # none proved unless a Verified says so
                proved = np.zeros(scan.n, dtype=bool) if proved_frozen is None else proved_frozen
            skew = self._skew(delta, timing)
            moving = self._attenuate(scan, delta, frozen, never, diag, proved,
                                     None if skew is None else skew[0])
            beam_pose = None if skew is None else skew[1]
            if sm.enabled and not memory_acts(sm.requires, diag.get("guess") == "odom", reg.icp_used):
                # without odometry nothing anchors the world frame: ICP alone registers what moves with the
                # robot (a followed person) as static, the constant-velocity guess places the scan with its error
                self.static_memory.clear()
            elif sm.enabled:  # moving beams on structure seen static lately are not
                own = proved_frozen if sm.proved_only else frozen
                moving, marked, diag["static_memory"] = veto_static(
                    self.static_memory, scan.clean, scan.bearings, new_pose, moving, scan.valid, own, never,
                    pose_sigma, msg.stamp, self.params.classifier.clustering.break_distance_m,
                    self._tracked if sm.track_margin_m > 0.0 else None)
                if sm.veto_births:
                    on_structure = marked
            self._keep_keyframe(new_pose, reg.inliers, scan.points, scan.registered, moving, frozen)
            self.pose = new_pose
            self._last_delta = delta
            self._last_dt = self._dt
        self._recent.append(scan.clean)
        del self._recent[:-self.config.attached.window]
        self._last_odom = odom
        self._last_stamp = msg.stamp
        self._last_seq = msg.seq
        self._verified = None
        self._headings[int(msg.seq)] = float(self.pose[2])
        if len(self._headings) > max(self.config.verified.freeze_hold_frames, 1) + 4:
            del self._headings[min(self._headings)]
        pts, beams = moving_points(scan.ranges, scan.bearings, moving, self.pose, beam_pose)
        diag.update(moving=int(beams.size), resets=self.resets, icp_fallbacks=self.icp_fallbacks,
                    icp_retries=self.icp_retries)
        return schema.Moving(
            robot=msg.robot, seq=msg.seq, stamp=msg.stamp, scan_seq=msg.seq,
            ranges=np.asarray(msg.ranges, dtype=np.float32), angle_min=msg.angle_min,
            angle_increment=msg.angle_increment, moving=moving, points=pts, beams=beams,
            pose=self.pose.copy(), icp_used=bool(reg and reg.icp_used), icp_fallback=bool(reg and reg.fallback),
            diagnostics={k: _plain(v) for k, v in diag.items()}, pose_sigma=pose_sigma, on_structure=on_structure,
        )

    def _read(self, msg: schema.Scan) -> ScanReading | None:
        """The scan's returns, its veiling points and the points to register (None: unusable geometry)."""
        c = self.config
        ranges = np.asarray(msg.ranges, dtype=np.float64)
        n = int(ranges.shape[0])
        if n < 2 or not (math.isfinite(msg.angle_min) and math.isfinite(msg.angle_increment)
                         and msg.angle_increment != 0.0 and abs(msg.angle_increment) * (n - 1) <= 2 * math.pi):
            return None
        # the nearer of the configured limit and the scan's own: a no return of a 5.6 m scanner is free space
        # to 5.6 m, not to the tree's limit (else every surface coming into its range is nearer than that)
        max_range = min(self.max_range_m, msg.range_max) if msg.range_max > 0 else self.max_range_m
        valid = returns_mask(ranges, max_range)
        clean = np.where(valid, ranges, np.nan)  # the scan's own range_max applies too
        # mixed pixels at depth edges are never moving, nor learned where nearer than the background
        # (scan_filters.py, attenuate_background), nor registered
        veil = (veiling_points(clean, msg.angle_increment, c.veil.min_angle_deg, c.veil.window,
                               c.veil.surface_min_points, c.veil.surface_tolerance_m)
                if c.veil.enabled else None)
        bearings, cos_b, sin_b = beam_trig(n, msg.angle_min, msg.angle_increment)
        # ICP registers surfaces: a veiling point, strung between two of them, is on neither
        registered = valid if veil is None else valid & ~veil
        r_reg = ranges[registered]
        points = column_pairs(r_reg * cos_b[registered], r_reg * sin_b[registered])
        return ScanReading(ranges, n, bearings, max_range, valid, veil, registered, points, clean, (cos_b, sin_b))

    def _start_map(self, msg: schema.Scan, scan: ScanReading, odom: F64 | None, reason: str) -> NDArray[np.bool_]:
        """A new map from this scan (first scan, new geometry, time going back); nothing is moving."""
        if reason != "first_scan":
            self.resets += 1
        self.reset()
        self.last_frame = None
        self.map = initialise_background(scan.clean, msg.angle_min, msg.angle_increment, scan.max_range,
                                         self.config)
        if odom is not None:
            self.pose = odom.copy()
        self.registration.set_reference(scan.points, self.pose)
        self._keyframe_pose, self._keyframe_age = self.pose.copy(), 0
        return np.zeros(scan.n, dtype=bool)

    def _register(self, scan: ScanReading, odom: F64 | None, diag: dict[str, Any]
                  ) -> tuple[F64, RegistrationResult, F64]:
        """Δ_k, the laser's motion since the previous scan: odometry (or the damped last motion) refined by
        ICP against the previous scan or the keyframe; with its σ (``pose_uncertainty``). Sets ``diag["guess"]``
        ("odom" or "constant_velocity"), which ``static_memory.requires`` reads."""
        c = self.config
        rc = c.registration
        from_odom = odom is not None and self._last_odom is not None
        odom_step = relative(self._last_odom, odom) if from_odom else None  # type: ignore[arg-type]
        if odom_step is not None and not self._plausible(odom_step, rc.odometry_max_speed_mps,
                                                         rc.odometry_max_turn_dps):
            # an odometry jump (a base restart, a reset frame) is not the robot's motion: this scan is
            # registered as one without odometry, and the next step is measured from the jumped odometry
            self.odometry_jumps += 1
            odom, from_odom, odom_step = None, False, None
        guess = odom_step if odom_step is not None else rc.velocity_guess * self._last_delta
        src = scan.points
        # without odometry, ICP alone holds the registration to the world: targets in the points drag it (a
        # standing robot "turns" with the people walking past), so only what the background holds static
        # is registered (a scan without odometry decides for its own source and the next reference)
        self._register_static = c.registration.static_only or (c.registration.static_only_without_odometry
                                                               and odom is None)
        if self._register_static:
            # the targets verified lately, where the guess puts them, are not registered
            held = self._frozen_mask(scan.n, float(compose(self.pose, guess)[2]))
            src = scan.points if held is None else scan.points[~held[scan.registered]]
        # against a keyframe older than the previous scan, the guess and the result are poses in its frame
        kf = self._keyframe_pose if self._keyframe_age > 0 else None
        guess_ref = guess if kf is None else relative(kf, compose(self.pose, guess))
        reg = self.registration.align(src, guess_ref, guess_from_odometry=from_odom)
        if from_odom and reg.fallback and rc.retry_from_velocity and reg.reason != "too_few_points":
            # odometry that lumps two scans' turn into one (or lags) leaves ICP from it beyond its checks: once
            # more from the last motion, kept if it passes the same checks against that guess and fits the
            # reference better than the odometry motion does
            last = relative(kf, compose(self.pose, self._last_delta)) if kf is not None else self._last_delta
            again = self.registration.align(src, last, guess_from_odometry=True)
            if again.icp_used and again.inliers > reg.inliers_guess + rc.inlier_loss:
                reg = replace(again, inliers_guess=reg.inliers_guess, reason="from_last_motion")
                self.icp_retries += 1
        delta = reg.delta if kf is None else relative(self.pose, compose(kf, reg.delta))
        if not from_odom and reg.icp_used and not self._plausible(delta, rc.max_speed_mps, rc.max_turn_dps):
            # without odometry nothing else bounds ICP: a motion faster than the robot can move is a wrong match
            reg = replace(reg, delta=guess_ref, icp_used=False, fallback=True, reason="implausible")
            delta = guess
        pose_sigma = motion_sigma(delta, c.pose_uncertainty.icp if reg.icp_used
                                  else c.pose_uncertainty.odometry if from_odom
                                  else c.pose_uncertainty.constant_velocity)
        pu = c.pose_uncertainty
        if not from_odom and reg.icp_used:  # how far this frame's own guess was from what ICP found
            err = relative(c.registration.velocity_guess * self._last_delta, delta)
            self._guess_errors.append((float(err[0] ** 2 + err[1] ** 2), float(err[2] ** 2)))
            del self._guess_errors[:-max(pu.guess_window, 1)]
        if pu.measured:
            # σ as measured on the frame: an ICP motion at least its disagreement with the guess (or its
            # residual); odometry alone its model; a constant-velocity guess (no ICP, no odometry) the RMS
            # error of that guess on the recent frames where ICP did hold (guess_sigma), or, before there
            # are guess_min_frames of them, unknown (zeros, as the tracker reads an absent σ): the
            # confirmation rule against pose error does not judge that frame
            pose_sigma = (np.maximum(pose_sigma, measured_sigma(delta, guess, reg, src, from_odom)) if reg.icp_used
                          else pose_sigma if from_odom else self.guess_sigma())
        self.icp_fallbacks += int(reg.fallback)
        diag.update(inliers=reg.inliers, residual=reg.residual, icp_reason=reg.reason,
                    guess="odom" if from_odom else "constant_velocity")
        return delta, reg, pose_sigma

    def _follow_scan_rate(self) -> None:
        """With a time base (``background.timebase_hz``), the scan counts of eq. 6 and the freeze at the scan
        rate measured (:func:`at_scan_rate`, common/scan_rate.py)."""
        base = self.params.background
        if base.timebase_hz <= 0.0:
            return
        rate = self._scan_rate.update(self._dt)
        if rate is not None:
            self.config = at_scan_rate(base, rate)

    def _plausible(self, delta: F64, max_speed_mps: float, max_turn_dps: float) -> bool:
        """Whether the motion ``delta`` over this scan's interval is within a speed and turn rate (0 = no
        bound; an interval not known: no bound), at least ``registration.min_interval_s`` long."""
        dt = max(self._dt, self.config.registration.min_interval_s) if math.isfinite(self._dt) else math.inf
        return ((max_speed_mps <= 0.0 or math.hypot(float(delta[0]), float(delta[1])) <= max_speed_mps * dt)
                and (max_turn_dps <= 0.0 or abs(float(delta[2])) <= math.radians(max_turn_dps) * dt))

    def guess_sigma(self) -> F64:
        """One σ (m, rad) of the constant-velocity guess, fitted on this run: the RMS of its error (translation,
        rotation) against ICP over the last ``pose_uncertainty.guess_window`` frames without odometry whose ICP
        held. Zeros (unknown) before ``guess_min_frames`` such frames, or with ``guess_min_frames = 0``. (The
        RMS, not a median: the frames left on the guess are the hard ones, and a median of the easy ones
        underestimates them further.)"""
        pu = self.config.pose_uncertainty
        if pu.guess_min_frames <= 0 or len(self._guess_errors) < pu.guess_min_frames:
            return np.zeros(2)
        return np.sqrt(np.asarray(self._guess_errors).mean(axis=0))

    def _never_moving(self, scan: ScanReading, delta: F64, frozen: NDArray[np.bool_] | None,
                      diag: dict[str, Any]) -> NDArray[np.bool_] | None:
        """The beams that cannot be moving: veiling points, and returns attached to the robot
        (scan_filters.py; ``background.attached``): found where a beam's range stayed the same over the last
        scans while the laser moved or turned (``delta``, the motion into this scan, included), and kept as
        long as the beam's range stays within the tolerance of the range it was found at (so a robot that
        slows down or stops does not see its own body move). A verified target is never attached: a person
        followed at a constant distance keeps its range too (``frozen``, the bins of recent verified
        targets)."""
        a = self.config.attached
        never = scan.veil
        diag["attached"] = 0
        self._recent_motion.append((math.hypot(float(delta[0]), float(delta[1])), abs(float(delta[2]))))
        del self._recent_motion[:-a.window]
        if not a.enabled:
            return never
        if self._attached_range is None or self._attached_range.shape != scan.clean.shape:
            self._attached_range = np.full(scan.n, np.nan)
        travel, turn = zip(*self._recent_motion, strict=True)  # the window's translations and rotations, in order
        if len(self._recent) >= a.window and (sum(travel) >= a.min_motion_m
                                              or sum(turn) >= math.radians(a.min_turn_deg)):
            # np.array of the list: the (window, n) rows np.stack gives, without its per-row Python steps
            found = attached_returns(np.array(self._recent), scan.clean, a.tolerance_m, a.min_fraction,
                                     a.max_range_m)
            if a.hold:
                if frozen is not None:
                    found &= ~frozen  # a verified target is not learned as the robot's body
                self._attached_range = np.where(found, np.fmax(scan.clean, self._attached_range),
                                                self._attached_range)
            else:
                self._attached_range = np.where(found, scan.clean, self._attached_range)
        with np.errstate(invalid="ignore"):
            if a.hold:  # nothing can be nearer than the body in its beam: the body, or a mixed pixel at its edge
                attached = scan.clean <= self._attached_range + a.tolerance_m  # False for NaN
            else:
                attached = np.abs(scan.clean - self._attached_range) <= a.tolerance_m
        if not a.hold:  # attached only while the beam keeps the range it was found at
            if frozen is not None:
                attached &= ~frozen
            self._attached_range = np.where(attached, self._attached_range, np.nan)
        diag["attached"] = int(np.count_nonzero(attached))
        return attached if never is None else never | attached

    def _timing(self, msg: schema.Scan, n: int) -> tuple[float, F64] | None:
        """The frame's seconds (``_dt``) and each beam's age before the last beam (deskew.py), where the beams
        of a scan are measured over its sweep (``scanner.deskew``) and there is a previous scan; else None."""
        sc = self.params.scanner
        dt = self._dt
        if not sc.deskew or not (dt > 0.0 and math.isfinite(dt)):
            return None
        return dt, beam_ages(n, beam_time_s(msg.angle_increment, sc.rate_hz), dt, reversed_order=sc.upside_down)

    def _skew(self, delta: F64, timing: tuple[float, F64] | None) -> tuple[F64 | None, F64] | None:
        """Where the beams of a scan are measured over the sweep (``timing``, :meth:`_timing`): eq. 2's
        motion per bin (None while there is no previous frame motion to compare with) and the laser pose at
        each beam's time for eq. 5. None: the scan is taken at once."""
        if timing is None:
            return None
        dt, tau = timing
        bins = (bin_motion(delta, dt, self._last_delta, self._last_dt, tau)
                if math.isfinite(self._last_dt) and self._last_dt > 0.0 else None)
        return bins, beam_poses(delta, dt, tau)

    def _attenuate(self, scan: ScanReading, delta: F64, frozen: NDArray[np.bool_] | None,
                   never: NDArray[np.bool_] | None, diag: dict[str, Any],
                   proved: NDArray[np.bool_] | None = None, bin_delta: F64 | None = None) -> NDArray[np.bool_]:
        """eq. 2–6 on the map (attenuation.py), then the verified targets' surfaces completed (surfaces.py):
        the moving beams."""
        c = self.config
        assert self.map is not None
        seen = scan.clean
        if c.free_space.dropout_gap_m > 0.0:
            seen = fill_dropouts(scan.clean, scan.bearings, c.free_space.dropout_gap_m)
        self.map, result = attenuate_background(self.map, seen, delta, c, frozen, never, proved, bin_delta)
        self.last_frame = result
        result.moving &= scan.valid  # a filled dropout is no return: nothing there can be moving
        moving = complete_verified(result.moving, scan.clean, scan.bearings, frozen, c.surface.gap_m,
                                   c.verified.completion_radius_m, c.surface.max_extent_m, c.surface.jump_m,
                                   scan.trig)
        if never is not None:
            moving &= ~never
        diag["completed"] = int(np.count_nonzero(moving)) - int(np.count_nonzero(result.moving))
        diag.update(result.counts)
        return moving

    def _keep_keyframe(self, pose: F64, inliers: float, points: F64, valid: NDArray[np.bool_],
                       moving: NDArray[np.bool_], frozen: NDArray[np.bool_] | None) -> None:
        """Make this scan the registration's reference, unless the keyframe is still close (in pose, time and
        overlap: ``background.registration.keyframe_*``). The reference holds every return, or with
        ``static_only`` (or ``static_only_without_odometry`` on a scan without odometry) the beams neither
        moving nor of a verified target."""
        rc = self.config.registration
        if not rc.enabled:
            return
        self._keyframe_age += 1
        if rc.keyframe_distance_m > 0.0:
            away = relative(self._keyframe_pose, pose)
            if (math.hypot(away[0], away[1]) < rc.keyframe_distance_m
                    and abs(away[2]) < math.radians(rc.keyframe_angle_deg)
                    and self._keyframe_age < rc.keyframe_max_frames
                    and not inliers < rc.keyframe_min_inliers):  # NaN (no ICP): keep
                return
        ref = points
        if self._register_static:
            static = valid & (~moving if rc.static_only_moving else True) & (~frozen if frozen is not None else True)
            ref = points[static[valid]]
        self.registration.set_reference(ref, pose)
        self._keyframe_pose, self._keyframe_age = pose.copy(), 0

    def _unusable(self, msg: schema.Scan) -> schema.Moving:
        """A scan whose geometry cannot be a scanner's (fewer than 2 beams, zero or non-finite increment, more
        than 360°): passed on with nothing moving; the map is left as it was."""
        n = int(np.asarray(msg.ranges).shape[0])
        return schema.Moving(
            robot=msg.robot, seq=msg.seq, stamp=msg.stamp, scan_seq=msg.seq,
            ranges=np.asarray(msg.ranges, dtype=np.float32), angle_min=msg.angle_min,
            angle_increment=msg.angle_increment, moving=np.zeros(n, dtype=bool), points=np.zeros((0, 2)),
            beams=np.zeros(0, dtype=np.int32), pose=self.pose.copy(),
            diagnostics={"reset": "", "skipped": "unusable_geometry", "resets": self.resets,
                         "icp_fallbacks": self.icp_fallbacks, "moving": 0})


def at_scan_rate(config: BackgroundParams, rate_hz: float) -> BackgroundParams:
    """``config`` at a scan rate of ``rate_hz`` (``timebase_hz`` > 0): above the time base the scan counts of
    eq. 6 (``w_init``, ``w_max``, ``w_no_return``; ``w_min`` stays the refresh threshold) and
    ``verified.freeze_hold_frames`` times rate_hz / timebase_hz, rounded half up, so that a bin's weight runs
    down and a verified target's freeze holds as long in seconds as at the time base; at or below it, and
    without a time base or a rate, ``config`` itself."""
    if config.timebase_hz <= 0.0 or not (math.isfinite(rate_hz) and rate_hz > config.timebase_hz):
        return config
    scale = rate_hz / config.timebase_hz
    a, v = config.attenuation, config.verified
    return config.model_copy(update={
        "attenuation": a.model_copy(update={"w_init": scaled_count(a.w_init, scale),
                                            "w_max": scaled_count(a.w_max, scale),
                                            "w_no_return": scaled_count(a.w_no_return, scale)}),
        "verified": v.model_copy(update={"freeze_hold_frames": scaled_count(v.freeze_hold_frames, scale)})})


def motion_sigma(delta: F64, model: MotionSigma) -> F64:
    """One σ of a frame-to-frame motion ``delta`` (x, y, θ) estimated by ``model``'s source: (m, rad)."""
    return np.array([model.floor_m + model.fraction * math.hypot(float(delta[0]), float(delta[1])),
                     math.radians(model.floor_deg) + model.fraction_rot * abs(float(delta[2]))])


def measured_sigma(delta: F64, guess: F64, reg: RegistrationResult, points: F64, from_odometry: bool) -> F64:
    """One σ of an ICP motion ``delta`` measured on the frame itself (``pose_uncertainty.measured``): with
    odometry, how far ICP and the odometry motion ``guess`` disagree (translation, rotation; two estimates
    that disagree by this much leave the better one at least this uncertain); without, ICP's own residual
    (the RMS nearest-neighbour distance of its inliers), and that over the median range of the registered
    points as a rotation."""
    if from_odometry:
        return np.array([math.hypot(float(delta[0] - guess[0]), float(delta[1] - guess[1])),
                         abs(float(wrap_angle(float(delta[2] - guess[2]))))])
    if not math.isfinite(reg.residual) or not len(points):
        return np.zeros(2)
    reach = float(np.median(np.hypot(points[:, 0], points[:, 1])))
    return np.array([reg.residual, reg.residual / max(reach, 1e-3)])


def _plain(v: Any) -> Any:
    """Diagnostics travel in msgpack: plain floats/ints/strings (NaN and inf stay floats)."""
    if isinstance(v, np.generic):
        return v.item()
    return v
