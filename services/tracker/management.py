"""Track initiation, confirmation and deletion (paper sections II and IV, after [3]).

The rules, per frame, with the window of the last N frames of each track (N: the longest window of the
confirmation rules):

- **Initiation**: a cluster whose total association probability to existing tracks Σ_t β_tm is below
  ``init_beta_max`` and that lies at least ``init_min_separation`` from every track and from every other
  new cluster (greedy, in cluster order) starts a *tentative* track: position = its centre of gravity,
  velocity 0 with standard deviation ``init_velocity_std`` (targets with small initial velocities, paper
  section V), ω = 0 with ``init_omega_std``, IMM mode probabilities μ0.
- **Detection**: a track counts a hit in a frame when P(detected) = 1 − β_t0 ≥ ``hit_beta``; its cluster
  of that frame is the one with the highest β_tm.
- **Confirmation** (a tentative track becomes confirmed, once, and stays confirmed), all of:
  1. the classifier's word on its clusters (paper section III, eq. 8; ``Clusters.evidence``): a track is
     FAMILIAR when at least ``confirmation.min_fraction`` of its hits in the window were clusters of a
     dominant category of a mature voting vector, else STATIC when that many were of categories seen on
     static structure (their verified clusters came mostly from near-static tracks, classifier/motion.py),
     else an OUTLIER when that many were of categories that verified targets voted for but that do not
     dominate, else NOVEL when that many were clusters a mature voting vector does not know (no category
     fits, or one nobody voted for: a shape never seen moving), else UNFAMILIAR (nothing is known yet: the
     first targets teach the classifier). Each kind has its own rule (``confirmation.familiar``,
     ``.unfamiliar``, ``.novel``, ``.outlier``, ``.static``), so that a shape the votes know (the robot's
     own, or the fleet's from the first frame) confirms quickly, an unknown one or one seen only on static
     structure on more evidence (a new shape is still learned on-line), and an outlier on much more or
     never. By default familiar, unfamiliar, novel and static are the same rule (graded ones cost a lone
     robot) and outlier is off. Before all of these, the fleet's word (``classifier.fleet``, other robots'
     categories only): FLEET_STATIC, FLEET_MOVING or FLEET_NOVEL when that many hits were of that kind,
     each with its rule (``confirmation.fleet_moving``: fewer hits, ``.fleet_static``: more motion); a robot
     without other robots' categories never has them, so it confirms on the rules above alone;
  2. M-of-N of that rule: at least ``m`` hits in its last ``n`` frames;
  3. speed limits: ``min_speed ≤ |v̂| ≤ max_speed``, and it moved: the distance d between the cluster it
     was born on and its cluster of this frame (measured positions, not predictions) is at least the rule's
     ``min_displacement_m``, and d / age ≥ ``min_speed``. Confirmation happens only in a frame with a hit.
     A static object (only noise, or a wall end seen from a moving robot, moves its centre of gravity
     within its own extent) does not pass 3, so the static world yields no confirmed track;
  4. its motion is not what the robot's own pose errors make a static object seem to do: d is at least
     ``pose_error_sigmas`` σ of that apparent motion, √(Σ σ_t² + r² Σ σ_θ²) summed over the frames since its
     birth, with the σ of each frame's motion estimate that the background reports (``Clusters.pose_sigma``)
     and r its distance from the laser. A robot that turns fast, or that runs on ICP alone when ICP fails,
     knows its pose poorly, and a static object far from it needs to seem to move far before it counts;
  5. its clusters were where it predicted them: the mean squared Mahalanobis distance of its hits in the
     window is at most ``max_mean_d2``. A tentative track that jumps from one object to another in its wide
     gate (clutter, a low scan rate) gathers motion without being one target. The distance is the
     pipeline's (services/tracker/measurement.py): with R = σ_z² I, plus the change of the cluster's extent
     since the track's previous cluster (``tracker.measurement.sigma_dextent``: a leg that hides behind the
     other moves the centre of gravity with the person standing still).
- **Structure** (``Clusters.on_structure``, sent only with ``background.static_memory.veto_births``):
  a cluster on static structure that the background saw static in the world frame over the last scans
  starts no tentative track, and a tentative track is not confirmed in a frame whose cluster is one
  (:func:`off_structure`); with ``structure_fraction`` below 1, a tentative track more than that fraction of
  whose hits in the window were such clusters is neither confirmed nor kept (:func:`mostly_on_structure`);
  a confirmed track keeps taking them.
- **Re-acquisition** (``reacquire``; ``reacquire.within_s = 0`` switches it off): a confirmed track that was
  deleted (its target lost in a dropout or an occlusion) after it travelled ``reacquire.min_travel_m`` from
  its birth is remembered for ``reacquire.within_s`` with its last cluster. A tentative track born within
  ``reacquire.radius_m`` of it is confirmed on the M-of-N of its rule and ``max_mean_d2`` alone, without the
  motion rules 3–4 (its target already proved that it moves: a person who stopped is not seen to move
  again), and takes the lost track's id and its birth cluster (the same target, resumed: it keeps its proof
  of motion, ``travelled``, so that a second loss is remembered and resumed again, and the standing rule and
  the background's last free range, which ask for it, hold it as they held the first;
  ``reacquire.keep_birth``). Without it a target lost while it stands is never confirmed again, and the
  background, no longer told that it is a target (eq. 6), absorbs it. With ``reacquire.predicted`` a
  tentative track is also near a lost track when it was born near the lost track's prediction: its
  estimate at deletion propagated at constant velocity to the tentative track's birth, within a gate of
  ``radius_m`` plus ``predicted_growth_mps`` per second between the two, at most ``predicted_max_m`` (a
  target that walked on behind an occluder comes out where it walked to, not where it was last seen). Such a
  track, born near the prediction and not near the last cluster, takes the lost track's id only once the
  full rules (3–4 too) confirm it, unless ``reacquire.predicted_standing`` (clutter and static structure
  where a walker was predicted must not be confirmed unmoving).
- **Deletion**: a tentative track after ``tentative_max_misses`` consecutive misses, a confirmed one after
  ``confirmed_max_misses``, or after ``standing_max_misses`` while its estimated speed is below
  ``standing_speed`` and its latest cluster is at least ``standing_min_travel_m`` from its first (a target
  that came and stopped: its prediction stays where it stands, and a short dropout must not end its track,
  since standing it is never confirmed again and the background absorbs it once it is not verified); any
  track whose position standard deviation (largest eigenvalue of the 2×2 position covariance) exceeds
  ``max_position_std``, whose state is not finite, or (tentative only) that lies within ``merge_distance`` of
  a confirmed track; of two confirmed tracks within ``merge_distance`` of each other (one target, coalesced
  tracks), the one with more consecutive misses, on a tie the younger.

- **Time base** (``timebase_hz``; 0 = off): the counts above are frames, which last as long as the scan
  interval: 4 hits of 6 and 10 misses are 0.48 s and 0.8 s at 12.5 Hz, 0.24 s and 0.4 s at 25 Hz, 1.3 s and
  2.1 s at 4.7 Hz. With a time base, the tracker measures the scan rate (the median of its recent scan
  intervals) and :func:`at_scan_rate` scales every count by that rate over ``timebase_hz`` (rounded, at
  least 1, M at most N), so that the windows and deletions keep the durations they have at the time base:
  a fast scanner asks for more hits of a tentative track (the same 0.5 s of evidence) and coasts a
  confirmed track as long in seconds. Below the time base the counts stay as given unless
  ``timebase_shorten`` says otherwise: a slow scanner's fewer frames are less evidence (4 hits are 4
  independent looks at a tentative track however long they take), so by default it keeps the frames, and
  only ``timebase_shorten = "deletion"`` (or ``"all"``) shortens its deletions (or its M-of-N too).

At most ``max_tracks`` tracks exist; initiation beyond it is refused (counted). Track ids increase from 1
and are never reused. Everything is batched over tracks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.config import CONFIRM_RULES, ConfirmationParams, ConfirmRule, ManagementParams
from common.scan_rate import scaled_count
from common.schema import FAMILIAR, FLEET_MOVING, FLEET_NOVEL, FLEET_STATIC, NOVEL, OUTLIER, STATIC, UNFAMILIAR
from services.tracker import models

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
B1 = NDArray[np.bool_]

#: Category recorded for a frame in which the track had no hit.
NO_CLUSTER = -2
#: The kinds of :func:`track_evidence` in the order they are tried: the last that holds wins.
_KIND_ORDER = np.array([NOVEL, OUTLIER, STATIC, FAMILIAR, FLEET_NOVEL, FLEET_MOVING, FLEET_STATIC], np.int8)


@dataclass
class TrackTable:
    """All tracks, one row each; x, P, μ are the IMM's mode-matched estimates."""

    ids: I64  # (T,)
    x: F64  # (T, r, 5)
    P: F64  # (T, r, 5, 5)
    mu: F64  # (T, r)
    confirmed: B1  # (T,)
    hits: B1  # (T, N) last N frames, newest last
    categories: I64  # (T, N) category of the frame's cluster, NO_CLUSTER without a hit
    evidence: NDArray[np.int8]  # (T, N) what the classifier said of that cluster (voting.py), −1 without a hit
    misses: I64  # (T,) consecutive misses
    birth: F64  # (T, 2) position at initiation
    birth_stamp: F64  # (T,)
    last_z: F64  # (T, 2) the cluster of its latest hit
    pose_var: F64  # (T, 2) Σ σ_t², Σ σ_θ² of the robot's motion estimates since its birth (m², rad²)
    meas_var: F64  # (T,) σ² per axis of its latest hit's centre of gravity (for this track: measurement.py)
    d2: F64  # (T, N) squared Mahalanobis distance of that frame's cluster, NaN without a hit
    # (T,) extent of its latest hit's cluster, and that minus the one of the hit before (m; NaN when not
    # known: the default, a table built without them)
    extent: F64 = field(default_factory=lambda: np.zeros(0))
    extent_change: F64 = field(default_factory=lambda: np.zeros(0))
    # (T, N) that frame's cluster lay on remembered static structure (Clusters.on_structure); False without a
    # hit, and everywhere in a table built without it
    structure: B1 = field(default_factory=lambda: np.zeros((0, 0), bool))

    def __post_init__(self) -> None:
        for name in ("extent", "extent_change"):
            if getattr(self, name).shape != (self.count,):
                setattr(self, name, np.full(self.count, np.nan))
        if self.structure.shape != self.hits.shape:
            self.structure = np.zeros(self.hits.shape, bool)

    @property
    def count(self) -> int:
        return int(self.ids.size)

    def select(self, keep: B1 | I64) -> TrackTable:
        if keep.dtype == bool:  # the rows once, for the 18 arrays (integer indexing is the cheaper)
            keep = keep.nonzero()[0]
        # the arrays of several dimensions by take: the rows that indexing copies, several times faster
        return TrackTable(self.ids[keep], self.x.take(keep, axis=0), self.P.take(keep, axis=0),
                          self.mu.take(keep, axis=0), self.confirmed[keep], self.hits.take(keep, axis=0),
                          self.categories.take(keep, axis=0), self.evidence.take(keep, axis=0), self.misses[keep],
                          self.birth.take(keep, axis=0), self.birth_stamp[keep], self.last_z.take(keep, axis=0),
                          self.pose_var.take(keep, axis=0), self.meas_var[keep], self.d2.take(keep, axis=0),
                          self.extent[keep], self.extent_change[keep], self.structure.take(keep, axis=0))

    def extend(self, other: TrackTable) -> TrackTable:
        c = np.concatenate
        return TrackTable(c([self.ids, other.ids]), c([self.x, other.x]), c([self.P, other.P]),
                          c([self.mu, other.mu]), c([self.confirmed, other.confirmed]), c([self.hits, other.hits]),
                          c([self.categories, other.categories]), c([self.evidence, other.evidence]),
                          c([self.misses, other.misses]), c([self.birth, other.birth]),
                          c([self.birth_stamp, other.birth_stamp]), c([self.last_z, other.last_z]),
                          c([self.pose_var, other.pose_var]), c([self.meas_var, other.meas_var]),
                          c([self.d2, other.d2]), c([self.extent, other.extent]),
                          c([self.extent_change, other.extent_change]), c([self.structure, other.structure]))


