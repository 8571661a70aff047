"""Measurement model of the tracker: the noise of a cluster's centre of gravity (R of the IMM's update).

The centre of gravity of a cluster is not its target's centre: it lies on the visible surface (a disc's
front arc, a box's near face, the legs the scanner sees) and it moves as the view changes (a leg swings or
is occluded, the scanner sees another face). docs/evaluation.md "The measurement model" measures that
error on the generated scenes; what a frame-to-frame filter sees of it (the innovation) grows as the
cluster has fewer points, and with a small extent (one leg instead of two). R per axis of a cluster:

    σ² = sigma_floor² + sigma_point² / n + (sigma_extent · extent)² + (sigma_range · range)²

n its points, extent the distance between its first and last point (the points come in beam order), range
its distance from the laser (``tracker.measurement``); with ``pose``, plus what the robot's own pose
error of the scan does to a point at that range. Off (``per_cluster`` false), R is the constant
``tracker.imm.sigma_z``² I of the paper's filters.

The strongest predictor of a large innovation is the change of the cluster's extent since the track's
previous cluster: a leg swings out of or into the other's shadow, another face of a box comes into view,
and the centre of gravity moves by about half that change with the body standing still. So the R of
cluster m *for track t* is (T × M; :func:`extent_change_variance`)

    σ²_tm = σ²_m + (sigma_dextent · |extent_m − extent_t|)²

extent_t that of the track's latest hit's cluster. With ``per_cluster`` a track's R is the σ²_tm of this
frame's cluster that fits it best (``from_best``) or that of its latest hit. Confirmation's mean d² (rule 5
of services/tracker/management.py) reads the same change term on top of σ_z² (or of the cluster's own σ²_m
with ``confirm_in_model``): a leg's swing is inside its R, and what the rule still rejects is a track that
jumps while its clusters keep their shape (clutter, a wall end, a jump to another object of that size).
A larger σ²_m of sparse clusters alone would excuse the jumps of sparse clutter, so it stays out of the
rule by default. With ``swing_only`` the rule takes the change term only for a change that reverses the
track's previous one (:func:`reverses`): a leg's swing returns, while the end of a wall seen from a moving
robot grows steadily and its centre of gravity drifts with it, which is the apparent motion the rule must
not excuse.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from common.config import MeasurementParams

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


def cluster_geometry(points: F64, offsets: I64, cog: F64, laser_xy: F64) -> tuple[F64, F64, F64]:
    """Points n, extent (first to last point) and range (centre of gravity to the laser) of each cluster,
    (q,) each, of clusters concatenated in ``points`` (p, 2) with ``offsets`` (q + 1)."""
    n = np.diff(offsets).astype(float)
    q = n.size
    extent = np.zeros(q)
    nonempty = n > 0
    if q and points.shape[0]:
        first = points[offsets[:-1][nonempty]]
        last = points[offsets[1:][nonempty] - 1]
        extent[nonempty] = np.hypot(*(last - first).T)
    rng = np.hypot(*(np.asarray(cog, dtype=float).reshape(-1, 2) - laser_xy).T) if q else np.zeros(0)
    return n, extent, rng


def cog_variance(n: F64, extent: F64, rng: F64, cfg: MeasurementParams, pose_sigma: F64 | None = None) -> F64:
    """σ² per axis of each cluster's centre of gravity (module docstring), (q,); with ``cfg.pose`` plus
    σ_t² + (range · σ_θ)² of the scan's motion estimate ``pose_sigma`` (σ_t m, σ_θ rad)."""
    n, extent, rng = (np.asarray(a, dtype=float) for a in (n, extent, rng))
    var = (cfg.sigma_floor**2 + cfg.sigma_point**2 / np.maximum(n, 1.0) + (cfg.sigma_extent * extent) ** 2
           + (cfg.sigma_range * rng) ** 2)
    if cfg.pose and pose_sigma is not None:
        var = var + pose_sigma[0] ** 2 + (rng * pose_sigma[1]) ** 2
    return var


def extent_change_variance(extent: F64, track_extent: F64, cfg: MeasurementParams) -> F64:
    """(sigma_dextent · |extent_m − extent_t|)² (T, M), the term of σ²_tm that cluster m has for track t
    (module docstring): ``extent`` (M,) of the clusters, ``track_extent`` (T,) of each track's latest hit's
    cluster (NaN, not known: no term)."""
    d = np.abs(np.asarray(extent, dtype=float)[None, :] - np.asarray(track_extent, dtype=float)[:, None])
    return (cfg.sigma_dextent * np.where(np.isfinite(d), d, 0.0)) ** 2


def reverses(extent: F64, track_extent: F64, track_change: F64) -> NDArray[np.bool_]:
    """(T, M): cluster m's extent change for track t has the opposite sign of the track's change at its
    latest hit (a leg hides and shows again: a swing returns; the end of a wall seen from a moving robot
    grows or shrinks steadily); False where either is not known or zero."""
    d = np.asarray(extent, dtype=float)[None, :] - np.asarray(track_extent, dtype=float)[:, None]
    with np.errstate(invalid="ignore"):
        return np.asarray(d * np.asarray(track_change, dtype=float)[:, None] < 0.0)
