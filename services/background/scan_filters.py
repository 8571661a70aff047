"""Filters of the raw scan before background attenuation: added to the paper's method for real scanners.

Dropouts. A run of no-return beams between two close returns is a dark or shiny spot on one surface, not free
space behind it (:func:`fill_dropouts`, ``background.free_space.dropout_gap_m``).

Veiling points (mixed pixels). Where a beam's footprint falls on a depth edge, the scanner reports a range
between the near and the far surface: a point on neither, which no background holds and which flickers
from scan to scan, so eq. 4 finds it nearer than the far surface and calls it moving. The filter is the
one robotics users know from ROS ``laser_filters`` (``ScanShadowsFilter``): for beams i and j = i ± k
(k ≤ window) with ranges r_i, r_j, the line from point j to point i makes the angle

    θ = atan2(r_j sin(k Δφ), r_i − r_j cos(k Δφ))

with the beam of i (0 < θ < π). A surface seen head-on gives θ ≈ 90°; a point strung along the beam behind
or in front of its neighbour gives θ near 0 or π. Where θ < θ_min or θ > π − θ_min the farther point of
the pair is veiling (the nearer one is the edge of the near surface). A surface seen at less than θ_min
from grazing goes too: it is itself a source of spurious range jumps under motion.

Grazing surfaces. The pairwise test cannot tell a mixed pixel from a surface seen at a grazing angle: both
are points strung along the beams. But a mixed pixel is one beam (a pair of them with the far edge point, a
few with a wider window) between two surfaces, at a range anywhere between them, while a surface seen at a
grazing angle is a long run of consecutive "veiling" points on one straight line (the side of a cart or a
wall seen edge-on). With ``surface_min_points`` > 0 a run of at least that many consecutive veiling points
whose points all lie within ``surface_tolerance_m`` of the line through its two end points is a surface and
is kept (:func:`grazing_surfaces`); shorter runs, and runs that are not straight, stay veiling.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
B = NDArray[np.bool_]


def veiling_points(ranges: F64, angle_increment: float, min_angle_deg: float, window: int = 1,
                   surface_min_points: int = 0, surface_tolerance_m: float = 0.0) -> B:
    """Beams (n,) whose point is veiling (module docstring); ``ranges`` with NaN for no return. With
    ``surface_min_points`` > 0 the runs that :func:`grazing_surfaces` finds are not veiling."""
    r = np.asarray(ranges, dtype=np.float64)
    n = r.shape[0]
    veil = np.zeros(n, dtype=bool)
    tan_min = math.tan(math.radians(min_angle_deg))
    for k in range(1, min(window, n - 1) + 1):
        ri, rj = r[:-k], r[k:]
        dphi = k * abs(angle_increment)
        # θ < θ_min or θ > π − θ_min  ⇔  |perp_y| < tan θ_min · |perp_x|  (perp_y ≥ 0 for r_j ≥ 0)
        perp_y = rj * math.sin(dphi)
        perp_x = ri - rj * math.cos(dphi)
        with np.errstate(invalid="ignore"):
            shadow = perp_y < tan_min * np.abs(perp_x)  # False where either range is NaN
        farther_i = ri > rj
        veil[:-k] |= shadow & farther_i
        veil[k:] |= shadow & ~farther_i
    if surface_min_points > 0 and np.count_nonzero(veil):
        veil &= ~grazing_surfaces(r, veil, angle_increment, surface_min_points, surface_tolerance_m)
    return veil


def grazing_surfaces(ranges: F64, veil: B, angle_increment: float, min_points: int, tolerance_m: float) -> B:
    """Beams (n,) of the runs of at least ``min_points`` consecutive veiling points (``veil``, all with a
    return) that lie within ``tolerance_m`` of the straight line through the run's end points: a surface
    seen at a grazing angle, not mixed pixels (module docstring). A run of veiling points is cut into the
    longest such straight pieces from its first point on (the farther point of the depth jump at a
    surface's far end is on no line with it)."""
    r = np.asarray(ranges, dtype=np.float64)
    run = np.asarray(veil, dtype=bool) & np.isfinite(r)
    out = np.zeros(r.shape[0], dtype=bool)
    need = max(min_points, 3)  # two points are always on a line
    edges = np.flatnonzero(np.diff(np.r_[0, run.astype(np.int8), 0]))
    for a, b in zip(edges[::2], edges[1::2], strict=True):  # run a … b − 1
        if b - a < need:
            continue
        phi = np.arange(b - a) * angle_increment
        x, y = r[a:b] * np.cos(phi), r[a:b] * np.sin(phi)
        i = 0
        while i + need <= b - a:
            j = i + 1  # the piece i … j is straight; try j + 1
            while j + 1 < b - a and _straight(x[i:j + 2], y[i:j + 2], tolerance_m):
                j += 1
            if j - i + 1 >= need:
                out[a + i:a + j + 1] = True
            i = j + 1 if j - i + 1 >= need else i + 1
    return out


def _straight(x: F64, y: F64, tolerance_m: float) -> bool:
    """All points within ``tolerance_m`` of the line through the first and the last."""
    dx, dy = x[-1] - x[0], y[-1] - y[0]
    length = math.hypot(dx, dy)
    if length == 0.0:
        return False
    return bool((np.abs(dx * (y - y[0]) - dy * (x - x[0])) <= tolerance_m * length).all())


def fill_dropouts(ranges: F64, bearings: F64, gap_m: float) -> F64:
    """The scan (NaN: no return) with every run of no-return beams that lies between two returns less than
    ``gap_m`` apart filled by the range interpolated between them (linear in bearing): a dropout on one
    continuous surface (a dark or shiny spot, a grazing beam) says nothing of free space behind it. Runs at
    the edges of the scan, and gaps wider than ``gap_m`` (a doorway, open space), stay no return."""
    r = np.asarray(ranges, dtype=np.float64)
    ok = np.isfinite(r)
    if ok.all() or not ok.any() or gap_m <= 0.0:
        return r
    idx = np.flatnonzero(ok)
    gaps = np.flatnonzero(np.diff(idx) > 1)  # returns idx[g] and idx[g + 1] enclose a run of no returns
    if gaps.size == 0:
        return r
    a, b = idx[gaps], idx[gaps + 1]
    xa, ya = r[a] * np.cos(bearings[a]), r[a] * np.sin(bearings[a])
    xb, yb = r[b] * np.cos(bearings[b]), r[b] * np.sin(bearings[b])
    close = np.hypot(xa - xb, ya - yb) < gap_m
    out = r.copy()
    if close.any():
        a, b = a[close], b[close]
        span = b - a
        rep = np.repeat(np.arange(a.size), span - 1)
        k = np.arange(rep.size) - np.repeat(np.cumsum(span - 1) - (span - 1), span - 1) + 1
        t = k / span[rep]
        out[a[rep] + k] = r[a[rep]] + t * (r[b[rep]] - r[a[rep]])
    return out


def attached_returns(recent: F64, ranges: F64, tolerance_m: float, min_fraction: float, max_range_m: float) -> B:
    """Beams (n,) whose return (``ranges``, NaN: none) is nearer than ``max_range_m`` and within
    ``tolerance_m`` of the same beam's range in at least ``min_fraction`` of the ``recent`` scans ((m, n),
    NaN: none); with no recent scans, none."""
    r = np.asarray(ranges, dtype=np.float64)
    past = np.asarray(recent, dtype=np.float64).reshape(-1, r.shape[0])
    if past.shape[0] == 0:
        return np.zeros(r.shape[0], dtype=bool)
    with np.errstate(invalid="ignore"):
        same = np.abs(past - r[None, :]) <= tolerance_m  # False where either is NaN
        return (r < max_range_m) & (same.sum(axis=0) >= math.ceil(min_fraction * past.shape[0] - 1e-9))