def empty_table(n_modes: int, window: int) -> TrackTable:
    d = models.STATE_DIM
    return TrackTable(np.zeros(0, np.int64), np.zeros((0, n_modes, d)), np.zeros((0, n_modes, d, d)),
                      np.zeros((0, n_modes)), np.zeros(0, bool), np.zeros((0, window), bool),
                      np.zeros((0, window), np.int64), np.zeros((0, window), np.int8), np.zeros(0, np.int64),
                      np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0),
                      np.zeros((0, window)))


@lru_cache(maxsize=16)
def _initial_covariance_one(position_std: float, velocity_std: float, omega_std: float) -> F64:
    """The (5, 5) P of :func:`initial_covariance` (read-only: shared by every call with these σ)."""
    P = np.diag([position_std**2, velocity_std**2, position_std**2, velocity_std**2, omega_std**2])
    P.flags.writeable = False
    return P


def initial_covariance(n: int, position_std: float, cfg: ManagementParams) -> F64:
    """P of a new (or reset) track, (n, 5, 5)."""
    P = _initial_covariance_one(float(position_std), float(cfg.init_velocity_std), float(cfg.init_omega_std))
    return P[None].repeat(n, axis=0)


def new_tracks(z: F64, first_id: int, stamp: float, mu0: F64, position_std: float, category: I64,
               evidence: NDArray[np.int8], cfg: ManagementParams, meas_var: F64 | None = None,
               extent: F64 | None = None) -> TrackTable:
    """Tentative tracks at measurements z (n, 2), ids first_id, first_id + 1, …; the birth frame is a hit
    (``meas_var``: the σ² of each z, default position_std²; ``extent``: its cluster's, default NaN)."""
    n, r, N = z.shape[0], mu0.size, cfg.confirmation.window
    x = np.zeros((n, models.STATE_DIM))
    x[:, models.IX], x[:, models.IY] = z[:, 0], z[:, 1]
    P = initial_covariance(n, position_std, cfg)
    hits = np.zeros((n, N), bool)
    hits[:, -1] = True
    cats = np.full((n, N), NO_CLUSTER, np.int64)
    cats[:, -1] = category
    ev = np.full((n, N), NO_CLUSTER, np.int8)
    ev[:, -1] = evidence
    return TrackTable(np.arange(first_id, first_id + n, dtype=np.int64),
                      x[:, None].repeat(r, axis=1), P[:, None].repeat(r, axis=1),
                      np.asarray(mu0, dtype=float)[None].repeat(n, axis=0), np.zeros(n, bool), hits, cats, ev,
                      np.zeros(n, np.int64), z.copy(), np.full(n, stamp), z.copy(), np.zeros((n, 2)),
                      np.full(n, position_std**2) if meas_var is None else np.asarray(meas_var, dtype=float).copy(),
                      np.full((n, N), np.nan),
                      np.full(n, np.nan) if extent is None else np.asarray(extent, dtype=float).copy())


