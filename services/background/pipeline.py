"""The background stage: ``schema.Scan`` (+ ``schema.Odom``, ``schema.Verified``) in, ``schema.Moving`` out.

Per scan k (paper section I.B–C):

1. the odometry pose of the laser at the scan stamp: ``Scan.odom`` if the scan carries it, else the
   buffered ``Odom`` at that stamp, else interpolated between the two buffered Odoms around it (at most
   ``odom_max_gap_s`` apart); none of these: the step runs on ICP alone (``odom_source = "icp_only"``) from
   a constant-velocity guess (the previous step's motion);
2. the frame-to-frame motion Δ_k (pose of laser k in laser k-1): the odometry motion
   ``odom_{k-1}⁻¹ ⊕ odom_k`` (eq. 1) as initial guess, refined by kiss-icp (``registration.py``); a poor
   ICP match falls back to the guess (``icp_fallback``);
3. attenuation (eq. 2–6) with that Δ_k and the occlusion freeze from the ``Verified`` of scan k-1 (and of
   the scans before it, up to ``freeze_hold_frames``); the occluded spans are kept as bearings in the odometry
   frame and put back into beams by the current heading, so the freeze follows a turning observer;
4. the pose of eq. 5: ``pose_k = pose_{k-1} ⊕ Δ_k`` — the odometry pose corrected, step by step, by the
   ICP refinement of each frame-to-frame motion. ``pose_0`` (and the pose right after a map reset) is the
   odometry pose of that scan, or, with no odometry, the last pose (the origin at start). ``Moving.pose`` is
   this pose and ``Moving.points`` are the moving beams in its frame. ``Moving.pose_sigma`` says how well Δ_k
   is known, by where it came from (ICP, odometry, or the constant-velocity guess;
   ``background.pose_uncertainty``): the tracker uses it to tell a target's motion from the apparent motion
   that pose errors give static structure.

Resets (the map starts again from the scan, nothing moving): the first scan, a change of beam count or
geometry, and a stamp earlier than the previous scan's. ``diagnostics["reset"]`` names the reason.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import schema
from common.config import MotionSigma, OdometryParams, Params
from common.geometry import compose, relative, wrap_angle
from services.background.attenuation import (
    BackgroundMap,
    attenuate_background,
    beam_bearings,
    initialise_background,
    moving_points,
    occlusion_mask,
    returns_mask,
)
from services.background.registration import FrameRegistration
from services.background.scan_filters import fill_dropouts, veiling_points
from services.background.surfaces import complete_verified

F64 = NDArray[np.float64]

ODOM_SOURCES = ("odom", "interpolated", "icp_only")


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
        if not all(math.isfinite(float(v)) for v in (stamp, *pose)):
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
        """The odometry pose at ``stamp`` and how it was found ("odom", "interpolated" or "icp_only")."""
        if math.isfinite(stamp):
            self._paired = stamp
        if not self._stamps:
            return None, "icp_only"
        t = np.asarray(self._stamps)
        i = int(np.searchsorted(t, stamp))
        for j in (i - 1, i):
            if 0 <= j < len(t) and abs(t[j] - stamp) <= self.config.match_s:
                return self._poses[j].copy(), "odom"
        if 0 < i < len(t) and t[i] - t[i - 1] <= self.config.max_gap_s:
            a, b = self._poses[i - 1], self._poses[i]
            f = (stamp - t[i - 1]) / (t[i] - t[i - 1])
            dth = float(wrap_angle(b[2] - a[2]))
            return np.array([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]),
                             float(wrap_angle(a[2] + f * dth))]), "interpolated"
        return None, "icp_only"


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
        self.odom_sources: Counter[str] = Counter()
        self._last_stamp = -math.inf
        self._last_seq: int | None = None
        self._last_odom: F64 | None = None
        self._last_delta = np.zeros(3)
        self._verified: tuple[int, NDArray[np.int32]] | None = None
        #: (scan_seq, first and last occluded bearing (n_spans, 2) in the odometry frame) of recent Verifieds
        self._occluded: list[tuple[int, F64]] = []
        self._headings: dict[int, float] = {}  # pose heading θ of recent scans, by seq
        self._keyframe_pose = np.zeros(3)  # pose of the registration's reference scan
        self._keyframe_age = 0  # scans since it was taken (0: it is the previous scan)

    # ---- inputs

    def on_odom(self, msg: schema.Odom) -> None:
        """Buffer an odometry pose (paired with scans by stamp)."""
        self.odometry.add(msg.stamp, np.array([msg.x, msg.y, msg.theta], dtype=float))

    def on_verified(self, msg: schema.Verified) -> None:
        """Keep the occluded beam spans of scan ``scan_seq``; they freeze weights on the next scan."""
        schema.check_bounds(msg, self.params.limits)
        spans = np.asarray(msg.occluded, dtype=np.int32).reshape(-1, 2)
        self._verified = (int(msg.scan_seq), spans)
        theta = self._headings.get(int(msg.scan_seq))
        if theta is not None and self.map is not None and spans.shape[0]:
            bearings = self.map.angle_min + self.map.angle_increment * spans.astype(np.float64) + theta
            self._occluded = [o for o in self._occluded if o[0] != int(msg.scan_seq)]
            self._occluded.append((int(msg.scan_seq), bearings))

    def _frozen_mask(self, n: int, theta: float) -> NDArray[np.bool_] | None:
        """Bins of this scan (heading ``theta``) occluded by the verified targets of the last
        ``freeze_hold_frames`` scans (eq. 6)."""
        assert self.map is not None and self._last_seq is not None
        first = self._last_seq - max(self.config.verified.freeze_hold_frames, 1) + 1
        self._occluded = [o for o in self._occluded if o[0] >= first]
        if not self._occluded:
            return None
        bearings = np.concatenate([o[1] for o in self._occluded])
        inc = self.map.angle_increment
        mid = self.map.angle_min + 0.5 * inc * (n - 1)
        rel = np.asarray(wrap_angle(bearings - theta - mid)) + mid
        idx = np.rint((rel - self.map.angle_min) / inc).astype(np.int64)
        return occlusion_mask(np.sort(idx, axis=1), n)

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
        self._verified = None
        self._occluded = []
        self._headings = {}

    def on_scan(self, msg: schema.Scan) -> schema.Moving:
        """Attenuate the background of one scan and return its moving points (eq. 5)."""
        schema.check_bounds(msg, self.params.limits)  # LimitError before any work
        c = self.config
        ranges = np.asarray(msg.ranges, dtype=np.float64)
        n = int(ranges.shape[0])
        if n < 2 or not (math.isfinite(msg.angle_min) and math.isfinite(msg.angle_increment)
                         and msg.angle_increment != 0.0 and abs(msg.angle_increment) * (n - 1) <= 2 * math.pi):
            return self._unusable(msg)
        # the nearer of the configured limit and the scan's own: a no return of a 5.6 m scanner is free space
        # to 5.6 m, not to the tree's limit (else every surface coming into its range is nearer than that)
        max_range = min(self.max_range_m, msg.range_max) if msg.range_max > 0 else self.max_range_m
        valid = returns_mask(ranges, max_range)
        veil = None
        if c.veil.enabled:  # mixed pixels at depth edges say nothing (scan_filters.py)
            veil = veiling_points(np.where(valid, ranges, np.nan), msg.angle_increment, c.veil.min_angle_deg,
                                  c.veil.window)
            valid &= ~veil
        bearings = beam_bearings(n, msg.angle_min, msg.angle_increment)
        points = np.stack([ranges[valid] * np.cos(bearings[valid]), ranges[valid] * np.sin(bearings[valid])],
                          axis=-1)
        clean = np.where(valid, ranges, np.nan)  # the scan's own range_max applies too
        odom, source = self._scan_odometry(msg)
        self.odom_sources[source] += 1
        diag: dict[str, Any] = {"odom_source": source, "reset": "", "inliers": math.nan, "residual": math.nan,
                                "icp_reason": "", "valid": int(valid.sum())}
        icp_used = icp_fallback = False
        pose_sigma = np.zeros(2)

        reason = self._reset_reason(msg, n, max_range)
        if reason:
            if reason != "first_scan":
                self.resets += 1
            self.reset()
            # a veiling point starts its bin (as no return it would read as free space to the range limit,
            # and the surface seen there next as moving)
            first = clean if veil is None else np.where(valid | veil, ranges, np.nan)
            self.map = initialise_background(first, msg.angle_min, msg.angle_increment, max_range, c)
            if odom is not None:
                self.pose = odom.copy()
            self.registration.set_reference(points)
            self._keyframe_pose, self._keyframe_age = self.pose.copy(), 0
            moving = np.zeros(n, dtype=bool)
            diag["reset"] = reason
        else:
            assert self.map is not None
            from_odom = odom is not None and self._last_odom is not None
            guess = (relative(self._last_odom, odom) if from_odom  # type: ignore[arg-type]
                     else c.registration.velocity_guess * self._last_delta)
            src = points
            if c.registration.static_only:
                # the targets verified lately, where the guess puts them, are not registered
                held = self._frozen_mask(n, float(compose(self.pose, guess)[2]))
                src = points if held is None else points[~held[valid]]
            # against a keyframe older than the previous scan, the guess and the result are poses in its frame
            kf = self._keyframe_pose if self._keyframe_age > 0 else None
            reg = self.registration.align(src, guess if kf is None else relative(kf, compose(self.pose, guess)),
                                          guess_from_odometry=from_odom)
            delta = reg.delta if kf is None else relative(self.pose, compose(kf, reg.delta))
            icp_used, icp_fallback = reg.icp_used, reg.fallback
            pose_sigma = motion_sigma(delta, c.pose_uncertainty.icp if icp_used
                                      else c.pose_uncertainty.odometry if from_odom
                                      else c.pose_uncertainty.constant_velocity)
            self.icp_fallbacks += int(icp_fallback)
            diag.update(inliers=reg.inliers, residual=reg.residual, icp_reason=reg.reason,
                        guess="odom" if from_odom else "constant_velocity")
            new_pose = compose(self.pose, delta)
            frozen = self._frozen_mask(n, float(new_pose[2]))
            seen = clean
            if c.free_space.dropout_gap_m > 0.0:
                seen = fill_dropouts(clean, bearings, c.free_space.dropout_gap_m)
            self.map, result = attenuate_background(self.map, seen, delta, c, frozen, veil)
            result.moving &= valid  # a filled dropout is no return: nothing there can be moving
            moving = complete_verified(result.moving, clean, bearings, frozen, c.surface.gap_m,
                                       c.verified.completion_radius_m, c.surface.max_extent_m, c.surface.jump_m)
            diag["completed"] = int(moving.sum() - result.moving.sum())
            diag.update(result.counts)
            self._keep_keyframe(new_pose, reg.inliers, points, valid, moving, frozen)
            self.pose = new_pose
            self._last_delta = delta
        self._last_odom = odom
        self._last_stamp = msg.stamp
        self._last_seq = msg.seq
        self._verified = None
        self._headings[int(msg.seq)] = float(self.pose[2])
        if len(self._headings) > max(c.verified.freeze_hold_frames, 1) + 4:
            del self._headings[min(self._headings)]
        pts, beams = moving_points(ranges, bearings, moving, self.pose)
        diag.update(moving=int(beams.size), resets=self.resets, icp_fallbacks=self.icp_fallbacks)
        return schema.Moving(
            robot=msg.robot, seq=msg.seq, stamp=msg.stamp, scan_seq=msg.seq,
            ranges=np.asarray(msg.ranges, dtype=np.float32), angle_min=msg.angle_min,
            angle_increment=msg.angle_increment, moving=moving, points=pts, beams=beams,
            pose=self.pose.copy(), icp_used=icp_used, icp_fallback=icp_fallback,
            diagnostics={k: _plain(v) for k, v in diag.items()}, pose_sigma=pose_sigma,
        )


    def _keep_keyframe(self, pose: F64, inliers: float, points: F64, valid: NDArray[np.bool_],
                       moving: NDArray[np.bool_], frozen: NDArray[np.bool_] | None) -> None:
        """Make this scan the registration's reference, unless the keyframe is still close (in pose, time and
        overlap: ``background.registration.keyframe_*``). The reference holds every return, or with
        ``static_only`` the beams neither moving nor of a verified target."""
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
        if rc.static_only:
            static = valid & ~moving & (~frozen if frozen is not None else True)
            ref = points[static[valid]]
        self.registration.set_reference(ref)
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


def motion_sigma(delta: F64, model: MotionSigma) -> F64:
    """One σ of a frame-to-frame motion ``delta`` (x, y, θ) estimated by ``model``'s source: (m, rad)."""
    return np.array([model.floor_m + model.fraction * math.hypot(float(delta[0]), float(delta[1])),
                     math.radians(model.floor_deg) + model.fraction_rot * abs(float(delta[2]))])


def _plain(v: Any) -> Any:
    """Diagnostics travel in msgpack: plain floats/ints/strings (NaN and inf stay floats)."""
    if isinstance(v, np.generic):
        return v.item()
    return v
