"""Frame-to-frame scan registration (paper section I.B step 2): kiss-icp's point-to-point ICP on the 2D
scan points (as 3D points with z = 0), started from the odometry motion, with checks.

kiss-icp's ``Registration.align_points_to_map`` always returns a pose; it never says it failed. So every
result is checked here: enough points in both frames, the fraction of current points whose nearest
neighbour in the previous frame is within ``icp_inlier_distance_m`` (scipy cKDTree), the RMS distance of
those inliers, no loss of inliers against the initial guess, and (when the guess came from odometry) a
correction no larger than ``icp_max_correction_*``. A poor match falls back to the initial guess and says so.

Poses are planar (x, y, θ); ``delta`` is always the pose of the current laser frame in the previous one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from kiss_icp.pybind import kiss_icp_pybind
from numpy.typing import NDArray

from common.config import RegistrationParams
from common.geometry import compose, matrix_to_pose, pose_to_matrix, relative, transform_points
from common.kdtree import cKDTree  # scipy's, without the rest of scipy.spatial (docs/performance.md)

F64 = NDArray[np.float64]


def densify(points: F64, max_gap_m: float, step_m: float) -> F64:
    """The scan points (m, 2), in beam order, with extra points every ``step_m`` along the segments between
    consecutive points closer than ``max_gap_m``. Point-to-point ICP of one scan against another sampled
    at the same bearings is biased toward zero motion along walls (each point finds its same-bearing
    twin); against the densified surface the nearest point is the foot of the perpendicular."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if pts.shape[0] < 2 or step_m <= 0.0:
        return pts
    seg = pts[1:] - pts[:-1]  # np.diff's own subtraction, without its argument handling
    gap = np.hypot(seg[:, 0], seg[:, 1])
    extra = np.where(gap < max_gap_m, np.ceil(gap / step_m).astype(np.int64) - 1, 0)
    extra = np.maximum(extra, 0)
    if not np.count_nonzero(extra):
        return pts
    rep = np.arange(seg.shape[0]).repeat(extra)
    k = np.arange(rep.size) - (extra.cumsum() - extra).repeat(extra) + 1
    t = k / (extra[rep] + 1.0)
    # rows by take: the copies pts[rep] and seg[rep] make, several times faster for rows of two
    return np.concatenate([pts, pts.take(rep, axis=0) + t[:, None] * seg.take(rep, axis=0)])


#: Far more than the rounding of a distance of points some metres from the laser (≈ 1e-15 m): the margin of
#: :meth:`FrameRegistration._guess_inliers`'s triangle inequality.
_ROUNDING_M = 1e-9


def _moved(pts: F64, delta: F64) -> F64:
    """Points (m, 2) of the current laser frame in the frame of the reference, for the motion ``delta``."""
    c, s = math.cos(float(delta[2])), math.sin(float(delta[2]))
    return pts @ np.array([[c, s], [-s, c]]) + delta[:2]


def _fraction_and_rms(d: F64) -> tuple[float, float]:
    """Inlier fraction and RMS inlier distance of nearest-neighbour distances ``d`` (inf: no inlier)."""
    n = d.shape[0]
    inl = np.isfinite(d)
    count = int(np.count_nonzero(inl))
    frac = count / n if n else 0.0  # = inl.mean(): an exact integer count over n
    sq = d[inl] ** 2
    rms = float(np.sqrt(sq.sum() / sq.size)) if count else math.inf  # np.mean's own two steps
    return frac, rms


def _as_3d(points: F64) -> F64:
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    out = np.zeros((pts.shape[0], 3))
    out[:, :2] = pts
    return out


@dataclass
class RegistrationResult:
    """One frame-to-frame registration. ``delta`` is what the caller should use (ICP, or the guess on
    fallback); ``icp_delta`` what ICP returned; ``inliers`` a fraction of the current points."""

    delta: F64
    icp_delta: F64
    icp_used: bool
    fallback: bool
    inliers: float
    inliers_guess: float
    residual: float
    n_points: int
    reason: str = ""


