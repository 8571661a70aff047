"""Distance clustering of the moving points and the local-minima filter (paper section II, eq. 7).

The moving points Z*_mov(k) of one scan are taken in beam order and split into clusters
C_SEG(k) = {c_1 … c_q} wherever the Euclidean distance between consecutive points exceeds
``classifier.clustering.break_distance_m`` (0.5 m by default). Only moving points are clustered (the walls are
background), so the break decides what one target is: a walking person's two legs are one cluster, the
paper's "people's legs" cluster (Fig. 3 D), and its centre of gravity measures the person. In mid-stride the
legs are up to ~0.45 m apart (0.2 m across the walking direction, up to 0.38 m along it), so a 0.3 m break
splits a person into two leg clusters about half of the time: two tracks per person, and a measurement
that jumps between the legs. 0.5 m keeps the points of one leg (0.08 m apart at 9.6 m and 0.5°) and both
legs of a person together, and still separates people walking side by side at a normal distance.

The local-minima filter (eq. 7) smooths the whole raw scan Z_laser(k) by convolution with a normalised
binomial kernel, finds the local minima L*_min(k) of the smoothed ranges and keeps only the clusters that
contain at least one local-minimum beam. Beams without a return (NaN) count as ``range_max`` for the
smoothing (no return is far). A plateau of equal smoothed ranges counts as a minimum at every beam of it
whose two neighbours are not both lower or equal (``s[i] <= s[i±1]`` with at least one strict). The first
and last beams are never minima: a scan that falls towards the edge of the field of view says nothing about
what lies beyond it (a wall seen at an ever shallower angle would otherwise "have a minimum" there).

A moving cluster is often only part of its object: the edge of a box that slides over the far wall, the
leading face of a robot coming slowly towards the scanner, the one leg of a person the background has not
absorbed. The object's local minimum then lies on its non-moving part, next to the cluster. With
``classifier.clustering.minimum_search_m > 0`` (and the scan's angular step known) a cluster also passes when a
local minimum lies on the same object of the raw scan — the run of consecutive beams without a range jump
over ``break_distance_m`` that holds the cluster — within ``minimum_search_m`` of one of its points. A
moving point on a wall still needs a minimum of that wall within this distance of it; 0 is eq. 7 strictly.

Each kept cluster gets its centre of gravity (the mean of its points).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from common.blocks import row_blocks
from common.config import ClusteringParams
from common.geometry import column_pairs, row_norms

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
B = NDArray[np.bool_]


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
        return column_pairs(self.beams[self.offsets[:-1]], self.beams[self.offsets[1:] - 1])


def binomial_kernel(width: int) -> F64:
    """Normalised binomial kernel of odd ``width`` (1, 3: [1 2 1]/4, 5: [1 4 6 4 1]/16, …)."""
    if width < 1 or width % 2 == 0:
        raise ValueError(f"smoothing width must be odd and positive, got {width}")
    k = np.array([1.0])
    for _ in range(width - 1):
        k = np.convolve(k, [1.0, 1.0])
    return k / k.sum()


@lru_cache(maxsize=8)
def _smoothing_kernel(width: int) -> F64:
    """:func:`binomial_kernel`, computed once per width (read-only)."""
    k = binomial_kernel(width)
    k.flags.writeable = False
    return k


def smooth_scan(ranges: F64, range_max: float, width: int = 5) -> F64:
    """The convolution-smoothed scan of eq. 7 (NaN read as ``range_max``; edges padded by repetition)."""
    r = np.where(np.isfinite(ranges), ranges, range_max).astype(float)
    if r.size == 0:
        return r
    kernel = _smoothing_kernel(width)  # checks the width
    half = width // 2
    # np.pad(r, half, mode="edge"), without its argument handling
    padded = np.concatenate([np.full(half, r[0]), r, np.full(half, r[-1])])
    return np.convolve(padded, kernel, mode="valid")


def local_minima(smoothed: F64) -> B:
    """Beams where the smoothed scan has a local minimum: L*_min(k) of eq. 7, as a mask."""
    s = np.asarray(smoothed, dtype=float)
    if s.size < 3:
        return np.zeros(s.size, dtype=bool)
    left = np.concatenate([[np.inf], s[:-1]])
    right = np.concatenate([s[1:], [np.inf]])
    out = (s <= left) & (s <= right) & ((s < left) | (s < right))
    out[[0, -1]] = False  # the first and last beam: what lies beyond the field of view is unknown
    return out


def distance_clusters(points: F64, beams: I64, break_distance_m: float) -> I64:
    """Split points (already in beam order) into clusters; returns ``offsets`` (q+1)."""
    p = len(points)
    if p == 0:
        return np.zeros(1, dtype=np.int64)
    step = points[1:] - points[:-1]
    jumps = row_norms(step) > break_distance_m  # np.linalg.norm(np.diff(points, axis=0), axis=1)
    starts = np.concatenate([[True], jumps]).nonzero()[0]
    return np.concatenate([starts, [p]]).astype(np.int64)


def scan_objects(ranges: F64, break_distance_m: float) -> I64:
    """Object label (n,) of each beam of the raw scan: runs of consecutive returns without a range jump over
    ``break_distance_m`` (a beam without a return is an object of its own)."""
    r = np.asarray(ranges, dtype=float)
    finite = np.isfinite(r)
    jump = np.ones(r.size, dtype=bool)
    jump[1:] = ~(finite[1:] & finite[:-1]) | (np.abs(np.diff(np.where(finite, r, 0.0))) > break_distance_m)
    return np.cumsum(jump) - 1


def near_object_minimum(bm: I64, offsets: I64, ranges: F64, minima: B, angle_increment: float,
                        break_distance_m: float, search_m: float) -> B:
    """Per cluster (beams ``bm`` in clusters ``offsets``): is there a local minimum of the raw scan on the
    same object (consecutive beams without a range jump over ``break_distance_m``) within ``search_m`` of
    one of the cluster's beams? Distances between beams i, j at ranges r_i, r_j are taken as
    hypot(r_i·Δφ, r_i − r_j), Δφ = |i − j|·|angle_increment| (module docstring)."""
    n = len(ranges)
    q = len(offsets) - 1
    m_idx = minima.nonzero()[0]
    if q == 0 or m_idx.size == 0 or n == 0:
        return np.zeros(q, dtype=bool)
    r = np.asarray(ranges, dtype=float)
    finite = np.isfinite(r)
    obj = scan_objects(r, break_distance_m)
    b_all = np.minimum(np.maximum(bm, 0), n - 1)  # np.clip's values, without its wrapper
    ok = np.zeros(b_all.size, dtype=bool)
    for rows in row_blocks(b_all.size, m_idx.size):  # (points, minima) in bounded blocks (common.blocks)
        b = b_all[rows]
        same = obj[b][:, None] == obj[m_idx][None, :]  # (points, minima)
        dphi = np.abs(b[:, None] - m_idx[None, :]) * abs(angle_increment)
        rb = np.where(finite[b], r[b], np.inf)[:, None]
        dist = np.hypot(rb * dphi, rb - np.where(finite[m_idx], r[m_idx], np.inf)[None, :])
        ok[rows] = (same & (dist <= search_m)).any(axis=1)
    return np.add.reduceat(ok.astype(np.int64), offsets[:-1]) > 0


def compact_objects(ranges: F64, angle_increment: float, break_distance_m: float, max_extent_m: float,
                    min_beams: int) -> tuple[I64, B]:
    """The object label of each beam (:func:`scan_objects`) and, per object, whether it is compact and stands
    out of the scan: its end points at most ``max_extent_m`` apart, at least ``min_beams`` beams, and one of
    its ends a jump to a farther return (or to no return), i.e. in front of what lies beside it (module
    docstring)."""
    r = np.asarray(ranges, dtype=float)
    n = r.size
    obj = scan_objects(r, break_distance_m)
    starts = np.flatnonzero(np.r_[True, obj[1:] != obj[:-1]])
    ends = np.r_[starts[1:], n] - 1
    ra, rb = r[starts], r[ends]
    dphi = (ends - starts) * abs(angle_increment)
    with np.errstate(invalid="ignore"):
        extent = np.sqrt(np.maximum(ra * ra + rb * rb - 2.0 * ra * rb * np.cos(dphi), 0.0))
        ok = np.isfinite(extent) & (extent <= max_extent_m) & (ends - starts + 1 >= min_beams)
    far = np.where(np.isfinite(r), r, np.inf)
    left = np.r_[-np.inf, far[starts[1:] - 1]]  # the scan's edges say nothing of what lies beyond them
    right = np.r_[far[ends[:-1] + 1], -np.inf]
    return obj, ok & ((left > ra) | (right > rb))


def on_compact_object(bm: I64, offsets: I64, obj: I64, ok: B) -> B:
    """Per cluster (beams ``bm`` in clusters ``offsets``): does one of its beams lie on an object that
    :func:`compact_objects` found compact (labels ``obj``, per object ``ok``)?"""
    if len(offsets) < 2 or obj.size == 0:
        return np.zeros(max(len(offsets) - 1, 0), dtype=bool)
    b = np.clip(bm, 0, obj.size - 1)
    return np.add.reduceat(ok[obj[b]].astype(np.int64), offsets[:-1]) > 0


def cluster_moving_points(points: F64, beams: I64, ranges: F64, range_max: float,
                          config: ClusteringParams | None = None,
                          angle_increment: float | None = None) -> ClusterSet:
    """Section II: distance clusters of the moving points, filtered by eq. 7, with centres of gravity.

    ``points`` (m, 2) and ``beams`` (m,) are the moving points and their beam indices; ``ranges`` is the
    whole raw scan Z_laser(k) used for the local minima; ``angle_increment`` (rad) lets eq. 7 look for the
    minimum on the rest of a partly moving object, or accept a cluster on a compact object (module
    docstring; None: eq. 7 strictly).
    """
    cfg = config or ClusteringParams()
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    bm = np.asarray(beams, dtype=np.int64).reshape(-1)
    order = np.argsort(bm, kind="stable")
    pts, bm = pts.take(order, axis=0), bm[order]  # take: the rows that pts[order] copies, faster
    offsets = distance_clusters(pts, bm, cfg.break_distance_m)
    counts = offsets[1:] - offsets[:-1]
    keep = counts >= cfg.min_points
    if cfg.min_object_beams > 1 and len(counts):  # only on narrow objects: a leg at range, a mixed pixel
        obj = scan_objects(np.asarray(ranges, dtype=float), cfg.break_distance_m)
        wide = np.bincount(obj)[obj] >= cfg.min_object_beams
        on_wide = wide[np.minimum(np.maximum(bm, 0), obj.size - 1)]
        keep &= np.add.reduceat(on_wide.astype(np.int64), offsets[:-1]) > 0
    if cfg.local_minima_filter and len(counts):
        minima = local_minima(smooth_scan(np.asarray(ranges, dtype=float), range_max, cfg.smoothing_beams))
        at_min = minima[np.minimum(np.maximum(bm, 0), len(minima) - 1)] & (bm >= 0) & (bm < len(minima))
        passes = np.add.reduceat(at_min.astype(np.int64), offsets[:-1]) > 0  # eq. 7: c_t ∩ L*_min ≠ ∅
        if angle_increment is not None and cfg.minimum_search_m > 0 and np.count_nonzero(passes) < passes.size:
            passes |= near_object_minimum(bm, offsets, np.asarray(ranges, dtype=float), minima,
                                          float(angle_increment), cfg.break_distance_m, cfg.minimum_search_m)
        if angle_increment is not None and cfg.compact_object_m > 0 and np.count_nonzero(passes) < passes.size:
            obj, ok = compact_objects(np.asarray(ranges, dtype=float), float(angle_increment), cfg.break_distance_m,
                                      cfg.compact_object_m, cfg.compact_object_min_beams)
            passes |= (counts >= cfg.compact_object_min_points) & on_compact_object(bm, offsets, obj, ok)
        keep &= passes
    return select_clusters(pts, bm, offsets, keep)


def select_clusters(points: F64, beams: I64, offsets: I64, keep: B) -> ClusterSet:
    """Keep the clusters of ``keep`` (q,) and compute their centres of gravity."""
    counts = offsets[1:] - offsets[:-1]
    seg = np.arange(len(counts)).repeat(counts)
    point_keep = keep[seg] if len(seg) else np.zeros(0, dtype=bool)
    kept_counts = counts[keep]
    new_offsets = np.concatenate([[0], np.cumsum(kept_counts)]).astype(np.int64)
    pts = points.compress(point_keep, axis=0)  # the rows of points[point_keep], faster
    bm = beams[point_keep]
    if len(kept_counts):
        cog = np.add.reduceat(pts, new_offsets[:-1], axis=0) / kept_counts[:, None]
    else:
        cog = np.zeros((0, 2))
    return ClusterSet(points=pts, beams=bm, offsets=new_offsets, cog=cog)
