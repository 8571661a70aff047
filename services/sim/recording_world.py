"""The static world of a real recording, worked out offline over the whole file (pure: numpy, scipy and kiss-icp;
no I/O). Shared by the augmented scenarios (targets ray-cast into real scans) and by the scoring of recordings
(``static_tracks_per_min``); the pipeline stages never import it.

**Trajectory** (:func:`register_trajectory`): every scan registered against a local map of the scans before it, as
kiss-icp's own pipeline does (``kiss_icp/kiss_icp.py``: voxelize, register, update the map), with kiss-icp's
``Registration``, ``VoxelHashMap`` and ``voxel_down_sample`` on the 2D points (z = 0). Scan-to-local-map rather
than frame-to-frame: each scan meets many earlier ones, so errors do not add up frame by frame. The initial guess
of scan k is the previous pose composed with the odometry motion ``odom_{k-1}⁻¹ ⊕ odom_k`` where the file has
odometry, else with the previous step (kiss-icp's constant velocity model). With ``frame_to_frame`` the map
alignment starts from that guess and from the guess aligned to the previous scan alone, and the end that fits the
recent scans best is kept: in a fast turn a log's odometry can be several degrees off for a scan (its rotation
lands a scan early or late), and from such a guess the alignment to the local map, whose many scans offer many near
minima, stops near the guess, while the previous scan alone has one; that alone, though, can lead the map astray
where the previous scan is poor (docs/evaluation.md, "The offline trajectory in fast turns"). kiss-icp never says
it failed, so a result is refused (the guess is kept, the scan is not added to the
map, and without odometry the velocity model is reset to rest) when the step it implies is faster than
``max_speed_mps`` / ``max_turn_rps`` or when fewer than ``min_inlier_fraction`` of the scan's points lie within the
correspondence distance of the last ``INLIER_SCANS`` accepted scans. There is no loop closure: on a revisit after a
long loop the map may show a wall twice (kiss-icp is odometry, not SLAM).

**Occupancy grid** (:func:`build_grid`): square cells of ``resolution_m``; each beam adds a *hit* to the cell of
its end point and a *pass* to every cell it crosses before it (sampled one cell apart, stopping one cell short
of the end point; on long files only every k-th scan is sampled, its passes counted k times, so that at most
``PASS_SAMPLES`` samples are drawn); a no-return beam passes up to ``no_return_free_m`` (a scanner reports no
return when nothing is within its range; glass and black surfaces are the exception). A cell is *occupied*
(static structure) when it has at least ``min_hits`` hits and hits make at least ``occupied_ratio`` of the rays
that reached it (hits + passes): a person walking through a cell is seen through it far more often than on it, a
wall is not. *Observed* cells have a hit or a pass.

**Stationary scanner** (:func:`beam_background`, :func:`traffic_mask`, :func:`remove_traffic`,
:func:`traffic_objects`): the static background of beam i is the median of its readings over the file (no return
counted as infinitely far), so any object that stands in a beam less than half of the time is not background. A
reading more than ``TRAFFIC_MARGIN_M`` nearer than it is *traffic* (the recording's own people). Removed traffic
is replaced by the same beam's reading in the nearest scan (in time) in which that beam saw the background, so
the replacement keeps the real noise of that beam. Kept traffic is grouped into objects: runs of traffic beams
whose neighbouring points are closer than ``TRAFFIC_LINK_M``, at least ``TRAFFIC_MIN_BEAMS`` beams, each object
at the centroid of its points.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from kiss_icp.mapping import VoxelHashMap
from kiss_icp.registration import Registration
from kiss_icp.voxelization import voxel_down_sample
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import cKDTree

from common.geometry import compose, matrix_to_pose, pose_to_matrix, relative, transform_points
from services.driver.recordings import ScanRecord

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
I32 = NDArray[np.int32]
B = NDArray[np.bool_]

#: A reading this much nearer than the beam's static background is traffic (m).
TRAFFIC_MARGIN_M = 0.3
#: Neighbouring traffic beams closer than this belong to one object (m).
TRAFFIC_LINK_M = 0.3
#: Traffic objects have at least this many beams (a single beam is left as an unscored beam, not a target).
TRAFFIC_MIN_BEAMS = 2
#: Most free-space samples drawn for one grid (passes are counted on every k-th scan beyond it).
PASS_SAMPLES = 8_000_000
#: Gaps of up to twice this many cells between the beams of a scan count as observed (far from the
#: scanner neighbouring beams are more than a cell apart).
OBSERVED_CLOSING = 2
#: The inlier test of a registration looks at this many recent accepted scans.
INLIER_SCANS = 20


# --------------------------------------------------------------------------- points of a scan


def scan_points(ranges: F32 | F64, angle_min: float, angle_increment: float, keep: B | None = None) -> F64:
    """Laser-frame points (m, 2) of the beams with a return (and ``keep``, when given), in beam order."""
    r = np.asarray(ranges, dtype=np.float64)
    ok = np.isfinite(r)
    if keep is not None:
        ok &= keep
    a = angle_min + angle_increment * np.flatnonzero(ok)
    return np.stack([r[ok] * np.cos(a), r[ok] * np.sin(a)], axis=1)


def _as_3d(points: F64) -> F64:
    out = np.zeros((len(points), 3))
    out[:, :2] = points
    return out


# --------------------------------------------------------------------------- trajectory


@dataclass(frozen=True)
class RegistrationConfig:
    """Offline registration; defaults for indoor and outdoor 2D scanners of 5–80 m range."""

    voxel_size_m: float = 0.1  # local map voxels; scans are downsampled at 0.5× (map) and 1.5× (source)
    max_range_m: float = 30.0  # points farther than this are not used, and the map forgets them
    sigma_m: float = 0.3  # correspondence scale: kiss-icp's max distance 3σ and kernel σ/3
    max_speed_mps: float = 2.0  # a step faster than this is refused
    max_turn_rps: float = 3.0
    min_inlier_fraction: float = 0.3  # of the source points within 3σ of the map after alignment
    min_points: int = 10  # fewer points: the scan is not registered (the guess is kept)
    max_iterations: int = 500
    convergence: float = 1e-4
    max_points_per_voxel: int = 20
    threads: int = 1
    frame_to_frame: bool = True  # also start from the guess aligned to the previous scan (module docstring)


@dataclass(frozen=True)
class Trajectory:
    """Laser poses (n, 3) of every scan in the registered frame, and which scans kept their guess."""

    poses: F64
    refused: B


def register_trajectory(points: Sequence[F64], stamps: F64, odom: F64 | None = None,
                        start: F64 | None = None, config: RegistrationConfig | None = None) -> Trajectory:
    """Register scans (laser-frame points (m, 2) each, with their stamps) against a local map of the scans
    before them (see the module docstring). ``odom`` (n, 3): laser odometry poses, the initial guesses.
    ``start`` is the pose of the first scan (default: its odometry pose, else the origin)."""
    c = config or RegistrationConfig()
    n = len(points)
    stamps = np.asarray(stamps, dtype=float)
    if start is None:
        start = np.asarray(odom[0], float) if odom is not None and n else np.zeros(3)
    registration = Registration(max_num_iterations=c.max_iterations, convergence_criterion=c.convergence,
                                max_num_threads=c.threads)
    local_map = VoxelHashMap(voxel_size=c.voxel_size_m, max_distance=c.max_range_m,
                             max_points_per_voxel=c.max_points_per_voxel)
    poses = np.zeros((n, 3))
    refused = np.zeros(n, bool)
    pose = np.asarray(start, dtype=float).copy()
    recent: list[F64] = []  # the last accepted scans, world frame, for the inlier test
    step = np.zeros(3)  # the last accepted motion (constant velocity model without odometry)
    previous = np.zeros((0, 3))  # the previous scan (its laser frame), for the frame-to-frame refinement
    for k in range(n):
        pts = np.asarray(points[k], dtype=float).reshape(-1, 2)
        pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= c.max_range_m]
        dt = float(stamps[k] - stamps[k - 1]) if k else 0.0
        guess_step = relative(odom[k - 1], odom[k]) if (odom is not None and k) else step
        guess = compose(pose, guess_step) if k else pose
        frame = voxel_down_sample(_as_3d(pts), 0.5 * c.voxel_size_m) if len(pts) else np.zeros((0, 3))
        new = guess
        ok = k > 0 and len(frame) >= c.min_points and not local_map.empty()
        if ok:
            source = voxel_down_sample(frame, 1.5 * c.voxel_size_m)
            starts = [guess]
            if c.frame_to_frame and len(previous) >= c.min_points:
                starts.append(compose(pose, _align_to_scan(registration, source, previous, guess_step, c)))
            ends = [matrix_to_pose(np.asarray(registration.align_points_to_map(
                points=source, voxel_map=local_map, initial_guess=pose_to_matrix(s),
                max_correspondance_distance=3.0 * c.sigma_m, kernel=c.sigma_m / 3.0))) for s in starts]
            # the end that fits the recent scans best (within the kernel's scale); the guess's on a tie
            near = _recent_tree(recent)
            new = ends[int(np.argmax([_inlier_fraction(near, source, e, c.sigma_m / 3.0) for e in ends]))]
            moved = relative(pose, new)
            slack = max(dt, 0.05)
            ok = (bool(np.all(np.isfinite(new)))
                  and math.hypot(moved[0], moved[1]) <= c.max_speed_mps * slack
                  and abs(moved[2]) <= c.max_turn_rps * slack
                  and _inlier_fraction(near, source, new, 3.0 * c.sigma_m) >= c.min_inlier_fraction)
            if not ok:
                new = guess
        refused[k] = k > 0 and not ok
        if k:
            step = relative(pose, new) if ok or odom is not None else np.zeros(3)
        pose = new
        poses[k] = pose
        if (k == 0 or ok) and len(frame):
            local_map.update(frame, pose_to_matrix(pose))  # kiss-icp moves the points by the pose itself
            recent = [*recent[1 - INLIER_SCANS:], transform_points(pose, frame[:, :2])]
        previous = frame
    return Trajectory(poses, refused)


def _align_to_scan(registration: Registration, source: F64, previous: F64, guess: F64,
                   c: RegistrationConfig) -> F64:
    """The motion from the previous scan's laser frame to this one's: ``source`` (this scan, 3D, downsampled)
    aligned to ``previous`` alone from ``guess``."""
    scan_map = VoxelHashMap(voxel_size=c.voxel_size_m, max_distance=c.max_range_m,
                            max_points_per_voxel=c.max_points_per_voxel)
    scan_map.update(previous, np.eye(4))
    m = registration.align_points_to_map(points=source, voxel_map=scan_map, initial_guess=pose_to_matrix(guess),
                                         max_correspondance_distance=3.0 * c.sigma_m, kernel=c.sigma_m / 3.0)
    step = matrix_to_pose(np.asarray(m))
    return step if np.all(np.isfinite(step)) else guess


def _recent_tree(recent: list[F64]) -> cKDTree | None:
    """A k-d tree of the recent accepted scans' points (world frame); None when there are none."""
    return cKDTree(np.concatenate(recent), leafsize=32, balanced_tree=False) if recent else None


