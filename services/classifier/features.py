"""The 14 geometric features of Arras et al. (ICRA 2007), as used by the paper (section III), batched.

All features of all clusters of a scan are computed at once from the concatenated points (``offsets``
delimit clusters, points in beam order). Shape features use the cluster points (any frame: they are
invariant to rotation and translation); jump distances use the raw scan in the laser frame; mean speed
uses the aligned previous scan (:func:`align_previous_scan`).

| # | feature | definition (n points p_j, centroid p̄) | bounds [lo, hi] |
|---|---|---|---|
| 0 | number of points | n | [1, 80] |
| 1 | standard deviation | sqrt(1/(n−1) Σ‖p_j − p̄‖²) | [0, 0.5] m |
| 2 | mean abs. deviation from median | 1/n Σ‖p_j − p̃‖, p̃ the coordinate-wise median | [0, 0.5] m |
| 3 | jump from preceding segment | ‖first point − previous valid raw return‖ | [0, 2.0] m |
| 4 | jump to succeeding segment | ‖last point − next valid raw return‖ | [0, 2.0] m |
| 5 | width | ‖p_n − p_1‖ | [0, 1.5] m |
| 6 | linearity | Σ orthogonal residual² of the total-least-squares line | [0, 0.05] m² |
| 7 | circularity | Σ (r_c − ‖p_j − c‖)² of the algebraic (Kåsa) circle fit | [0, 0.05] m² |
| 8 | radius | r_c of that circle | [0, 1.0] m |
| 9 | boundary length | Σ‖p_j − p_{j−1}‖ | [0, 3.0] m |
| 10 | boundary regularity | standard deviation (1/(m−1)) of the m = n−1 neighbour distances | [0, 0.3] m |
| 11 | mean curvature | mean over consecutive triples of 4A/(d_a d_b d_c) (Menger curvature) | [0, 50] 1/m |
| 12 | mean angular difference | mean of the angle in [0, π] between p_{j−1}p_j and p_j p_{j+1} | [0, π] |
| 13 | mean speed | mean of |r_j(k) − r̂_j(k−1)| / Δt, r̂ the aligned previous scan | [0, 2.5] m/s |

Normalisation: f' = clip((f − lo) / (hi − lo), 0, 1); +inf maps to 1 (e.g. no neighbouring return, a
straight line's infinite radius).

Features that transfer (``classifier.features.viewpoint_free``, :func:`viewpoint_free_features`): some of the
14 describe the viewpoint as much as the object, so a category learned by one robot does not fit the same
object seen by another. The number of points grows with the beam density (1/|Δθ|) and falls with the range;
it is replaced by the arc the cluster subtends, n·|Δθ|·r̄ (m, r̄ its mean range: about the object's width
across the beams, whatever the scanner and the range). Linearity and circularity are sums over the points,
so they grow with n too: they become the mean squared residual (÷ n). The boundary regularity (the spread
of the point spacing, which is |Δθ|·r) is divided by the mean spacing (a ratio, range-free). The jump
distances measure what lies behind the target, the mean speed the radial motion seen from this robot (and
its own motion), and the mean curvature and angular difference of neighbouring points are dominated by the
range noise against the point spacing: they are set to 0 (``viewpoint_neutral``), so they carry no
information and every model agrees on them. The other features (standard deviation, median deviation,
width, radius, boundary length) are metric shape measures of the points and stay. Categories of robots with different
scanner presets then mean the same, and a fleet mixes presets in one view (docs/fleet.md); a fleet must
use the same setting on every robot (the model does not say which features it was learned on).

Clusters with fewer than three points (defined treatment): n = 1: every shape feature is 0 (std, median
deviation, width, linearity, circularity, radius, boundary length, regularity, curvature, angle);
n = 2: std, median deviation, width and boundary length are computed, linearity and circularity are 0,
radius is half the width (the smallest circle through both points), regularity, curvature and angular
difference are 0. Collinear clusters of ≥ 3 points (no finite circle) have radius +inf and circularity
equal to their linearity (the limit of the circle fit). A beam without a return in the previous scan does
not count in the mean speed; no previous scan at all gives speed 0. Jumps with no valid raw return on that
side are +inf.

Rows of (n, k) arrays are gathered with ``take(…, axis=0)`` and ``compress(…, axis=0)``: the same copies as
integer and boolean indexing, which numpy runs several times slower for rows of a few elements.
"""

