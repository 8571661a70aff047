"""Distance clustering of the moving points and the local-minima filter (paper section II, eq. 7).

The moving points Z*_mov(k) of one scan are taken in beam order and split into clusters
C_SEG(k) = {c_1 … c_q} wherever the Euclidean distance between consecutive points exceeds
``ClusteringConfig.break_distance_m`` (0.3 m by default: wider than the gap between the points of one leg
at 9.6 m, 0.5° resolution (0.08 m), narrower than a typical gap between a person and a wall).

The local-minima filter (eq. 7) smooths the whole raw scan Z_laser(k) by convolution with a normalised
binomial kernel, finds the local minima L*_min(k) of the smoothed ranges and keeps only the clusters that
contain at least one local-minimum beam. Beams without a return (NaN) count as ``range_max`` for the
smoothing (no return is far). A plateau of equal smoothed ranges counts as a minimum at every beam of it
whose two neighbours are not both lower or equal (``s[i] <= s[i±1]`` with at least one strict).

Each kept cluster gets its centre of gravity (the mean of its points).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
B = NDArray[np.bool_]


@dataclass(frozen=True)
class ClusteringConfig:
    #: split consecutive moving points (beam order) farther apart than this (m)
    break_distance_m: float = 0.3
    #: width (beams, odd) of the binomial smoothing kernel of eq. 7
    smoothing_beams: int = 5
    #: keep only clusters that contain a local minimum of the smoothed scan (eq. 7)
    local_minima_filter: bool = True
    #: clusters with fewer points are dropped (1: keep every cluster, as the paper does)
    min_points: int = 1


@dataclass
class ClusterSet:
    """Clusters of one scan: points concatenated in beam order, ``offsets`` (q+1), beams of the points."""

    points: F64  # (p, 2)
    beams: I64  # (p,)
    offsets: I64  # (q+1,)
    cog: F64  # (q, 2)

    @property
    def count(self) -> int:
        return len(self.offsets) - 1

    @property
    def beam_span(self) -> I64:
        """[first, last] beam index of each cluster, (q, 2)."""
        if self.count == 0:
            return np.zeros((0, 2), dtype=np.int64)
        return np.stack([self.beams[self.offsets[:-1]], self.beams[self.offsets[1:] - 1]], axis=1)


def binomial_kernel(width: int) -> F64:
    """Normalised binomial kernel of odd ``width`` (1, 3: [1 2 1]/4, 5: [1 4 6 4 1]/16, …)."""
    if width < 1 or width % 2 == 0:
        raise ValueError(f"smoothing width must be odd and positive, got {width}")
    k = np.array([1.0])
    for _ in range(width - 1):
        k = np.convolve(k, [1.0, 1.0])
    return k / k.sum()


def smooth_scan(ranges: F64, range_max: float, width: int = 5) -> F64:
    """The convolution-smoothed scan of eq. 7 (NaN read as ``range_max``; edges padded by repetition)."""
    r = np.where(np.isfinite(ranges), ranges, range_max).astype(float)
    if r.size == 0:
        return r
    half = width // 2
    padded = np.pad(r, half, mode="edge")
    return np.convolve(padded, binomial_kernel(width), mode="valid")


def local_minima(smoothed: F64) -> B:
    """Beams where the smoothed scan has a local minimum: L*_min(k) of eq. 7, as a mask."""
    s = np.asarray(smoothed, dtype=float)
    if s.size < 3:
        return np.zeros(s.size, dtype=bool)
    left = np.concatenate([[np.inf], s[:-1]])
    right = np.concatenate([s[1:], [np.inf]])
    return (s <= left) & (s <= right) & ((s < left) | (s < right))


def distance_clusters(points: F64, beams: I64, break_distance_m: float) -> I64:
    """Split points (already in beam order) into clusters; returns ``offsets`` (q+1)."""
    p = len(points)
    if p == 0:
        return np.zeros(1, dtype=np.int64)
    jumps = np.linalg.norm(np.diff(points, axis=0), axis=1) > break_distance_m
    starts = np.flatnonzero(np.concatenate([[True], jumps]))
    return np.concatenate([starts, [p]]).astype(np.int64)


def cluster_moving_points(points: F64, beams: I64, ranges: F64, range_max: float,
                          config: ClusteringConfig | None = None) -> ClusterSet:
    """Section II: distance clusters of the moving points, filtered by eq. 7, with centres of gravity.

    ``points`` (m, 2) and ``beams`` (m,) are the moving points and their beam indices; ``ranges`` is the
    whole raw scan Z_laser(k) used for the local minima.
    """
    cfg = config or ClusteringConfig()
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    bm = np.asarray(beams, dtype=np.int64).reshape(-1)
    order = np.argsort(bm, kind="stable")
    pts, bm = pts[order], bm[order]
    offsets = distance_clusters(pts, bm, cfg.break_distance_m)
    counts = np.diff(offsets)
    keep = counts >= cfg.min_points
    if cfg.local_minima_filter and len(counts):
        minima = local_minima(smooth_scan(np.asarray(ranges, dtype=float), range_max, cfg.smoothing_beams))
        at_min = minima[np.clip(bm, 0, len(minima) - 1)] & (bm >= 0) & (bm < len(minima))
        keep &= np.add.reduceat(at_min.astype(np.int64), offsets[:-1]) > 0  # eq. 7: c_t ∩ L*_min ≠ ∅
    return select_clusters(pts, bm, offsets, keep)


def select_clusters(points: F64, beams: I64, offsets: I64, keep: B) -> ClusterSet:
    """Keep the clusters of ``keep`` (q,) and compute their centres of gravity."""
    counts = np.diff(offsets)
    seg = np.repeat(np.arange(len(counts)), counts)
    point_keep = keep[seg] if len(seg) else np.zeros(0, dtype=bool)
    kept_counts = counts[keep]
    new_offsets = np.concatenate([[0], np.cumsum(kept_counts)]).astype(np.int64)
    pts = points[point_keep]
    bm = beams[point_keep]
    if len(kept_counts):
        cog = np.add.reduceat(pts, new_offsets[:-1], axis=0) / kept_counts[:, None]
    else:
        cog = np.zeros((0, 2))
    return ClusterSet(points=pts, beams=bm, offsets=new_offsets, cog=cog)