def _inlier_fraction(recent: cKDTree | None, source: F64, pose: F64, distance: float) -> float:
    """Fraction of the source points (laser frame) at ``pose`` that have a point of the recent accepted
    scans (their tree, :func:`_recent_tree`) within ``distance``."""
    if recent is None or len(source) == 0:
        return 0.0
    d, _ = recent.query(transform_points(pose, source[:, :2]), k=1, distance_upper_bound=distance)
    return float(np.isfinite(d).mean())


# --------------------------------------------------------------------------- occupancy grid


@dataclass(frozen=True)
class GridConfig:
    resolution_m: float = 0.1
    min_hits: int = 2
    occupied_ratio: float = 0.3
    max_trace_m: float = 30.0  # returns beyond this are left out (hits and passes)
    no_return_free_m: float = 0.0  # a no-return beam passes this far (capped at the scanner's range)


@dataclass(frozen=True)
class OccupancyGrid:
    """Cells of ``resolution`` m; cell (iy, ix) covers x in [x0 + ix·res, x0 + (ix+1)·res), y alike.
    ``distance_m``: from each cell centre to the nearest occupied cell centre (inf when none)."""

    origin: tuple[float, float]
    resolution: float
    hits: I32
    passes: I32
    occupied: B
    distance_m: F64
    observed: B  # cells with a hit or a pass, gaps between diverging beams closed


    @property
    def extent(self) -> tuple[float, float, float, float]:
        """x_min, x_max, y_min, y_max (m), for drawing."""
        ny, nx = self.hits.shape
        x0, y0 = self.origin
        return x0, x0 + nx * self.resolution, y0, y0 + ny * self.resolution

    def cells(self, xy: F64) -> tuple[NDArray[np.int64], NDArray[np.int64], B]:
        """Cell indices (iy, ix) of points (n, 2) and whether they are inside the grid."""
        p = np.asarray(xy, dtype=float).reshape(-1, 2)
        ix = np.floor((p[:, 0] - self.origin[0]) / self.resolution).astype(np.int64)
        iy = np.floor((p[:, 1] - self.origin[1]) / self.resolution).astype(np.int64)
        ny, nx = self.hits.shape
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        return np.where(inside, iy, 0), np.where(inside, ix, 0), inside

    def distance_to_occupied(self, xy: F64) -> F64:
        """Distance (m) from each point's cell to the nearest occupied cell; inf outside the grid."""
        iy, ix, inside = self.cells(xy)
        return np.where(inside, self.distance_m[iy, ix], np.inf)

    def observed_at(self, xy: F64) -> B:
        iy, ix, inside = self.cells(xy)
        return inside & self.observed[iy, ix]