class FrameRegistration:
    """ICP of each scan against the previous one (the paper's frame-to-frame alignment).

    Call :meth:`register` once per frame with the current points (laser frame, (m, 2)) and the initial
    guess of the motion; it keeps the current frame as the reference for the next call."""

    def __init__(self, config: RegistrationParams | None = None) -> None:
        self.config = config or RegistrationParams()
        c = self.config
        self._icp = kiss_icp_pybind._Registration(max_num_iterations=c.max_iterations,
                                                  convergence_criterion=c.convergence,
                                                  max_num_threads=c.threads)
        self._prev: F64 | None = None
        self._prev_tree: Any = None  # a cKDTree of the reference
        self._prev_map: object | None = None
        #: the reference scans of the local map, oldest first: (laser pose, points in its laser frame)
        self._history: list[tuple[F64, F64]] = []

    def reset(self) -> None:
        self._prev = self._prev_tree = self._prev_map = None
        self._history = []

    @property
    def has_reference(self) -> bool:
        return self._prev is not None

    @property
    def reference_pose(self) -> F64:
        """The laser pose of the newest reference scan (the origin when none was given)."""
        return self._history[-1][0].copy() if self._history else np.zeros(3)

    def set_reference(self, points: F64, pose: F64 | None = None) -> None:
        """Make ``points`` (laser frame, (m, 2)) the previous frame; ``pose`` is that laser's pose (needed by
        the local map, ``local_map_points``: the reference then holds the scans before it as well, moved into
        its frame by their poses, until it has that many points)."""
        c = self.config
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        here = np.zeros(3) if pose is None else np.asarray(pose, dtype=np.float64).copy()
        self._history = [*self._history, (here, pts)] if c.local_map_points > 0 and pose is not None else [(here, pts)]
        # the newest scans until the map holds local_map_points points (or local_map_frames scans)
        keep, count = 0, 0
        for _, p in reversed(self._history):
            keep += 1
            count += p.shape[0]
            if count >= c.local_map_points or keep >= c.local_map_frames:
                break
        self._history = self._history[-keep:]
        self._prev = pts
        self._prev_map = None
        self._prev_tree = None
        if count >= c.min_points:
            # each scan densified along its own surfaces (in beam order), then moved into the newest frame
            dense = [densify(p, c.densify_gap_m, c.densify_step_m) for _, p in self._history]
            dense = [d if k == len(dense) - 1 else transform_points(relative(here, self._history[k][0]), d)
                     for k, d in enumerate(dense)]
            ref = np.concatenate(dense) if len(dense) > 1 else dense[0]
            # unbalanced sliding-midpoint tree with 32-point leaves: quicker to build, the same exact
            # nearest-neighbour distances (a k-d tree's shape changes only the search, not the distances)
            self._prev_tree = cKDTree(ref, leafsize=32, balanced_tree=False)
            vmap = kiss_icp_pybind._VoxelHashMap(voxel_size=self.config.voxel_size_m,
                                                 max_distance=1e9, max_points_per_voxel=c.map_points_per_voxel)
            vmap._add_points(kiss_icp_pybind._Vector3dVector(_as_3d(ref)))
            self._prev_map = vmap

    def _distances(self, moved: F64) -> F64:
        """The nearest-neighbour distance of each point (laser frame of the reference) to the reference, inf
        beyond ``inlier_distance_m``."""
        assert self._prev_tree is not None
        d, _ = self._prev_tree.query(moved, k=1, distance_upper_bound=self.config.inlier_distance_m)
        return np.asarray(d)

    def _inlier_stats(self, pts: F64, *deltas: F64) -> list[tuple[float, float]]:
        """Inlier fraction and RMS inlier distance of ``pts`` moved by each delta into the previous frame
        (one tree query for all of them)."""
        d_all = self._distances(np.concatenate([_moved(pts, delta) for delta in deltas]))
        n = pts.shape[0]
        return [_fraction_and_rms(d_all[k * n:(k + 1) * n]) for k in range(len(deltas))]

    def _guess_inliers(self, pts: F64, guess: F64, moved: F64, d: F64) -> float:
        """The inlier fraction of ``pts`` moved by ``guess``, given ``moved``, the same points moved by another
        delta, and their distances ``d``: what :meth:`_inlier_stats` says for ``guess``. A point's distance to
        the reference changes by at most how far the point moved (triangle inequality), so a point whose
        distance plus that shift is inside the bound (by far more than rounding) is an inlier at the guess
        too; only the others are looked up in the tree (after a good ICP, a few in a hundred)."""
        at_guess = _moved(pts, guess)
        shift = np.hypot(at_guess[:, 0] - moved[:, 0], at_guess[:, 1] - moved[:, 1])
        sure = d + shift < self.config.inlier_distance_m - _ROUNDING_M
        rest = ~sure
        count = pts.shape[0] - int(np.count_nonzero(rest))
        if count < pts.shape[0]:
            count += int(np.count_nonzero(np.isfinite(self._distances(at_guess.compress(rest, axis=0)))))
        return count / pts.shape[0] if pts.shape[0] else 0.0

    def register(self, points: F64, guess: F64, guess_from_odometry: bool = True) -> RegistrationResult:
        """Align ``points`` (the current frame) to the previous frame, starting from ``guess``, and make them
        the reference of the next call."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        result = self.align(pts, guess, guess_from_odometry)
        if self.config.enabled:
            self.set_reference(pts, compose(self.reference_pose, result.delta))
        return result

    def align(self, points: F64, guess: F64, guess_from_odometry: bool = True) -> RegistrationResult:
        """Align ``points`` (the current frame) to the reference, starting from ``guess``; the reference stays."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        return self._register(pts, np.asarray(guess, dtype=np.float64), guess_from_odometry)

    def _register(self, pts: F64, guess: F64, from_odom: bool) -> RegistrationResult:
        c = self.config
        n = int(pts.shape[0])

        def fallback(reason: str, icp: F64 | None = None, inl: float = 0.0, inl_g: float = 0.0,
                     res: float = math.inf) -> RegistrationResult:
            return RegistrationResult(delta=guess.copy(), icp_delta=guess.copy() if icp is None else icp,
                                      icp_used=False, fallback=True, inliers=inl, inliers_guess=inl_g,
                                      residual=res, n_points=n, reason=reason)

        if not c.enabled:
            return RegistrationResult(delta=guess.copy(), icp_delta=guess.copy(), icp_used=False,
                                      fallback=False, inliers=math.nan, inliers_guess=math.nan,
                                      residual=math.nan, n_points=n, reason="disabled")
        if self._prev_map is None or self._prev_tree is None or n < c.min_points:
            return fallback("too_few_points")
        source = kiss_icp_pybind._Vector3dVector(_as_3d(pts))
        if c.source_voxel_m > 0.0:  # as kiss-icp does: register a voxel-downsampled source
            source = kiss_icp_pybind._voxel_down_sample(source, c.source_voxel_m)
        out = self._icp._align_points_to_map(points=source,
                                             voxel_map=self._prev_map, initial_guess=pose_to_matrix(guess),
                                             max_correspondance_distance=c.max_correspondence_m,
                                             kernel=c.kernel_m)
        icp = matrix_to_pose(np.asarray(out))
        if not np.isfinite(icp).all():
            return fallback("not_finite")
        moved = _moved(pts, icp)
        d = self._distances(moved)
        inl, res = _fraction_and_rms(d)
        inl_g = self._guess_inliers(pts, guess, moved, d)  # what _inlier_stats(pts, guess) says
        corr = relative(guess, icp)
        if inl < c.min_inlier_fraction:
            return fallback("few_inliers", icp, inl, inl_g, res)
        if res > c.max_residual_m:
            return fallback("residual", icp, inl, inl_g, res)
        if inl < inl_g - c.inlier_loss:
            return fallback("worse_than_guess", icp, inl, inl_g, res)
        if from_odom and (math.hypot(corr[0], corr[1]) > c.max_correction_m
                          or abs(corr[2]) > math.radians(c.max_correction_deg)):
            return fallback("large_correction", icp, inl, inl_g, res)
        return RegistrationResult(delta=icp, icp_delta=icp, icp_used=True, fallback=False, inliers=inl,
                                  inliers_guess=inl_g, residual=res, n_points=n)