from __future__ import annotations

from functools import lru_cache
from typing import cast

import numpy as np
from numpy.typing import NDArray

from common import geometry
from common.config import FEATURE_BOUNDS, FEATURE_NAMES, FeatureParams

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

N_FEATURES = len(FEATURE_NAMES)
#: The fixed normalisation bounds of the table above, (14, 2): [lo, hi] per feature (``classifier.features.bounds``).
DEFAULT_BOUNDS = np.array(FEATURE_BOUNDS)
N_POINTS, LINEARITY, CIRCULARITY, BOUNDARY_LENGTH, BOUNDARY_REGULARITY = (
    FEATURE_NAMES.index(n) for n in ("n_points", "linearity", "circularity", "boundary_length", "boundary_regularity"))


def _segments(offsets: I64) -> tuple[I64, I64, I64]:
    counts = np.diff(offsets).astype(np.int64)
    seg = np.repeat(np.arange(len(counts)), counts)
    return counts, seg, offsets[:-1].astype(np.int64)


def _segment_sum(values: F64, seg: I64, q: int) -> F64:
    return cast(F64, np.bincount(seg, weights=values, minlength=q))  # float64 already (weights)


def _segment_sums(values: F64, seg_k: I64, q: int, k: int) -> F64:
    """k segment sums at once, (k, q): ``values`` are k stacked columns (k·N,) and ``seg_k`` the segment
    labels offset by j·q for column j. bincount adds each bin's values in input order from 0.0, so every
    sum is bit for bit the one of its own :func:`_segment_sum` call."""
    return cast(F64, np.bincount(seg_k, weights=values, minlength=k * q).reshape(k, q))


@lru_cache(maxsize=16)
def _beam_trig(n: int, angle_min: float, angle_increment: float) -> tuple[F64, F64]:
    """cos and sin of the beam angles of a scan geometry (read-only, cached: the geometry repeats)."""
    ang = geometry.beam_angles(n, angle_min, angle_increment)
    c, s = np.cos(ang), np.sin(ang)
    c.flags.writeable = False
    s.flags.writeable = False
    return c, s


def _segment_median(values: F64, seg: I64, counts: I64, starts: I64) -> F64:
    """Median of ``values`` within each segment (batched: one lexsort)."""
    order = np.lexsort((values, seg))
    s = values[order]
    lo = starts + (counts - 1) // 2
    hi = starts + counts // 2
    return 0.5 * (s[lo] + s[hi])


def _neighbour_returns(ranges: F64) -> tuple[I64, I64]:
    """For each beam, the index of the previous and the next valid return (-1 if none)."""
    n = len(ranges)
    idx = np.arange(n)
    valid = np.isfinite(ranges) & (ranges > 0)
    prev_incl = np.maximum.accumulate(np.where(valid, idx, -1))
    prev = np.concatenate([[-1], prev_incl[:-1]]) if n else prev_incl
    next_incl = np.minimum.accumulate(np.where(valid, idx, n)[::-1])[::-1]
    nxt = np.concatenate([next_incl[1:], [n]]) if n else next_incl
    return prev, np.where(nxt >= n, -1, nxt)