def record_frame(table: TrackTable, hit: B1, category: I64, evidence: NDArray[np.int8], z: F64,
                 pose_sigma: F64, meas_var: F64 | None = None, d2: F64 | None = None,
                 extent: F64 | None = None, structure: B1 | None = None) -> None:
    """Shift the windows by one frame and record this frame's hits, their clusters z (T, 2) (and their
    measurement variances ``meas_var``, squared Mahalanobis distances ``d2``, extents ``extent`` and whether
    they lie on remembered structure, ``structure``) and the σ of the robot's motion estimate (2,) (in
    place)."""
    d2_now = np.full(table.count, np.nan) if d2 is None else np.where(hit, d2, np.nan)
    table.d2 = np.concatenate([table.d2[:, 1:], d2_now[:, None]], axis=1)
    table.pose_var = table.pose_var + np.asarray(pose_sigma, dtype=float) ** 2
    if meas_var is not None:
        table.meas_var = np.where(hit, meas_var, table.meas_var)
    if extent is not None:
        table.extent_change = np.where(hit, extent - table.extent, table.extent_change)
        table.extent = np.where(hit, extent, table.extent)
    table.last_z = np.where(hit[:, None], z, table.last_z)
    table.hits = np.concatenate([table.hits[:, 1:], hit[:, None]], axis=1)
    on_now = np.zeros(table.count, bool) if structure is None else hit & np.asarray(structure, dtype=bool)
    table.structure = np.concatenate([table.structure[:, 1:], on_now[:, None]], axis=1)
    table.categories = np.concatenate([table.categories[:, 1:], np.where(hit, category, NO_CLUSTER)[:, None]],
                                      axis=1)
    table.evidence = np.concatenate([table.evidence[:, 1:], np.where(hit, evidence, NO_CLUSTER)[:, None]],
                                    axis=1, dtype=np.int8)
    table.misses = np.where(hit, 0, table.misses + 1)