def build_grid(scans: Sequence[tuple[F32 | F64, float, float, float]], poses: F64,
               exclude: Sequence[B | None] | None = None, config: GridConfig | None = None) -> OccupancyGrid:
    """The occupancy grid of scans ``(ranges, angle_min, angle_increment, range_max)`` seen from laser
    ``poses`` (n, 3). ``exclude[k]`` marks beams that hit none of the static world (the recording's own
    people): they pass free space up to their end point but add no hit."""
    c = config or GridConfig()
    res = c.resolution_m
    ends, origins, hit_ok, lengths = [], [], [], []
    for k, (ranges, a0, da, rmax) in enumerate(scans):
        r = np.asarray(ranges, dtype=np.float64)
        a = a0 + da * np.arange(len(r)) + poses[k, 2]
        ret = np.isfinite(r) & (r <= c.max_trace_m)
        free_len = np.where(ret, r - res, np.where(np.isfinite(r), c.max_trace_m, min(c.no_return_free_m, rmax)))
        hit = ret.copy()
        if exclude is not None and exclude[k] is not None:
            hit &= ~np.asarray(exclude[k], bool)
        length = np.where(ret, r, free_len)
        ends.append(poses[k, :2] + np.stack([length * np.cos(a), length * np.sin(a)], axis=1))
        origins.append(np.repeat(poses[k, None, :2], len(r), axis=0))
        hit_ok.append(hit)
        lengths.append(np.maximum(free_len, 0.0))
    end = np.concatenate(ends) if ends else np.zeros((0, 2))
    org = np.concatenate(origins) if origins else np.zeros((0, 2))
    hit = np.concatenate(hit_ok) if hit_ok else np.zeros(0, bool)
    free = np.concatenate(lengths) if lengths else np.zeros(0)
    pts = np.concatenate([end, org]) if len(org) else np.zeros((1, 2))
    lo = np.floor(pts.min(axis=0) / res) * res - 1.0
    hi = pts.max(axis=0) + 1.0
    nx, ny = (int(v) for v in np.ceil((hi - lo) / res))
    grid = OccupancyGrid((float(lo[0]), float(lo[1])), res, np.zeros((ny, nx), np.int32),
                         np.zeros((ny, nx), np.int32), np.zeros((ny, nx), bool), np.full((ny, nx), np.inf),
                         np.zeros((ny, nx), bool))
    hits = _count(grid, end[hit])
    # passes: samples one cell apart along each beam, on every ``stride``-th scan (scaled by the stride)
    # so that at most PASS_SAMPLES samples are drawn
    scan_of = np.concatenate([np.full(len(o), k) for k, o in enumerate(origins)]) if origins else np.zeros(0, int)
    n_samples = np.floor(free / res).astype(np.int64)
    stride = max(1, math.ceil(int(n_samples.sum()) / PASS_SAMPLES))
    n_samples[scan_of % stride != 0] = 0
    direction = end - org
    norm = np.hypot(direction[:, 0], direction[:, 1])
    unit = direction / np.where(norm > 0, norm, 1.0)[:, None]
    starts = np.concatenate([[0], np.cumsum(n_samples)])
    beam = np.repeat(np.arange(len(n_samples)), n_samples)
    s = (np.arange(len(beam)) - starts[beam] + 0.5) * res
    passes = stride * _count(grid, org[beam] + unit[beam] * s[:, None])
    hits2 = hits.reshape(ny, nx)
    passes2 = passes.reshape(ny, nx).astype(np.int32)
    occupied = (hits2 >= c.min_hits) & (hits2 >= c.occupied_ratio * (hits2 + passes2))
    if occupied.any():
        distance = ndimage.distance_transform_edt(~occupied) * res
    else:
        distance = np.full((ny, nx), np.inf)
    seen = ndimage.binary_closing((hits2 + passes2) > 0, iterations=OBSERVED_CLOSING)
    return OccupancyGrid(grid.origin, res, hits2.astype(np.int32), passes2, occupied, np.asarray(distance, float),
                         np.asarray(seen | ((hits2 + passes2) > 0)))