def align_previous_scan(prev_ranges: F64, prev_angle_min: float, prev_angle_increment: float, prev_pose: F64,
                        n_beams: int, angle_min: float, angle_increment: float, pose: F64) -> F64:
    """The previous scan seen from the current laser pose: its returns moved to the absolute frame with
    ``prev_pose`` and back into the current frame with ``pose``, binned to the current beams (the nearest
    return wins). NaN for beams no previous return falls on."""
    r = np.asarray(prev_ranges, dtype=float)
    ok = np.isfinite(r) & (r > 0)
    cos_b, sin_b = _beam_trig(len(r), float(prev_angle_min), float(prev_angle_increment))
    r_ok = r[ok]
    world = geometry.transform_points(np.asarray(prev_pose, dtype=float),
                                      geometry.column_pairs(r_ok * cos_b[ok], r_ok * sin_b[ok]))
    local = geometry.transform_points(geometry.inverse(np.asarray(pose, dtype=float)), world)
    rng = np.hypot(local[:, 0], local[:, 1])
    centre = angle_min + 0.5 * angle_increment * (n_beams - 1)  # wrap about the middle of the fan
    bearing = geometry.wrap_angle(np.arctan2(local[:, 1], local[:, 0]) - centre) + centre
    beam = np.rint((bearing - angle_min) / angle_increment).astype(np.int64)
    inside = (beam >= 0) & (beam < n_beams)
    out = np.full(n_beams, np.inf)
    np.minimum.at(out, beam[inside], rng[inside])
    out[~np.isfinite(out)] = np.nan
    return out