def track_evidence(table: TrackTable, min_fraction: float) -> NDArray[np.int8]:
    """What the classifier says of each track (T,): FAMILIAR when at least ``min_fraction`` of its hits in the
    window are familiar clusters, else STATIC, OUTLIER, NOVEL when that many are of that kind (in this
    order), else UNFAMILIAR; the fleet's kinds (FLEET_STATIC, FLEET_MOVING, FLEET_NOVEL, in this order) before
    all of them."""
    hits = np.maximum(table.hits.sum(axis=1), 1)
    # the count of each kind in every window in one comparison (T, N, K), then the last kind of _KIND_ORDER
    # that holds wins (the fleet's word after the robot's own, its static last): integer counts, so exactly
    # what one count and one comparison per kind gives
    holds = (table.evidence[:, :, None] == _KIND_ORDER).sum(axis=1) >= (min_fraction * hits)[:, None]
    last = holds.shape[1] - 1 - holds[:, ::-1].argmax(axis=1)
    return np.where(holds.any(axis=1), _KIND_ORDER[last], np.int8(UNFAMILIAR)).astype(np.int8)


def at_scan_rate(cfg: ManagementParams, rate_hz: float) -> ManagementParams:
    """The rules of ``cfg`` at a scan rate of ``rate_hz`` (module docstring, "Time base"): with
    ``cfg.timebase_hz`` > 0 every frame count (each rule's M and N, ``tentative_max_misses``,
    ``confirmed_max_misses``, ``standing_max_misses``) times rate_hz / timebase_hz, rounded half up, at least
    1, M at most N; below the time base only the counts ``timebase_shorten`` names ("none": none, the counts
    given; "confirmed": the confirmed tracks' two deletions; "deletion": the three deletions; "all");
    ``cfg`` itself without a time base or a rate."""
    if cfg.timebase_hz <= 0.0 or not (math.isfinite(rate_hz) and rate_hz > 0.0):
        return cfg
    scale = rate_hz / cfg.timebase_hz
    # below the time base (a slower scanner) only what ``timebase_shorten`` names is scaled down
    confirm_scale = scale if cfg.timebase_shorten == "all" else max(scale, 1.0)
    delete_scale = scale if cfg.timebase_shorten in ("all", "deletion") else max(scale, 1.0)
    coast_scale = scale if cfg.timebase_shorten != "none" else max(scale, 1.0)  # the confirmed tracks'

    def rule(r: ConfirmRule) -> ConfirmRule:
        n = scaled_count(r.n, confirm_scale)
        return r.model_copy(update={"n": n, "m": min(n, scaled_count(r.m, confirm_scale))})

    conf = cfg.confirmation.model_copy(update={name: rule(getattr(cfg.confirmation, name)) for name in CONFIRM_RULES})
    return cfg.model_copy(update={
        "confirmation": conf, "tentative_max_misses": scaled_count(cfg.tentative_max_misses, delete_scale),
        "confirmed_max_misses": scaled_count(cfg.confirmed_max_misses, coast_scale),
        "standing_max_misses": scaled_count(cfg.standing_max_misses, coast_scale)})


