"""A world-frame memory of static structure (issue 20): what the background held static over the last scans,
as points in the absolute frame of eq. 5, so that a moving beam on structure the robot has just seen static is
not moving.

The background of eq. 2–6 is polar: one range per bin, rebinned every frame with the registered motion. An
occluding edge (a wall end, a door frame) or a thin leg seen from a moving, turning robot keeps landing in
bins whose history is the far wall behind it, and eq. 4 finds it "nearer" than the background although the
robot saw it, static, a scan or two before. In the world frame it has not moved. The memory keeps the world
points (eq. 5, at the estimated pose) of the returns of the last ``scans`` scans (and at most ``window_s``
seconds) that were not moving, and a moving beam whose world point lies within r of returns of at least
``min_scans`` *distinct* scans is not moving: a place hit scan after scan is structure, one stray static
return beside a target is not.

What a target must not lose to it:

- itself: the returns of verified targets (the bins they occlude, ``Verified`` of the last scans, eq. 6) and
  returns within ``verified_margin_m`` of them are never remembered, and a beam there is never vetoed; the
  beams the memory vetoes are not remembered either (unless ``remember_vetoed``), so a veto does not feed
  itself. With ``proved_only`` that holds only for targets whose track travelled
  ``background.verified.free_range_min_travel_m`` (``Verified.travelled``): a false track confirmed on a
  depth edge hops within its extent, and when every verified target is kept out, such a track holds its own
  place out of the memory, keeps its bins frozen and the completion of its surface (surfaces.py) going;
- a person the tracker holds, verified or not: a person who stands, or walks with the robot, is held static
  by eq. 4, and the memory would take them for structure and, once their track is lost, veto their few
  moving beams. With ``track_margin_m`` the returns within that of a track the tracker holds or lost lately
  (``Verified.tracked``, the tracker's feedback) are neither remembered nor vetoed: the tracks resuming a
  lost one, the proved and the lost ones always, the others (tentative, confirmed without travel) once
  they travelled ``track_min_travel_m`` (a tentative track on a depth edge hops within its extent, and
  kept out it would hold its own place out of the memory);
- a person who stood, then walks: what the background absorbed of them is remembered for at most
  ``scans`` / ``window_s``, and a leg leaves a radius of a few centimetres within a step;
- a person walking along a wall, or a leg passing a chair leg: only beams within r (a few centimetres) of
  remembered points count, and with ``cluster_fraction`` a cluster goes only when that fraction of its beams
  lie there: a person whose one leg brushes a post keeps both;
- the tracker: a veto of some beams of a cluster moves its centre of gravity, which the tracker reads as
  motion (the confirmation against pose error is passed by exactly that). With ``cluster_fraction`` the veto
  takes the clusters the classifier will make (the moving beams in beam order, broken at
  ``classifier.clustering.break_distance_m``) whole or not at all.

Where the decision is made (``veto_births``): off, the beams on structure are taken out of the moving ones
here; on, they are left moving and marks them (``Moving.on_structure``; the classifier marks a cluster when
``cluster_fraction`` of its points are, ``Clusters.on_structure``), and the tracker starts and confirms no
track on a marked cluster while a confirmed track keeps taking them (tracker/management.py,
``off_structure``).

Free space (``free_window_s``): structure was always where it stands, a person who stopped came there. A moving
beam whose world point an earlier scan of the last ``free_window_s`` saw free (that scan's beam at its bearing and
every beam within ``free_width_m`` of the point across the line of sight went at least ``free_margin_m`` farther;
no return is not free) is not vetoed, whatever the memory holds there (:class:`FreeSpace`). Depth edges and thin
legs are not seen free: every scan of them hits them or the wall they end, at one beam of the window at least.

From elsewhere (``min_baseline_m``): only the remembered scans taken at least that far from where the laser is
now count. Structure stays put while the robot moves; what stands in front of a standing robot, or keeps its
distance from a moving one (a followed person: its returns of the last scans lie within r of its returns now),
does not count, since from that far back its returns were that far back too. A robot slower than that over the
window has no scan that counts, and the memory does nothing.

With a world frame (``requires``, :func:`memory_acts`): without odometry nothing anchors the world frame, and ICP
alone registers what moves with the robot (a followed person) as static, so the memory would learn it as
structure. A frame whose motion is not what ``requires`` asks clears the memory and vetoes nothing.

Pose error: remembered points are placed with the poses of their own scans, so the error between two scans'
poses shifts them. r is ``radius_m`` plus ``pose_sigmas`` times the σ of this frame's motion estimate
(``Moving.pose_sigma``: σ_t + range · σ_θ), at most ``radius_max_m``.

Each scan's points are thinned to one per ``voxel_m`` (a wall a metre away holds a dozen beams in a
hand's width). The index is a hashed grid of cell ``radius_max_m``, rebuilt from the remembered points each
frame by one sort (no tree): a query looks in the 3 × 3 cells around each point and counts the distinct
scans of the points within its r.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from common.config import StaticMemoryParams
from common.geometry import column_pairs

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
B = NDArray[np.bool_]

#: the 3 × 3 neighbourhood of a cell
_OFFSETS = np.array([(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)], dtype=np.int64)
#: cell coordinates are packed into one int64 key (x in the high half); a world beyond ±2³¹ cells wraps
_HALF = np.int64(1 << 31)


def _pack(cx: I64, cy: I64) -> I64:
    """The int64 key of integer cells (cx, cy): x in the high half, y in the low."""
    return ((cx + _HALF) << np.int64(32)) | ((cy + _HALF) & np.int64(0xFFFFFFFF))


def cell_keys(cells: I64) -> I64:
    """One int64 key per integer cell (c, 2)."""
    c = np.asarray(cells, dtype=np.int64)
    return _pack(c[..., 0], c[..., 1])


def point_keys(x: F64, y: F64, size: float) -> I64:
    """The :func:`cell_keys` of the cells of side ``size`` holding the points (x, y) (columns of (m,) each):
    ``cell_keys(np.floor(points / size).astype(np.int64))``, by columns."""
    return _pack(np.floor(x / size).astype(np.int64), np.floor(y / size).astype(np.int64))


@dataclass
class StaticMemory:
    """The static returns of the last scans in the world frame (module docstring)."""

    config: StaticMemoryParams
    #: per remembered scan: its number (counted here), stamp, world points (m, 2) and the laser's position
    _scans: list[tuple[int, float, F64, tuple[float, float]]] = field(default_factory=list)
    _count: int = 0  # scans taken
    _index: tuple[F64, F64, I64, I64] | None = None  # points' x, y, scan numbers, keys: by key (None: stale)
    _indexed: tuple[float, tuple[float, float] | None] = (math.inf, None)  # the index's ``before``, ``away_from``
    #: where verified targets were over the last ``verified_hold_s`` (the same ring, of their returns)
    targets: StaticMemory | None = None
    #: where the last scans saw free space (``free_window_s``)
    free: FreeSpace | None = None

    def __post_init__(self) -> None:
        c = self.config
        if c.verified_hold_s > 0.0 and self.targets is None:
            self.targets = StaticMemory(c.model_copy(update={
                "window_s": c.verified_hold_s, "scans": 1_000_000, "verified_hold_s": 0.0,
                "radius_max_m": max(c.verified_margin_m, 1e-3)}))
        if c.free_window_s > 0.0 and self.free is None:
            self.free = FreeSpace(c)

    def clear(self) -> None:
        """Forget everything (the background map starts again)."""
        self._scans.clear()
        self._index = None
        if self.targets is not None:
            self.targets.clear()
        if self.free is not None:
            self.free.clear()

    @property
    def points(self) -> int:
        """How many points are remembered."""
        return sum(p.shape[0] for _, _, p, _ in self._scans)

    def remember(self, stamp: float, points: F64, at: F64 | None = None) -> None:
        """Take the world points (m, 2) of one scan's static returns, seen from the laser position ``at`` (x, y;
        None: the origin); forget scans older than ``scans`` scans or ``window_s`` seconds before ``stamp`` (a
        stamp earlier than the newest kept: everything before)."""
        c = self.config
        if self._scans and stamp < self._scans[-1][1]:
            self._scans.clear()
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if c.voxel_m > 0.0 and pts.shape[0]:  # one point per voxel: a near wall holds many beams per cell
            keys = point_keys(pts[:, 0], pts[:, 1], c.voxel_m)
            order = keys.argsort(kind="stable")
            sorted_keys = keys.take(order)
            again = sorted_keys[1:] == sorted_keys[:-1]  # not the first point of its voxel
            if np.count_nonzero(again):  # the first of each voxel (np.unique's return_index), in scan order
                first = np.concatenate([order[:1], order[1:].compress(~again)])
                first.sort()
                pts = pts.take(first, axis=0)
            else:  # every point in a voxel of its own (the usual scan): all of them, as a copy
                pts = pts.copy()
        xy = (0.0, 0.0) if at is None else tuple(np.asarray(at, dtype=np.float64).reshape(-1)[:2].tolist())
        self._scans.append((self._count, float(stamp), pts, xy))
        self._count += 1
        keep = [s for s in self._scans[-c.scans:] if stamp - s[1] <= c.window_s]
        self._scans[:] = keep
        self._index = None

    def _build(self, before: float, away_from: F64 | None = None) -> tuple[F64, F64, I64, I64]:
        """The index of the scans stamped at or before ``before`` and, with ``away_from`` (x, y), seen from at
        least ``min_baseline_m`` from there."""
        key = (before, None if away_from is None else (float(away_from[0]), float(away_from[1])))
        if self._index is None or self._indexed != key:
            scans = [s for s in self._scans if s[1] <= before]
            if key[1] is not None and self.config.min_baseline_m > 0.0:
                b2 = self.config.min_baseline_m ** 2
                hx, hy = key[1]
                # |laser − here|² on Python floats: the sum of two squares numpy makes of the (2,) difference
                scans = [s for s in scans if (s[3][0] - hx) * (s[3][0] - hx) + (s[3][1] - hy) * (s[3][1] - hy) >= b2]
            if scans:
                pts = np.concatenate([p for _, _, p, _ in scans])
                scan = np.repeat(np.array([k for k, _, _, _ in scans], dtype=np.int64),
                                 [p.shape[0] for _, _, p, _ in scans])
                x, y = pts[:, 0], pts[:, 1]
                keys = point_keys(x, y, self.config.radius_max_m)
                order = keys.argsort(kind="stable")
                self._index = (x.take(order), y.take(order), scan.take(order), keys.take(order))
            else:  # nothing to look in (a robot slower than min_baseline_m over the window)
                none = np.zeros(0)
                self._index = (none, none, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
            self._indexed = key
        return self._index

    def distinct_scans(self, query: F64, radius: F64 | float, before: float = math.inf,
                       away_from: F64 | None = None) -> I64:
        """Per query point (q, 2): how many distinct remembered scans (stamped at or before ``before``; with
        ``away_from``, the laser position (x, y) of the asking scan, only those seen from ``min_baseline_m`` or
        farther from it) have a point within ``radius`` of it (per point or one for all; clipped to
        ``radius_max_m``, the cell of the grid)."""
        q = np.asarray(query, dtype=np.float64).reshape(-1, 2)
        nq = q.shape[0]
        x, y, scan, keys = self._build(before, away_from)
        if nq == 0 or keys.shape[0] == 0:
            return np.zeros(nq, dtype=np.int64)
        r = np.minimum(np.broadcast_to(np.asarray(radius, dtype=np.float64), (nq,)), self.config.radius_max_m)
        cell = np.floor(q / self.config.radius_max_m).astype(np.int64)
        around = cell_keys(cell[:, None, :] + _OFFSETS[None, :, :]).ravel()  # (q·9,)
        lo = np.searchsorted(keys, around, side="left")
        hi = np.searchsorted(keys, around, side="right")
        size = hi - lo
        total = int(size.sum())
        if total == 0:
            return np.zeros(nq, dtype=np.int64)
        owner = np.repeat(np.arange(around.shape[0]) // _OFFSETS.shape[0], size)  # query of each candidate
        # candidate j of neighbourhood cell i is keys[lo[i] + j]
        start = np.repeat(lo - np.concatenate([[0], np.cumsum(size)[:-1]]), size)
        cand = start + np.arange(total)
        dx = x.take(cand) - q[:, 0].take(owner)  # |p − q|² by columns (a last axis of two reduces slowly)
        dy = y.take(cand) - q[:, 1].take(owner)
        near = dx * dx + dy * dy <= r.take(owner) ** 2
        pairs = np.unique(owner[near] * (self._count + 1) + scan[cand[near]])  # distinct (query, scan)
        return np.bincount(pairs // (self._count + 1), minlength=nq).astype(np.int64)


@dataclass
class FreeSpace:
    """The scans of the last ``free_window_s``, one every ``free_every_s``, as laser poses and ranges, to ask
    whether a world point was seen free (module docstring)."""

    config: StaticMemoryParams
    _stamps: list[float] = field(default_factory=list)
    _poses: list[F64] = field(default_factory=list)  # the laser poses (x, y, θ) of eq. 5
    _ranges: list[F64] = field(default_factory=list)  # (n,) NaN: no return
    _geometry: tuple[float, float, int] | None = None  # first bearing, increment, beams of the kept scans

    def clear(self) -> None:
        self._stamps.clear()
        self._poses.clear()
        self._ranges.clear()

    def remember(self, stamp: float, pose: F64, ranges: F64, bearings: F64) -> None:
        """Keep this scan if ``free_every_s`` passed since the last kept one; forget scans older than
        ``free_window_s`` (a stamp going back, or other bearings: everything)."""
        c = self.config
        n = int(bearings.shape[0])
        geometry = (float(bearings[0]), float(bearings[1] - bearings[0]) if n > 1 else 1.0, n)
        if geometry != self._geometry or (self._stamps and stamp < self._stamps[-1]):
            self.clear()
            self._geometry = geometry
        if self._stamps and stamp - self._stamps[-1] < c.free_every_s:
            return
        self._stamps.append(float(stamp))
        self._poses.append(np.asarray(pose, dtype=np.float64).reshape(3).copy())
        self._ranges.append(np.asarray(ranges, dtype=np.float64).copy())
        old = sum(1 for t in self._stamps if stamp - t > c.free_window_s)
        del self._stamps[:old], self._poses[:old], self._ranges[:old]

    def seen_free(self, query: F64, stamp: float) -> I64:
        """Per world point (q, 2): in how many kept scans stamped before ``stamp`` its beam and every beam
        within ``free_width_m`` of it across the line of sight returned at least ``free_margin_m`` beyond it."""
        c = self.config
        q = np.asarray(query, dtype=np.float64).reshape(-1, 2)
        past = [j for j, t in enumerate(self._stamps) if t < stamp and stamp - t <= c.free_window_s]
        if not past or not q.shape[0] or self._geometry is None:
            return np.zeros(q.shape[0], dtype=np.int64)
        a0, inc, n = self._geometry
        pose = np.stack([self._poses[j] for j in past])  # (J, 3)
        ranges = np.stack([self._ranges[j] for j in past])  # (J, n)
        d = q[None, :, :] - pose[:, None, :2]  # (J, q, 2)
        rho = np.hypot(d[..., 0], d[..., 1])
        mid = a0 + 0.5 * inc * (n - 1)  # the field of view's centre: bearings relative to it wrap once
        phi = np.mod(np.arctan2(d[..., 1], d[..., 0]) - pose[:, 2:3] - mid + np.pi, 2 * np.pi) - np.pi + mid
        k = np.rint((phi - a0) / inc).astype(np.int64)  # (J, q) the beam at the point's bearing
        # the beams either side within free_width_m across the line of sight (n at most: a point at the laser)
        w = np.minimum(np.ceil(c.free_width_m / (np.maximum(rho, 1e-9) * abs(inc))), n).astype(np.int64)
        inside = (k - w >= 0) & (k + w < n)
        wide = int(w[inside].max()) if inside.any() else 0
        offsets = np.arange(-wide, wide + 1)
        rows = np.arange(len(past))[:, None, None]
        beams = np.clip(k[..., None] + offsets, 0, n - 1)  # (J, q, 2·wide + 1)
        farther = ranges[rows, beams] >= (rho + c.free_margin_m)[..., None]  # NaN (no return): not free
        farther |= np.abs(offsets) > w[..., None]  # beyond this point's width: not asked
        return np.sum(inside & farther.all(axis=-1), axis=0).astype(np.int64)


def world_points(ranges: F64, bearings: F64, pose: F64) -> F64:
    """eq. 5 for every beam (n, 2): what ``attenuation.moving_points`` gives with every beam moving, without
    its gathers of the whole scan."""
    a = bearings + float(pose[2])
    return column_pairs(ranges * np.cos(a) + float(pose[0]), ranges * np.sin(a) + float(pose[1]))


def memory_acts(requires: str, from_odometry: bool, icp_used: bool) -> bool:
    """Whether the memory acts on a frame whose motion came from odometry (refined or not) or from an accepted
    ICP alone, as ``requires`` asks (``odometry``, ``registration``, ``any``)."""
    return requires == "any" or from_odometry or (requires == "registration" and icp_used)


def near_verified(world: F64, valid: B, frozen: B | None, margin_m: float) -> B:
    """Beams of verified targets (``frozen``: the bins they occlude) and returns within ``margin_m`` of one of
    their returns."""
    if frozen is None or not np.count_nonzero(frozen):
        return np.zeros(world.shape[0], dtype=bool)
    return frozen | near_points(world, valid & ~frozen, world.compress(frozen & valid, axis=0), margin_m)


def moving_clusters(world: F64, moving: B, break_m: float) -> I64:
    """The clusters the classifier will make of the moving beams (clustering.py: moving points in beam order,
    split where consecutive ones are more than ``break_m`` apart): a cluster index per moving beam, in beam
    order."""
    x, y = world[:, 0].compress(moving), world[:, 1].compress(moving)
    if not x.shape[0]:
        return np.zeros(0, dtype=np.int64)
    step = np.hypot(x[1:] - x[:-1], y[1:] - y[:-1])  # np.diff's own subtraction
    return np.concatenate([[0], np.cumsum(step > break_m)]).astype(np.int64)


def near_points(world: F64, valid: B, centres: F64, margin_m: float) -> B:
    """Valid returns (n,) within ``margin_m`` of one of ``centres`` (k, 2)."""
    near = np.zeros(world.shape[0], dtype=bool)
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    cx, cy = c[:, 0], c[:, 1]
    finite = np.isfinite(cx) & np.isfinite(cy)
    if np.count_nonzero(finite) < finite.shape[0]:
        cx, cy = cx[finite], cy[finite]
    if margin_m <= 0.0 or not cx.shape[0] or not np.count_nonzero(valid):
        return near
    idx = valid.nonzero()[0]
    px, py = world[:, 0].take(idx), world[:, 1].take(idx)
    # only returns inside the centres' bounding box grown by the margin can be near one (most of a scan is not)
    box = ((px >= cx.min() - margin_m) & (px <= cx.max() + margin_m)
           & (py >= cy.min() - margin_m) & (py <= cy.max() + margin_m))
    idx, px, py = idx[box], px[box], py[box]
    # |p − c|² by columns (k, 2 per pair): numpy reduces a last axis of two elements several times slower
    dx = px[:, None] - cx[None, :]
    dy = py[:, None] - cy[None, :]
    d2 = (dx * dx + dy * dy).min(axis=1)
    near[idx[d2 <= margin_m * margin_m]] = True
    return near


def veto_static(memory: StaticMemory, ranges: F64, bearings: F64, pose: F64, moving: B, valid: B,
                frozen: B | None, never: B | None, pose_sigma: F64, stamp: float, break_m: float,
                tracked: F64 | None = None) -> tuple[B, B, int]:
    """One frame (module docstring): the moving beams (n,) without those on remembered static structure
    (``veto_births``: all of them), the moving beams on structure (n,) and how many they are; then this
    scan's static returns are remembered (not the vetoed beams, not those on or near verified targets or
    within ``track_margin_m`` of ``tracked``, the positions (k, 2) of the tracks the tracker holds, not the
    beams that cannot be moving: veiling points, returns attached to the robot).
    With ``cluster_fraction`` > 0 the veto takes whole clusters (:func:`moving_clusters` with ``break_m``,
    the classifier's break distance): a cluster is vetoed when that fraction of its beams lie on structure and
    none is on a verified target, else none of its beams is, so that the veto does not cut a cluster in parts
    (its centre of gravity would jump: motion to the tracker). ``ranges`` NaN for no return; ``pose`` the
    laser pose of eq. 5; ``pose_sigma`` (σ_t m, σ_θ rad) of this frame's motion (zeros: unknown, r is
    ``radius_m``)."""
    c = memory.config
    r = np.where(valid, ranges, 0.0)
    world = world_points(r, bearings, pose)
    verified = near_verified(world, valid, frozen, c.verified_margin_m)
    if memory.targets is not None:  # where a verified target was lately: a target whose track was just lost
        memory.targets.remember(stamp, world[valid & frozen] if frozen is not None else np.zeros((0, 2)))
        if valid.any():
            idx = np.flatnonzero(valid & ~verified)
            verified[idx] = memory.targets.distinct_scans(world[idx], c.verified_margin_m) > 0
    if tracked is not None:  # the tracker's tracks, tentative ones too: a person who stands is not structure
        verified |= near_points(world, valid, tracked, c.track_margin_m)
    moving = moving & valid
    ask = moving & ~verified
    if memory.free is not None and ask.any():  # what stands where the robot saw free space came there
        idx = np.flatnonzero(ask)
        ask[idx[memory.free.seen_free(world[idx], stamp) >= c.free_min_scans]] = False
    static = np.zeros(r.shape[0], dtype=bool)
    if np.count_nonzero(ask):
        sigma_t, sigma_theta = np.asarray(pose_sigma, dtype=np.float64).reshape(2).tolist()
        if not (math.isfinite(sigma_t) and math.isfinite(sigma_theta)):
            sigma_t, sigma_theta = np.nan_to_num(np.array([sigma_t, sigma_theta])).tolist()
        idx = ask.nonzero()[0]
        radius = c.radius_m + c.pose_sigmas * (sigma_t + r.take(idx) * sigma_theta)
        static[idx] = memory.distinct_scans(world.take(idx, axis=0), radius, stamp - c.min_age_s,
                                            pose[:2]) >= c.min_scans
        if c.cluster_fraction > 0.0 and np.count_nonzero(static):
            cluster = moving_clusters(world, moving, break_m)
            size = np.bincount(cluster)
            on = np.bincount(cluster, static[moving], minlength=size.size) / size
            own = np.bincount(cluster, verified[moving], minlength=size.size) > 0
            static[moving] = ((on >= c.cluster_fraction) & ~own)[cluster]
    out = moving if c.veto_births else moving & ~static
    keep = valid & ~(moving & ~static if c.remember_vetoed else moving) & ~verified
    if c.moving_margin_m > 0.0:  # what eq. 4 held static beside a moving beam may be the rest of that target
        keep &= ~near_verified(world, valid, moving, c.moving_margin_m)
    if never is not None:
        keep &= ~never
    memory.remember(stamp, world.compress(keep, axis=0), pose[:2])
    if memory.free is not None:
        memory.free.remember(stamp, pose, np.where(valid, ranges, np.nan), bearings)
    return out, static, int(np.count_nonzero(static))