def compute_features(points: F64, offsets: I64, beams: I64, ranges: F64, angle_min: float,
                     angle_increment: float, prev_ranges_aligned: F64 | None = None,
                     dt: float = 0.08) -> F64:
    """The 14 raw (unnormalised) features of every cluster, (q, 14). See the module table."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    offsets = np.asarray(offsets, dtype=np.int64)
    beams = np.asarray(beams, dtype=np.int64)
    counts, seg, starts = _segments(offsets)
    q = len(counts)
    out = np.zeros((q, N_FEATURES))
    if q == 0:
        return out
    if np.count_nonzero(counts < 1):
        raise ValueError("every cluster needs at least one point")
    n = counts.astype(float)
    last = offsets[1:] - 1
    out[:, 0] = n

    # 1 standard deviation (1/(n−1)) and the scatter matrix about the centroid
    N = seg.shape[0]
    seg3 = np.concatenate([seg, seg + q, seg + 2 * q])
    mean = _segment_sums(pts.T.ravel(), seg3[:2 * N], q, 2).T / n[:, None]
    d = pts - mean.take(seg, axis=0)
    dx, dy = d[:, 0], d[:, 1]
    sxx, syy, sxy = _segment_sums(np.concatenate([dx ** 2, dy ** 2, dx * dy]), seg3, q, 3)
    multi = counts > 1
    out[multi, 1] = np.sqrt((sxx + syy)[multi] / (n[multi] - 1.0))

    # 2 mean absolute deviation from the coordinate-wise median
    # both coordinates in one lexsort: column j's segments are labelled seg + j·q (sorted values per segment)
    s_xy = pts.T.ravel()[np.lexsort((pts.T.ravel(), seg3[:2 * N]))]
    lo, hi = starts + (counts - 1) // 2, starts + counts // 2
    med = geometry.column_pairs(0.5 * (s_xy[lo] + s_xy[hi]), 0.5 * (s_xy[N + lo] + s_xy[N + hi]))
    out[:, 2] = _segment_sum(geometry.row_norms(pts - med.take(seg, axis=0)), seg, q) / n

    # 3, 4 jump distances to the neighbouring returns of the raw scan (laser frame)
    r = np.asarray(ranges, dtype=float)
    cos_b, sin_b = _beam_trig(len(r), float(angle_min), float(angle_increment))
    raw = geometry.column_pairs(r * cos_b, r * sin_b)
    prev, nxt = _neighbour_returns(r)
    b_first, b_last = beams[starts], beams[last]
    for col, b, nb in ((3, b_first, prev[b_first]), (4, b_last, nxt[b_last])):
        has = nb >= 0
        out[:, col] = np.inf
        out[has, col] = geometry.row_norms(raw.take(b[has], axis=0) - raw.take(nb[has], axis=0))

    # 5 width
    out[:, 5] = geometry.row_norms(pts.take(last, axis=0) - pts.take(starts, axis=0))

    # 6 linearity: Σ squared orthogonal distances to the best line = smallest scatter eigenvalue
    half_tr = 0.5 * (sxx + syy)
    lam_min = np.maximum(half_tr - np.sqrt((0.5 * (sxx - syy)) ** 2 + sxy ** 2), 0.0)
    three = counts >= 3
    out[three, 6] = lam_min[three]

    # 7, 8 circle (Kåsa fit on centred coordinates: u² + v² + D u + E v + F = 0)
    out[counts == 2, 8] = 0.5 * out[counts == 2, 5]
    degenerate = lam_min <= 1e-12 * np.maximum(sxx + syy, 1e-300)
    fit = three & ~degenerate
    out[three & degenerate, 7] = lam_min[three & degenerate]
    out[three & degenerate, 8] = np.inf
    nf = int(np.count_nonzero(fit))
    if nf:
        z = dx ** 2 + dy ** 2
        suz, svz, sz = _segment_sums(np.concatenate([dx * z, dy * z, z]), seg3, q, 3)
        a = np.zeros((nf, 3, 3))  # [[sxx, sxy, 0], [sxy, syy, 0], [0, 0, n]] of each fitted cluster
        a[:, 0, 0], a[:, 1, 1], a[:, 2, 2] = sxx[fit], syy[fit], n[fit]
        a[:, 0, 1] = a[:, 1, 0] = sxy[fit]
        rhs = np.empty((nf, 3))
        rhs[:, 0], rhs[:, 1], rhs[:, 2] = -suz[fit], -svz[fit], -sz[fit]
        sol = np.linalg.solve(a, rhs[..., None])[..., 0]
        centre = -0.5 * sol[:, :2]
        rad = np.sqrt(np.maximum((sol[:, 0] ** 2 + sol[:, 1] ** 2) / 4.0 - sol[:, 2], 0.0))
        centre_all = np.zeros((q, 2))
        rad_all = np.zeros(q)
        centre_all[fit], rad_all[fit] = centre, rad
        resid = (rad_all[seg] - geometry.row_norms(d - centre_all.take(seg, axis=0))) ** 2
        out[fit, 7] = _segment_sum(resid, seg, q)[fit]
        out[fit, 8] = rad

    # 9, 10 boundary length and regularity over the edges inside each cluster
    if len(pts) > 1:
        same = seg[1:] == seg[:-1]
        e = (pts[1:] - pts[:-1]).compress(same, axis=0)
        e_seg = seg[1:][same]
        length = geometry.row_norms(e)
        out[:, 9] = _segment_sum(length, e_seg, q)
        m = (counts - 1).astype(float)
        mean_len = np.divide(out[:, 9], m, out=np.zeros(q), where=m > 0)
        var = _segment_sum((length - mean_len[e_seg]) ** 2, e_seg, q)
        two_edges = m >= 2
        out[two_edges, 10] = np.sqrt(var[two_edges] / (m[two_edges] - 1.0))

    # 11, 12 mean curvature and mean angular difference over consecutive triples
    if len(pts) > 2:
        inner = (seg[1:-1] == seg[:-2]) & (seg[1:-1] == seg[2:])
        p0, p1, p2 = (pts[k:k + len(inner)].compress(inner, axis=0) for k in range(3))
        t_seg = seg[1:-1][inner]
        e1, e2 = p1 - p0, p2 - p1
        cross = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])  # twice the triangle area
        da, db = geometry.row_norms(e1), geometry.row_norms(e2)
        dc = geometry.row_norms(p2 - p0)
        denom = da * db * dc
        kappa = np.divide(2.0 * cross, denom, out=np.zeros(len(denom)), where=denom > 0)  # 4A/(abc)
        beta = np.where((da > 0) & (db > 0), np.arctan2(cross, np.einsum("ij,ij->i", e1, e2)), 0.0)
        triples = np.maximum(counts - 2, 0).astype(float)
        has3 = triples > 0
        out[has3, 11] = _segment_sum(kappa, t_seg, q)[has3] / triples[has3]
        out[has3, 12] = _segment_sum(beta, t_seg, q)[has3] / triples[has3]

    # 13 mean speed along the beams against the aligned previous scan
    if prev_ranges_aligned is not None:
        prev_r = np.asarray(prev_ranges_aligned, dtype=float)
        inb = (beams >= 0) & (beams < len(prev_r)) & (beams < len(r))
        bi = np.minimum(np.maximum(beams, 0), max(len(prev_r), 1) - 1)  # np.clip's values, without its wrapper
        v = np.abs(r[np.minimum(np.maximum(beams, 0), max(len(r), 1) - 1)] - prev_r[bi]) / (dt if dt > 0 else 0.08)
        ok = inb & np.isfinite(v)
        cnt = np.bincount(seg[ok], minlength=q).astype(float)
        total = _segment_sum(v[ok], seg[ok], q)
        out[:, 13] = np.divide(total, cnt, out=np.zeros(q), where=cnt > 0)
    return out


def normalise_features(raw: F64, bounds: F64 | None = None) -> F64:
    """Map raw features to [0, 1] with the fixed bounds (+inf to 1, NaN to 0)."""
    b = DEFAULT_BOUNDS if bounds is None else np.asarray(bounds, dtype=float)
    lo, hi = b[:, 0], b[:, 1]
    x = (np.asarray(raw, dtype=float) - lo) / (hi - lo)
    x = np.where(np.isnan(x), 0.0, x)
    return np.clip(x, 0.0, 1.0)


def viewpoint_free_features(raw: F64, offsets: I64, beams: I64, ranges: F64, angle_increment: float) -> F64:
    """The raw features (q, 14) with the viewpoint taken out (module docstring, "Features that transfer"):
    n → n·|Δθ|·r̄, r̄ the mean range of the cluster's beams; linearity, circularity → ÷ n; regularity →
    regularity ÷ mean point spacing (0 below three points). Their bounds are :func:`feature_bounds`'s; the
    neutral features are zeroed after normalisation (:func:`neutral_mask`)."""
    out = np.array(raw, dtype=float, copy=True)
    q = out.shape[0]
    if q == 0:
        return out
    counts, seg, _ = _segments(np.asarray(offsets, dtype=np.int64))
    r = np.asarray(ranges, dtype=float)[np.asarray(beams, dtype=np.int64)]
    ok = np.isfinite(r)
    n_ok = np.bincount(seg[ok], minlength=q).astype(float)
    r_mean = np.divide(_segment_sum(r[ok], seg[ok], q), n_ok, out=np.zeros(q), where=n_ok > 0)
    out[:, LINEARITY] = out[:, LINEARITY] / counts
    out[:, CIRCULARITY] = out[:, CIRCULARITY] / counts
    out[:, N_POINTS] = counts * abs(float(angle_increment)) * r_mean
    edges = (counts - 1).astype(float)
    spacing = np.divide(out[:, BOUNDARY_LENGTH], edges, out=np.zeros(q), where=edges > 0)
    out[:, BOUNDARY_REGULARITY] = np.divide(out[:, BOUNDARY_REGULARITY], spacing, out=np.zeros(q),
                                            where=(counts >= 3) & (spacing > 0))
    return out


def feature_bounds(cfg: FeatureParams) -> F64:
    """The normalisation bounds (14, 2) of the tree: ``bounds``, with the viewpoint-free features' own when
    ``viewpoint_free``."""
    b = np.asarray(cfg.bounds, dtype=float).copy()
    if cfg.viewpoint_free:
        b[N_POINTS] = cfg.arc_bounds
        b[BOUNDARY_REGULARITY] = cfg.regularity_bounds
        b[LINEARITY] = b[CIRCULARITY] = cfg.residual_bounds
    return b


def neutral_mask(cfg: FeatureParams) -> NDArray[np.bool_]:
    """(14,) True for the features set to 0 (``viewpoint_neutral``, only when ``viewpoint_free``)."""
    return np.array([cfg.viewpoint_free and name in cfg.viewpoint_neutral for name in FEATURE_NAMES])