def with_window(table: TrackTable, window: int) -> TrackTable:
    """``table`` with per-frame windows (hits, categories, evidence, d2, structure) of the last ``window``
    frames: the oldest frames dropped, or frames without a hit put before the oldest (the rules' N changed
    with the scan rate, :func:`at_scan_rate`)."""
    have = table.hits.shape[1]
    if window == have:
        return table
    if window < have:
        keep = slice(have - window, None)
        return replace(table, hits=table.hits[:, keep].copy(), categories=table.categories[:, keep].copy(),
                       evidence=table.evidence[:, keep].copy(), d2=table.d2[:, keep].copy(),
                       structure=table.structure[:, keep].copy())
    pad = window - have

    def older(a: NDArray[Any], fill: Any) -> NDArray[Any]:
        return np.concatenate([np.full((a.shape[0], pad), fill, a.dtype), a], axis=1)

    return replace(table, hits=older(table.hits, False), categories=older(table.categories, NO_CLUSTER),
                   evidence=older(table.evidence, NO_CLUSTER), d2=older(table.d2, np.nan),
                   structure=older(table.structure, False))


def travelled(table: TrackTable) -> F64:
    """The distance d (T,) between each track's birth cluster and the cluster of its latest hit (measured
    positions, not predictions): confirmation rules 3–4, the standing deletion and re-acquisition."""
    d = table.last_z - table.birth  # both axes in one subtraction, the same differences
    return np.hypot(d[:, 0], d[:, 1])


def apparent_motion_sigma(table: TrackTable, laser_xy: F64) -> F64:
    """σ of the motion that the robot's pose errors since each track's birth would give a static object at
    the track's place (T,): √(Σ σ_t² + r² Σ σ_θ²), r its distance from the laser (a heading error moves what
    is seen by r·δθ)."""
    d = table.last_z - np.asarray(laser_xy, dtype=float)
    r2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]  # ((…) ** 2).sum(axis=1) of the two axes, by columns
    return np.asarray(np.sqrt(table.pose_var[:, 0] + r2 * table.pose_var[:, 1]))


@dataclass
class LostTracks:
    """Confirmed tracks deleted recently (module docstring, "Re-acquisition"): id, last cluster, when, the
    cluster it was born on (a resumed track keeps it: its proof that it moved, ``travelled``), and its
    estimated position and velocity when deleted (``reacquire.predicted``)."""

    ids: I64
    xy: F64
    stamp: F64
    birth: F64
    pos: F64 = field(default_factory=lambda: np.zeros((0, 2)))
    vel: F64 = field(default_factory=lambda: np.zeros((0, 2)))

    def __post_init__(self) -> None:
        for name in ("pos", "vel"):  # not known (a table built without them): the last cluster, standing
            if getattr(self, name).shape != (self.ids.size, 2):
                setattr(self, name, self.xy.copy() if name == "pos" else np.zeros((self.ids.size, 2)))

    @staticmethod
    def empty() -> LostTracks:
        return LostTracks(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)))

    def select(self, keep: B1) -> LostTracks:
        return LostTracks(self.ids[keep], self.xy[keep], self.stamp[keep], self.birth[keep], self.pos[keep],
                          self.vel[keep])