def _count(grid: OccupancyGrid, xy: F64) -> NDArray[np.int64]:
    ny, nx = grid.hits.shape
    iy, ix, inside = grid.cells(xy)
    return np.bincount((iy * nx + ix)[inside], minlength=ny * nx)


# --------------------------------------------------------------------------- stationary scanner: traffic


def beam_background(ranges: F32 | F64) -> F64:
    """Static background range of each beam (b,) over scans (n, b): the median reading, no return counted
    as infinitely far (then inf)."""
    r = np.asarray(ranges, dtype=np.float64)
    return np.asarray(np.median(np.where(np.isfinite(r), r, np.inf), axis=0), dtype=np.float64)


def traffic_mask(ranges: F32 | F64, background: F64, margin_m: float = TRAFFIC_MARGIN_M) -> B:
    """Readings (n, b) more than ``margin_m`` nearer than their beam's background: traffic."""
    r = np.asarray(ranges, dtype=np.float64)
    return np.asarray(np.isfinite(r) & (r < background[None, :] - margin_m))


def remove_traffic(ranges: F32, traffic: B) -> F32:
    """Each traffic reading replaced by the same beam's reading in the nearest scan (earlier on a tie)
    in which that beam was not traffic; a beam that is traffic in every scan is left as it is."""
    r = np.asarray(ranges)
    n = r.shape[0]
    idx = np.arange(n)[:, None]
    clear = ~traffic
    prev = np.maximum.accumulate(np.where(clear, idx, -1), axis=0)
    nxt = np.minimum.accumulate(np.where(clear, idx, n)[::-1], axis=0)[::-1]
    d_prev = np.where(prev >= 0, idx - prev, np.iinfo(np.int64).max)
    d_next = np.where(nxt < n, nxt - idx, np.iinfo(np.int64).max)
    src = np.where(d_prev <= d_next, prev, nxt)
    src = np.where((prev < 0) & (nxt >= n), idx, src)
    cols = np.broadcast_to(np.arange(r.shape[1]), r.shape)
    return np.asarray(r[src, cols], dtype=r.dtype)


def traffic_objects(ranges: F32 | F64, traffic_row: B, angle_min: float, angle_increment: float,
                    link_m: float = TRAFFIC_LINK_M, min_beams: int = TRAFFIC_MIN_BEAMS) -> F64:
    """Centroids (m, 2, laser frame) of the traffic objects of one scan (see the module docstring)."""
    r = np.asarray(ranges, dtype=np.float64)
    beams = np.flatnonzero(traffic_row)
    if len(beams) == 0:
        return np.zeros((0, 2))
    a = angle_min + angle_increment * beams
    pts = np.stack([r[beams] * np.cos(a), r[beams] * np.sin(a)], axis=1)
    gap = np.hypot(*np.diff(pts, axis=0).T) if len(pts) > 1 else np.zeros(0)
    new = np.concatenate([[True], (np.diff(beams) > 1) | (gap >= link_m)])
    label = np.cumsum(new) - 1
    size = np.bincount(label)
    cx = np.bincount(label, pts[:, 0]) / size
    cy = np.bincount(label, pts[:, 1]) / size
    keep = size >= min_beams
    return np.stack([cx[keep], cy[keep]], axis=1)


def beams_near(ranges: F32 | F64, angle_min: float, angle_increment: float, centres: F64, radius_m: float) -> B:
    """Beams of one scan whose end points lie within ``radius_m`` of any of ``centres`` (laser frame)."""
    r = np.asarray(ranges, dtype=np.float64)
    out = np.zeros(len(r), bool)
    c = np.asarray(centres, dtype=float).reshape(-1, 2)
    if len(c) == 0:
        return out
    a = angle_min + angle_increment * np.arange(len(r))
    pts = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
    ok = np.isfinite(r)
    d = np.sqrt(((pts[ok, None, :] - c[None, :, :]) ** 2).sum(axis=-1)).min(axis=1)
    out[ok] = d < radius_m
    return out


# --------------------------------------------------------------------------- the whole file