def remember_lost(lost: LostTracks, table: TrackTable, delete: B1, stamp: float, cfg: ManagementParams,
                  xbar: F64 | None = None) -> LostTracks:
    """``lost`` with the confirmed tracks deleted this frame for their misses added (with their combined
    estimates ``xbar`` (T, 5) when given: the prediction of ``reacquire.predicted``), and those older than
    ``reacquire.within_s`` dropped. A confirmed track deleted without misses (a duplicate of a target that
    keeps its older track), or whose last cluster was less than ``reacquire.min_travel_m`` from its first (a
    false track on static structure hops within its extent), is not lost."""
    keep = lost.stamp >= stamp - cfg.reacquire.within_s
    gone = delete & table.confirmed & (table.misses > 0)
    if np.count_nonzero(gone):
        gone &= travelled(table) >= cfg.reacquire.min_travel_m
    if not np.count_nonzero(gone):  # the usual frame: nobody lost, nothing or little forgotten
        return lost if np.count_nonzero(keep) == keep.size else lost.select(keep)
    pos = table.last_z[gone] if xbar is None else xbar[gone][:, [models.IX, models.IY]]
    vel = np.zeros_like(pos) if xbar is None else xbar[gone][:, [models.IVX, models.IVY]]
    return LostTracks(np.concatenate([lost.ids[keep], table.ids[gone]]),
                      np.concatenate([lost.xy[keep], table.last_z[gone]]),
                      np.concatenate([lost.stamp[keep], np.full(int(np.count_nonzero(gone)), stamp)]),
                      np.concatenate([lost.birth[keep], table.birth[gone]]),
                      np.concatenate([lost.pos[keep], pos]), np.concatenate([lost.vel[keep], vel]))


def lost_track_nearby(table: TrackTable, lost: LostTracks, stamp: float, cfg: ManagementParams,
                      predicted: bool | None = None) -> I64:
    """For each track (T,), the index in ``lost`` of the nearest lost track within ``reacquire.radius_m`` of
    its birth that was lost after the track was born or at most ``reacquire.within_s`` before (−1: none).
    With ``reacquire.predicted`` the lost track's prediction at the track's birth counts too, in its growing
    gate (module docstring, "Re-acquisition"); the nearer of the two, each relative to its gate, is taken.
    ``predicted`` (not None) overrides ``reacquire.predicted``."""
    rc = cfg.reacquire
    fresh = lost.stamp >= stamp - rc.within_s
    if rc.within_s <= 0.0 or table.count == 0 or not np.count_nonzero(fresh):
        return np.full(table.count, -1, np.int64)
    # (T, L, 2) differences, both axes in one operation (the same numbers as axis by axis); a lost track
    # that is not fresh is out of every gate
    e = table.birth[:, None, :] - lost.xy[None, :, :]
    d = np.hypot(e[..., 0], e[..., 1])
    d = np.where((d <= rc.radius_m) & fresh, d / max(rc.radius_m, 1e-9), np.inf)  # relative to its gate
    if rc.predicted if predicted is None else predicted:
        dt = table.birth_stamp[:, None] - lost.stamp[None, :]  # < 0: born while the lost track still coasted
        e = table.birth[:, None, :] - (lost.pos[None, :, :] + lost.vel[None, :, :] * dt[..., None])
        gate = np.minimum(rc.radius_m + rc.predicted_growth_mps * np.abs(dt), rc.predicted_max_m)
        dp = np.hypot(e[..., 0], e[..., 1])
        d = np.minimum(d, np.where((dp <= gate) & fresh, dp / np.maximum(gate, 1e-9), np.inf))
    best = d.argmin(axis=1)  # the first nearest; a row with every entry inf has none
    return np.where(d[np.arange(table.count), best] < np.inf, best, -1)


def confirmable(table: TrackTable, xbar: F64, stamp: float, laser_xy: F64, cfg: ManagementParams,
                resumes: B1 | None = None) -> B1:
    """Tentative tracks that pass rules 1–5 of the module docstring; those of ``resumes`` (T,) (a lost
    confirmed track nearby, "Re-acquisition") need rules 1, 2 and 5 only."""
    speed = np.hypot(xbar[:, models.IVX], xbar[:, models.IVY])
    moved = travelled(table)
    age = np.maximum(stamp - table.birth_stamp, 1e-9)
    motion = (speed >= cfg.min_speed) & (speed <= cfg.max_speed) & (moved / age >= cfg.min_speed)
    if cfg.pose_error_sigmas > 0.0:
        motion &= moved >= cfg.pose_error_sigmas * apparent_motion_sigma(table, laser_xy)
    resumes = np.zeros(table.count, bool) if resumes is None else resumes
    ok = table.hits[:, -1] & (motion | resumes) & ~table.confirmed
    if not np.count_nonzero(ok):  # the usual frame: no tentative track with a hit moves like a target; the rest is moot
        return ok
    if math.isfinite(cfg.max_mean_d2):
        seen = np.isfinite(table.d2)
        mean_d2 = np.where(seen, table.d2, 0.0).sum(axis=1) / np.maximum(seen.sum(axis=1), 1)
        ok &= mean_d2 <= cfg.max_mean_d2
    conf = cfg.confirmation
    kind = track_evidence(table, conf.min_fraction)
    # each track's rule is that of its kind: the rule's fields looked up by kind, and the hits among the last
    # n frames read from the counts from the newest frame back (integers: what each slice's sum gives)
    enabled, m, n, displacement = _rule_table(conf)
    back = table.hits[:, ::-1].cumsum(axis=1)
    n_k = np.minimum(n[kind], table.hits.shape[1]) - 1
    hits = back[np.arange(table.count), n_k]
    passes = enabled[kind] & (hits >= m[kind]) & ((moved >= displacement[kind]) | resumes)
    return ok & passes