#: Beams ending this close to a labelled person centre (``gt_xy``) or leg (``legs_xy``) are on that person.
PERSON_RADIUS_M = 0.45
LEG_RADIUS_M = 0.25


@dataclass(frozen=True)
class RecordingWorld:
    """The offline world of the scans used: laser ``poses`` (n, 3) in the registered frame (or the fixed
    pose of a stationary scanner), which scans kept their registration guess (``refused``), the occupancy
    grid, the ranges after traffic removal (``ranges``, one array per scan; the recorded ones otherwise),
    and per scan the recording's own people: positions (m, 2, laser frame) and the beams on them."""

    poses: F64
    refused: B
    grid: OccupancyGrid
    ranges: list[F32]
    people: list[F64]
    people_beams: list[B]


def labelled_people(labels: dict[str, NDArray[np.generic]], n: int) -> tuple[list[F64], float]:
    """Per scan (rows 0..n-1), the labelled people of an npz recording in the laser frame: person track
    centres (``gt_*``) or leg centroids (``legs_*``), and the radius of their beams around them."""
    out = [np.zeros((0, 2)) for _ in range(n)]
    if {"gt_scan_index", "gt_xy"} <= set(labels):
        idx, xy, radius = labels["gt_scan_index"], labels["gt_xy"], PERSON_RADIUS_M
    elif {"legs_scan_index", "legs_xy"} <= set(labels):
        idx, xy, radius = labels["legs_scan_index"], labels["legs_xy"], LEG_RADIUS_M
    else:
        return out, 0.0
    idx = np.asarray(idx, np.int64)
    pts = np.asarray(xy, dtype=float).reshape(-1, 2)
    order = np.argsort(idx, kind="stable")
    idx, pts = idx[order], pts[order]
    bounds = np.searchsorted(idx, np.arange(n + 1))
    for k in range(n):
        out[k] = pts[bounds[k]:bounds[k + 1]]
    return out, radius


def offline_world(scans: Sequence[ScanRecord], odom: F64 | None, labels: dict[str, NDArray[np.generic]],
                  *, pose: F64 | None = None, traffic: str = "keep", background: F64 | None = None,
                  registration: RegistrationConfig | None = None, grid: GridConfig | None = None) -> RecordingWorld:
    """The offline world of ``scans`` (the recording's first n scans, with their laser ``odom`` (n, 3) when
    the file has it, and its label arrays). ``pose``: the scanner stood still there (no registration;
    the recording's traffic is found against the per-beam ``background``, by default that of these scans
    (:func:`beam_background`; give that of the whole file when the scans are a part of it), and kept or
    removed, ``traffic``).
    Otherwise the trajectory is registered (see :func:`register_trajectory`) with the labelled people
    left out of the points."""
    n = len(scans)
    people, radius = labelled_people(labels, n)
    on_people = [beams_near(s.ranges, s.angle_min, s.angle_increment, p, radius) for s, p in zip(scans, people,
                                                                                                  strict=True)]
    ranges = [np.asarray(s.ranges, np.float32) for s in scans]
    if pose is not None:
        poses = np.tile(np.asarray(pose, dtype=float), (n, 1))
        refused = np.zeros(n, bool)
        if n and len({len(r) for r in ranges}) == 1:
            stacked = np.stack(ranges)
            moving = traffic_mask(stacked, beam_background(stacked) if background is None else background)
            if traffic == "remove":
                cleaned = remove_traffic(stacked, moving)
                ranges = list(cleaned)
                people = [np.zeros((0, 2)) for _ in range(n)]
                on_people = [np.zeros(len(r), bool) for r in ranges]
            else:
                for k, s in enumerate(scans):
                    objects = traffic_objects(stacked[k], moving[k], s.angle_min, s.angle_increment)
                    people[k] = np.concatenate([people[k], objects])
                    on_people[k] = on_people[k] | moving[k]
    else:
        points = [scan_points(r, s.angle_min, s.angle_increment, ~m) for r, s, m in zip(ranges, scans, on_people,
                                                                                        strict=True)]
        traj = register_trajectory(points, np.array([s.stamp for s in scans]), odom, config=registration)
        poses, refused = traj.poses, traj.refused
    occupancy = build_grid([(r, s.angle_min, s.angle_increment, s.range_max) for r, s in zip(ranges, scans,
                                                                                           strict=True)],
                           poses, exclude=on_people, config=grid)
    return RecordingWorld(poses, refused, occupancy, ranges, people, on_people)