_RULE_TABLES: dict[int, tuple[ConfirmationParams, tuple[B1, I64, I64, F64]]] = {}


def _rule_table(conf: ConfirmationParams) -> tuple[B1, I64, I64, F64]:
    """The confirmation rule of each kind (indexed by its code): enabled, M, N, the net displacement; kept
    per parameter table (by identity: hashing the frozen table would cost more than the lookup saves)."""
    cached = _RULE_TABLES.get(id(conf))
    if cached is not None and cached[0] is conf:
        return cached[1]
    rules = {FAMILIAR: conf.familiar, UNFAMILIAR: conf.unfamiliar, NOVEL: conf.novel, OUTLIER: conf.outlier,
             STATIC: conf.static, FLEET_MOVING: conf.fleet_moving, FLEET_STATIC: conf.fleet_static,
             FLEET_NOVEL: conf.fleet_novel}
    size = max(rules) + 1
    enabled, m, n = np.zeros(size, bool), np.zeros(size, np.int64), np.ones(size, np.int64)
    displacement = np.zeros(size)
    for code, rule in rules.items():
        enabled[code], m[code], n[code], displacement[code] = rule.enabled, rule.m, rule.n, rule.min_displacement_m
    for a in (enabled, m, n, displacement):
        a.flags.writeable = False
    if len(_RULE_TABLES) >= 16:
        _RULE_TABLES.clear()
    _RULE_TABLES[id(conf)] = (conf, (enabled, m, n, displacement))
    return enabled, m, n, displacement


def off_structure(cluster: I64, on_structure: B1) -> B1:
    """Per entry of ``cluster`` (indices of this frame's clusters): not on remembered static structure
    (``Clusters.on_structure``, the background's static memory). A cluster on structure starts no tentative
    track and confirms none (a depth edge or a wall end seen static a scan before, flickering "moving" from
    a turning robot), while a confirmed track keeps taking it: a target is not cut out of its own track."""
    cluster = np.asarray(cluster, dtype=np.int64).reshape(-1)
    on = np.asarray(on_structure, dtype=bool).reshape(-1)
    if not np.count_nonzero(on):  # nothing marked (the usual frame; the field is not sent without veto_births)
        return np.ones(cluster.size, bool)
    inside = (cluster >= 0) & (cluster < on.size)
    out = np.ones(cluster.size, bool)
    out[inside] = ~on[cluster[inside]]
    return out


def mostly_on_structure(table: TrackTable, fraction: float) -> B1:
    """Per track: tentative, and more than ``fraction`` of its hits in the window were clusters on remembered
    static structure (``TrackTable.structure``). Such a track is not confirmed and is deleted: a depth edge
    that flickers "moving" from a turning robot lands on the wall end seen static a scan before in most of
    its frames, while :func:`off_structure` alone judges only the frame's cluster and lets it confirm in the
    frame it is not marked. A confirmed track keeps its marked clusters. ``fraction`` ≥ 1 is off."""
    if fraction >= 1.0 or not table.count:
        return np.zeros(table.count, bool)
    hits = table.hits.sum(axis=1)
    return ~table.confirmed & (table.structure.sum(axis=1) > fraction * np.maximum(hits, 1))


def _distances(x: F64, y: F64, cols: I64) -> F64:
    """Euclidean distances (n, c) from every point (x, y) to the points of the indices ``cols``:
    √(dx² + dy²), the value ``sqrt(((p − q) ** 2).sum(axis=-1))`` gives (a sum of two terms has one order)."""
    dx = x[:, None] - x[cols][None, :]
    dy = y[:, None] - y[cols][None, :]
    return np.sqrt(dx * dx + dy * dy)


def to_delete(table: TrackTable, xbar: F64, Pbar: F64, cfg: ManagementParams) -> B1:
    """Tracks to delete this frame (module docstring)."""
    a, b, d = Pbar[:, models.IX, models.IX], Pbar[:, models.IX, models.IY], Pbar[:, models.IY, models.IY]
    largest = 0.5 * (a + d) + np.sqrt(0.25 * (a - d) ** 2 + b * b)  # largest eigenvalue of the 2×2 block
    T = table.count
    finite = np.isfinite(xbar).all(axis=1) & np.isfinite(Pbar.reshape(T, Pbar[0].size if T else 0)).all(axis=1)
    speed = np.hypot(xbar[:, models.IVX], xbar[:, models.IVY])
    travel = travelled(table)
    standing = (speed < cfg.standing_speed) & (travel >= cfg.standing_min_travel_m)
    # the misses that delete a track (integers: misses > limit − 1 is misses ≥ limit)
    limit = np.where(table.confirmed, np.where(standing, cfg.standing_max_misses, cfg.confirmed_max_misses),
                     cfg.tentative_max_misses)
    delete = (table.misses >= limit) | ~(finite & (largest <= cfg.max_position_std**2))
    if cfg.structure_fraction < 1.0:
        delete |= mostly_on_structure(table, cfg.structure_fraction)
    ci = table.confirmed.nonzero()[0]
    if ci.size:
        dist = _distances(xbar[:, models.IX], xbar[:, models.IY], ci)  # (T, C): every track to every confirmed one
        delete |= ~table.confirmed & (dist.min(axis=1) < cfg.merge_distance)
        # two confirmed tracks on one target (JPDA lets tracks that share measurements coalesce): the one with
        # more consecutive misses goes, on a tie the younger (higher id), so the target keeps its older id
        if ci.size > 1:
            close = dist[ci] < cfg.merge_distance
            np.fill_diagonal(close, False)  # a track is never better than itself
            if np.count_nonzero(close):
                m, ids = table.misses[ci], table.ids[ci]
                better = (m[None, :] < m[:, None]) | ((m[None, :] == m[:, None]) & (ids[None, :] < ids[:, None]))
                delete[ci] |= (close & better).any(axis=1)  # row j: some other track i is close and better
    return delete


#: up to this many points :func:`close_pairs` tests every pair (a few numpy calls); beyond, it asks a k-d tree,
#: so that a flood of clusters stays linear. The k-d tree (common/kdtree.py, with scipy.sparse, which it pulls
#: in) is imported only then: ~11 MB of the tracker's resident memory
PAIRS_MATRIX_MAX = 64


@lru_cache(maxsize=PAIRS_MATRIX_MAX + 1)
def _upper_pairs(n: int) -> I64:
    """The pairs (i, j), i < j < n, of the upper triangle in (i, j) order, (n(n−1)/2, 2) (read-only, cached:
    ``np.triu_indices`` builds an n × n mask on every call)."""
    pairs = np.stack(np.triu_indices(n, 1), axis=1)
    pairs.flags.writeable = False
    return pairs


def close_pairs(zc: F64, r: float) -> I64:
    """The pairs (i, j), i < j, of points (n, 2) closer than ``r`` (``sqrt(dx² + dy²) < r``), sorted by i
    then j: from the all-pairs upper triangle for small n, else from a k-d tree whose radius is a hair wider,
    followed by the same strict test, so both give exactly the pairs of the matrix."""
    n = zc.shape[0]
    if n <= PAIRS_MATRIX_MAX:
        pairs = _upper_pairs(n)  # already in (i, j) order
    else:
        from common.kdtree import cKDTree

        pairs = cKDTree(zc).query_pairs(r * (1.0 + 1e-9), output_type="ndarray").astype(np.int64)
    if pairs.size:
        d = np.sqrt(((zc[pairs[:, 0]] - zc[pairs[:, 1]]) ** 2).sum(axis=-1))
        pairs = pairs[d < r]
    if n > PAIRS_MATRIX_MAX and pairs.size:
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    return pairs.reshape(-1, 2)


def initiation_candidates(z: F64, assigned: F64, track_pos: F64, cfg: ManagementParams) -> I64:
    """Indices of measurements that start tentative tracks: Σ_t β_tm < init_beta_max (``assigned`` (M,)),
    at least init_min_separation from every track position (T, 2) and from each other (greedy)."""
    cand = (assigned < cfg.init_beta_max).nonzero()[0]
    if cand.size == 0:
        return cand
    if track_pos.shape[0]:
        dx = z[cand, 0][:, None] - track_pos[None, :, 0]
        dy = z[cand, 1][:, None] - track_pos[None, :, 1]
        d = np.sqrt(dx * dx + dy * dy).min(axis=1)
        cand = cand[d >= cfg.init_min_separation]
    if cand.size <= 1:
        return cand
    pairs = close_pairs(z[cand], cfg.init_min_separation)
    keep = np.ones(cand.size, bool)
    if pairs.size:
        starts = np.searchsorted(pairs[:, 0], np.arange(cand.size + 1))
        for i in np.unique(pairs[:, 0]):  # greedy in cluster order: a kept cluster removes the later close ones
            if keep[i]:
                keep[pairs[starts[i]:starts[i + 1], 1]] = False
    return cand[keep]


def frequent_category(categories: I64) -> I64:
    """The most frequent recent category of each track (T,), −1 when it had no categorised cluster; ties go
    to the lowest category."""
    T = categories.shape[0]
    valid = categories >= 0
    if T == 0 or not np.count_nonzero(valid):
        return np.full(T, -1, np.int64)
    n_cat = int(categories.max()) + 1
    rows = np.nonzero(valid)[0]  # the row of each valid entry, in the order of categories[valid]
    counts = np.bincount(rows * n_cat + categories[valid], minlength=T * n_cat).reshape(T, n_cat)
    best = counts.argmax(axis=1)
    return np.where(counts.max(axis=1) > 0, best, -1).astype(np.int64)
