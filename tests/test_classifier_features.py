"""The 14 features against hand-computed values, clustering and the local-minima filter (eq. 7)."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import ClusteringParams
from services.classifier.clustering import (
    cluster_moving_points,
    local_minima,
    smooth_scan,
)
from services.classifier.features import (
    DEFAULT_BOUNDS,
    align_previous_scan,
    compute_features,
    normalise_features,
)

INC = np.deg2rad(0.5)


def features_of(pts: np.ndarray, beams: np.ndarray | None = None, ranges: np.ndarray | None = None,
                **kw: object) -> np.ndarray:
    pts = np.asarray(pts, dtype=float)
    beams = np.arange(len(pts)) + 10 if beams is None else beams
    ranges = np.full(400, np.nan) if ranges is None else ranges
    out = compute_features(pts, np.array([0, len(pts)]), beams, ranges, -np.pi / 2, INC, **kw)  # type: ignore[arg-type]
    return out[0]


def test_circle_arc_radius_and_circularity() -> None:
    r, c = 0.12, np.array([2.0, 1.0])
    t = np.linspace(-np.pi / 3, np.pi / 3, 15) + np.pi
    pts = c + r * np.stack([np.cos(t), np.sin(t)], axis=1)
    f = features_of(pts)
    assert f[0] == 15
    assert f[8] == pytest.approx(r, abs=1e-9)  # radius
    assert f[7] == pytest.approx(0.0, abs=1e-15)  # circularity: residual of the circle fit
    step = 2 * r * np.sin((2 * np.pi / 3 / 14) / 2)  # chord between neighbours
    assert f[9] == pytest.approx(14 * step, rel=1e-12)  # boundary length
    assert f[10] == pytest.approx(0.0, abs=1e-12)  # regular spacing
    assert f[11] == pytest.approx(1 / r, rel=1e-9)  # Menger curvature of points on a circle
    assert f[12] == pytest.approx(2 * np.pi / 3 / 14, rel=1e-9)  # turning angle per point
    assert f[5] == pytest.approx(2 * r * np.sin(np.pi / 3), rel=1e-12)  # width: chord of 120°
    assert f[6] > 0.0  # an arc is not a line


def test_straight_line_linearity_zero() -> None:
    pts = np.stack([np.linspace(1.0, 1.6, 7), 0.5 * np.linspace(1.0, 1.6, 7) + 0.3], axis=1)
    f = features_of(pts)
    assert f[6] == pytest.approx(0.0, abs=1e-15)  # linearity
    assert f[8] == np.inf and normalise_features(f[None])[0, 8] == 1.0  # no finite circle
    assert f[7] == pytest.approx(0.0, abs=1e-15)
    assert f[11] == pytest.approx(0.0, abs=1e-9) and f[12] == pytest.approx(0.0, abs=1e-7)
    length = np.hypot(0.6, 0.3)
    assert f[5] == pytest.approx(length) and f[9] == pytest.approx(length)
    # std with 1/(n-1): points at ±k·h along the line, h = length/6
    h = length / 6
    assert f[1] == pytest.approx(np.sqrt(h**2 * (9 + 4 + 1 + 0 + 1 + 4 + 9) * 2 / 2 / 6), rel=1e-12)


def test_std_and_median_deviation_hand_computed() -> None:
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [4.0, 3.0]])
    f = features_of(pts)
    mean = pts.mean(axis=0)
    assert f[1] == pytest.approx(np.sqrt(((pts - mean) ** 2).sum() / 3))
    median = np.array([2.0, 0.0])  # coordinate-wise
    assert f[2] == pytest.approx(np.linalg.norm(pts - median, axis=1).mean())
    gaps = np.array([1.0, 2.0, np.hypot(1, 3)])
    assert f[9] == pytest.approx(gaps.sum())
    assert f[10] == pytest.approx(np.std(gaps, ddof=1))


def test_known_jump_distances_from_the_raw_scan() -> None:
    # raw scan: beam 100 at (2, y0), cluster on beams 103-105, beam 108 behind; NaN between
    a = -np.pi / 2 + INC * np.arange(361)
    ranges = np.full(361, np.nan)
    ranges[100], ranges[103:106], ranges[108] = 3.0, 2.0, 5.0
    raw = np.stack([ranges * np.cos(a), ranges * np.sin(a)], axis=1)
    beams = np.arange(103, 106)
    f = compute_features(raw[beams], np.array([0, 3]), beams, ranges, -np.pi / 2, INC)[0]
    assert f[3] == pytest.approx(np.linalg.norm(raw[103] - raw[100]), rel=1e-12)
    assert f[4] == pytest.approx(np.linalg.norm(raw[105] - raw[108]), rel=1e-12)
    # law of cosines by hand: |2∠(103) − 3∠(100)| with 1.5° between them
    assert f[3] == pytest.approx(np.sqrt(4 + 9 - 12 * np.cos(3 * INC)), rel=1e-12)
    # no return beyond the cluster on one side: +inf, normalised to 1
    ranges[108] = np.nan
    f2 = compute_features(raw[beams], np.array([0, 3]), beams, ranges, -np.pi / 2, INC)[0]
    assert f2[4] == np.inf and normalise_features(f2[None])[0, 4] == 1.0


def test_small_clusters_have_defined_features() -> None:
    one = features_of(np.array([[1.0, 1.0]]))
    assert one[0] == 1 and np.all(one[[1, 2, 5, 6, 7, 8, 9, 10, 11, 12]] == 0.0)
    two = features_of(np.array([[1.0, 1.0], [1.0, 1.1]]))
    assert two[1] == pytest.approx(np.sqrt(2 * 0.05**2 / 1)) and two[5] == pytest.approx(0.1)
    assert two[8] == pytest.approx(0.05) and two[6] == 0.0 and two[7] == 0.0
    assert two[9] == pytest.approx(0.1) and two[10] == 0.0 and two[11] == 0.0 and two[12] == 0.0
    x = normalise_features(np.stack([one, two]))
    assert np.all((x >= 0) & (x <= 1)) and np.all(np.isfinite(x))


def test_batched_equals_one_by_one() -> None:
    rng = np.random.default_rng(3)
    clusters = [rng.normal(size=(n, 2)) * 0.1 + rng.uniform(1, 4, 2) for n in (1, 2, 3, 7, 20)]
    pts = np.concatenate(clusters)
    offsets = np.concatenate([[0], np.cumsum([len(c) for c in clusters])])
    beams = np.arange(len(pts)) * 2 + 5
    ranges = rng.uniform(1, 5, 361)
    prev = rng.uniform(1, 5, 361)
    batch = compute_features(pts, offsets, beams, ranges, -np.pi / 2, INC, prev, 0.08)
    for k, c in enumerate(clusters):
        single = compute_features(c, np.array([0, len(c)]), beams[offsets[k]:offsets[k + 1]], ranges,
                                  -np.pi / 2, INC, prev, 0.08)[0]
        np.testing.assert_allclose(batch[k], single, rtol=1e-12, atol=1e-12)


def test_mean_speed_against_the_aligned_previous_scan() -> None:
    n = 361
    prev = np.full(n, 4.0)
    cur = prev.copy()
    cur[50:55] = 3.9  # moved 0.1 m toward the scanner in 0.08 s
    a = -np.pi / 2 + INC * np.arange(n)
    pts = np.stack([cur * np.cos(a), cur * np.sin(a)], axis=1)[50:55]
    aligned = align_previous_scan(prev, -np.pi / 2, INC, np.zeros(3), n, -np.pi / 2, INC, np.zeros(3))
    np.testing.assert_allclose(aligned, prev, atol=1e-12)
    f = compute_features(pts, np.array([0, 5]), np.arange(50, 55), cur, -np.pi / 2, INC, aligned, 0.08)[0]
    assert f[13] == pytest.approx(0.1 / 0.08, rel=1e-6)
    # the robot drove 0.5 m forward: the previous scan, aligned, is 0.5 m closer straight ahead
    moved = align_previous_scan(prev, -np.pi / 2, INC, np.zeros(3), n, -np.pi / 2, INC,
                                np.array([0.5, 0.0, 0.0]))
    assert moved[180] == pytest.approx(3.5, abs=1e-9)
    # no previous scan: speed 0
    f0 = compute_features(pts, np.array([0, 5]), np.arange(50, 55), cur, -np.pi / 2, INC)[0]
    assert f0[13] == 0.0


def test_normalisation_bounds() -> None:
    raw = np.stack([DEFAULT_BOUNDS[:, 0], DEFAULT_BOUNDS[:, 1], DEFAULT_BOUNDS[:, 1] * 10,
                    np.full(14, np.inf), 0.5 * DEFAULT_BOUNDS.sum(axis=1)])
    x = normalise_features(raw)
    np.testing.assert_array_equal(x[0], 0.0)
    np.testing.assert_array_equal(x[1], 1.0)
    np.testing.assert_array_equal(x[2], 1.0)
    np.testing.assert_array_equal(x[3], 1.0)
    np.testing.assert_allclose(x[4], 0.5)


def test_distance_clustering_and_local_minima_filter() -> None:
    n = 181
    ranges = np.full(n, 5.0)
    ranges[40:46] = 2.0  # a leg in front of the wall: a dip (local minimum)
    ranges[100:110] = np.linspace(3.0, 4.0, 10)  # a slope that ends at a step up: no interior minimum...
    ranges[99] = 4.5  # ...and rises on the left too: the slope's first beam is a minimum -> kept
    ranges[150:160] = np.linspace(4.9, 4.0, 10)  # falls into the next beam: no minimum inside
    ranges[160:170] = 3.5
    a = -np.pi / 2 + INC * np.arange(n)
    moving = np.r_[40:46, 100:110, 150:160]
    pts = np.stack([ranges[moving] * np.cos(a[moving]), ranges[moving] * np.sin(a[moving])], axis=1)
    unfiltered = cluster_moving_points(pts, moving, ranges, 9.6, ClusteringParams(local_minima_filter=False))
    assert unfiltered.count == 3
    np.testing.assert_array_equal(unfiltered.beam_span, [[40, 45], [100, 109], [150, 159]])
    kept = cluster_moving_points(pts, moving, ranges, 9.6)
    np.testing.assert_array_equal(kept.beam_span, [[40, 45], [100, 109]])
    np.testing.assert_allclose(kept.cog[0], pts[:6].mean(axis=0))
    minima = local_minima(smooth_scan(ranges, 9.6, 5))
    assert minima[40:46].any() and not minima[150:160].any()


def test_a_partly_moving_object_keeps_its_cluster_by_its_own_minimum() -> None:
    """eq. 7 looks for the minimum on the rest of the object (the same run of the raw scan) within
    minimum_search_m of the cluster; a minimum farther along a wall does not count; scan edges are never
    minima."""
    n = 181
    ranges = np.full(n, 6.0)
    ranges[60:70] = 3.0 + 0.002 * (np.arange(10) - 7.0) ** 2  # a box face: its minimum at beam 67
    ranges[120:181] = np.linspace(5.0, 2.0, 61)  # a wall seen ever more obliquely up to the last beam
    a = -np.pi / 2 + INC * np.arange(n)
    moving = np.r_[60:63, 125:128]  # the face's leading edge; three wall beams
    pts = np.stack([ranges[moving] * np.cos(a[moving]), ranges[moving] * np.sin(a[moving])], axis=1)
    strict = cluster_moving_points(pts, moving, ranges, 9.6)
    assert strict.count == 0  # neither holds a minimum itself
    relaxed = cluster_moving_points(pts, moving, ranges, 9.6, angle_increment=INC)
    np.testing.assert_array_equal(relaxed.beam_span, [[60, 62]])  # minimum 5 beams (0.13 m) away
    assert not local_minima(smooth_scan(ranges, 9.6, 5))[[0, -1]].any()
    off = cluster_moving_points(pts, moving, ranges, 9.6, ClusteringParams(minimum_search_m=0.0),
                                angle_increment=INC)
    assert off.count == 0


def test_distance_break_threshold() -> None:
    pts = np.array([[1.0, 0.0], [1.0, 0.1], [1.0, 0.2], [1.0, 0.55], [1.0, 0.6]])
    cs = cluster_moving_points(pts, np.arange(5), np.full(5, 1.0), 9.6,
                               ClusteringParams(break_distance_m=0.3, local_minima_filter=False))
    np.testing.assert_array_equal(cs.offsets, [0, 3, 5])
    cs = cluster_moving_points(pts, np.arange(5), np.full(5, 1.0), 9.6,
                               ClusteringParams(break_distance_m=0.4, local_minima_filter=False))
    np.testing.assert_array_equal(cs.offsets, [0, 5])
    # the default (0.5 m) keeps a person's legs in mid-stride (0.45 m apart) together, splits at 0.6 m
    legs = np.array([[3.0, 0.0], [3.0, 0.06], [3.0, 0.51], [3.0, 0.57], [3.0, 1.17], [3.0, 1.23]])
    cs = cluster_moving_points(legs, np.arange(6), np.full(6, 3.0), 9.6, ClusteringParams(local_minima_filter=False))
    np.testing.assert_array_equal(cs.offsets, [0, 4, 6])


def test_alignment_with_the_s300_geometry_and_negative_increment() -> None:
    n, a0, inc = 541, 2.356194496154785, -0.008726646192371845  # mir_legs_test_front.npz
    prev = np.full(n, 4.0)
    aligned = align_previous_scan(prev, a0, inc, np.zeros(3), n, a0, inc, np.zeros(3))
    np.testing.assert_allclose(aligned, prev, atol=1e-12)
    # turning the laser by +10 beams' worth of angle shifts the previous returns by 10 beams
    turned = align_previous_scan(np.linspace(1, 5, n), a0, inc, np.zeros(3), n, a0, inc,
                                 np.array([0.0, 0.0, 10 * inc]))
    np.testing.assert_allclose(turned[:-10], np.linspace(1, 5, n)[10:], atol=1e-9)


def _scan_of_person(distance: float, inc_deg: float, behind: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A person's two legs (radius 0.06 m, 0.3 m apart, a wall ``behind`` m behind them) seen straight ahead
    from ``distance`` with beams every ``inc_deg`` over 180°, range noise 0.01 m: the normalised features of
    the cluster of both legs, default and viewpoint-free."""
    from common.config import FeatureParams
    from services.classifier.features import feature_bounds, neutral_mask, viewpoint_free_features

    inc = np.deg2rad(inc_deg)
    n = int(round(np.pi / inc)) + 1
    ang = -np.pi / 2 + inc * np.arange(n)
    d = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    ranges = np.full(n, distance + behind)  # the wall behind
    for cy in (-0.15, 0.15):
        c = np.array([distance, cy])
        b = d @ c
        disc = b * b - (c @ c - 0.06**2)
        hit = disc >= 0
        ranges = np.where(hit, np.minimum(ranges, b - np.sqrt(np.where(hit, disc, 0.0))), ranges)
    ranges = ranges + np.random.default_rng(seed).normal(0.0, 0.01, n)
    beams = np.flatnonzero(ranges < distance + 0.1)  # the legs' beams
    pts = ranges[beams, None] * d[beams]
    offsets = np.array([0, len(beams)])
    raw = compute_features(pts, offsets, beams, ranges, -np.pi / 2, inc)
    default = normalise_features(raw)
    cfg = FeatureParams(viewpoint_free=True)
    free = normalise_features(viewpoint_free_features(raw, offsets, beams, ranges, inc), feature_bounds(cfg))
    free[:, neutral_mask(cfg)] = 0.0
    return default[0], free[0]


def test_viewpoint_free_features_transfer_between_range_and_resolution() -> None:
    """A category learned on a person at 1.5 m, a wall 0.4 m behind, by a 0.25° scanner fits the same person at
    6 m in the open seen by a 0.5° scanner only with the viewpoint-free features (Fuzzy ART, ρ = 0.85: the L1
    distance of the two feature vectors must be at most 14·(1 − ρ) = 2.1)."""
    from services.classifier.fuzzy_art import FuzzyART

    near_d, near_f = _scan_of_person(1.5, 0.25, 0.4, 0)
    far_d, far_f = _scan_of_person(6.0, 0.5, 3.0, 1)
    l1_default, l1_free = np.abs(near_d - far_d).sum(), np.abs(near_f - far_f).sum()
    assert l1_default > 2.1 > l1_free
    for a, b, fits in ((near_d, far_d, False), (near_f, far_f, True)):
        art = FuzzyART(rho=0.85, alpha=1e-6, beta=1.0, max_categories=10, dim=14)
        assert art.learn(a) == 0
        assert (art.classify(b) == 0) is fits


def test_smoothing_and_distance_breaks_are_the_numpy_reference_bit_for_bit() -> None:
    # smooth_scan pads by concatenation and caches the kernel; distance_clusters runs np.linalg.norm's own
    # operations: both must give exactly what np.pad + np.convolve and np.linalg.norm(np.diff(...)) give
    from services.classifier.clustering import binomial_kernel, distance_clusters

    rng = np.random.default_rng(11)
    for _ in range(300):
        n = int(rng.integers(1, 700))
        width = int(rng.choice([1, 3, 5, 7, 9]))
        r = rng.uniform(0.1, 12.0, n)
        r[rng.random(n) < 0.1] = np.nan
        filled = np.where(np.isfinite(r), r, 9.6)
        want = np.convolve(np.pad(filled, width // 2, mode="edge"), binomial_kernel(width), mode="valid")
        assert smooth_scan(r, 9.6, width).tobytes() == want.tobytes()
        pts = rng.normal(size=(n, 2)) * 2.0
        jumps = np.linalg.norm(np.diff(pts, axis=0), axis=1) > 0.3
        want_offsets = np.concatenate([np.flatnonzero(np.concatenate([[True], jumps])), [n]])
        assert np.array_equal(distance_clusters(pts, np.arange(n), 0.3), want_offsets)
    with pytest.raises(ValueError, match="odd"):
        smooth_scan(np.ones(10), 9.6, 4)


def test_a_cart_moving_along_its_side_is_kept_by_its_compact_object_and_a_wall_end_is_not() -> None:
    """classifier.clustering.compact_object_m: a cart's side (0.9 m at 3 m, in front of a wall at 6 m) whose
    leading edge alone moves, its minimum 0.7 m away on the still part, passes; the moving end of a wall at a
    doorway (an object 5.5 m long), and a table leg (two beams, beside a nearer chair) that flickers, do not."""
    n = 361
    a = -np.pi / 2 + INC * np.arange(n)
    ranges = np.full(n, 6.0)
    side = np.arange(100, 135)  # 35 beams: the face from 0.05 m before to 0.85 m past its nearest point
    ranges[side] = 3.0 / np.cos(a[side] - a[102])  # a flat face, nearest at beam 102
    wall = np.arange(220, 361)
    ranges[wall] = 2.0 / np.cos(a[wall] - a[360])  # a wall (5.5 m) to the scan's last beam, from 5.85 m at 70°
    ranges[217:220] = np.nan  # the doorway beside the wall's end (no return)
    ranges[56:60] = 3.3  # a chair, and 0.6 m behind its edge a table leg of two beams
    ranges[60:62] = 3.9
    moving = np.r_[60:62, 131:135, 220:224]  # the leg, the cart's leading edge, the wall's end
    pts = np.stack([ranges[moving] * np.cos(a[moving]), ranges[moving] * np.sin(a[moving])], axis=1)
    default = cluster_moving_points(pts, moving, ranges, 9.6, angle_increment=INC)
    assert default.count == 0  # the edge's own minimum is 29 beams (0.75 m) away: beyond minimum_search_m
    on = cluster_moving_points(pts, moving, ranges, 9.6, ClusteringParams(compact_object_m=1.2), angle_increment=INC)
    np.testing.assert_array_equal(on.beam_span, [[131, 134]])  # the cart only
    # the leg is an object of two beams, below compact_object_min_beams (3); the wall's end is on an object
    # 5.5 m long, beyond compact_object_m
    legs = ClusteringParams(compact_object_m=1.2, compact_object_min_beams=2)
    np.testing.assert_array_equal(cluster_moving_points(pts, moving, ranges, 9.6, legs,
                                                        angle_increment=INC).beam_span, [[60, 61], [131, 134]])
    wide = ClusteringParams(compact_object_m=6.0)
    assert cluster_moving_points(pts, moving, ranges, 9.6, wide, angle_increment=INC).count == 2  # + the wall


def test_a_cluster_only_on_one_beam_objects_is_dropped_and_a_target_with_one_moving_beam_is_not() -> None:
    """classifier.clustering.min_object_beams: the lone beam of a chair leg 4.84 m away in front of a wall at
    9.9 m, and a mixed pixel between that leg's place and the wall, each "moving" by itself (the static worlds'
    phantoms, docs/evaluation.md "Session 10"), are dropped, and so is a cluster of two table legs each one beam
    wide, and a lone return between no returns; a disc (ten beams) of which one beam moves and a person's two
    legs are kept."""
    n = 361
    a = -np.pi / 2 + INC * np.arange(n)
    ranges = np.full(n, 9.9)
    ranges[100] = 4.84  # the leg
    ranges[200] = 6.5  # a mixed pixel
    ranges[[120, 125]] = 4.0  # two table legs 0.17 m apart: one cluster
    ranges[250:260] = 3.0  # the disc
    ranges[150:154] = 3.0  # a person's legs
    ranges[158:162] = 3.05
    ranges[297:304] = np.nan
    ranges[300] = 2.0  # the lone return between no returns
    moving = np.r_[100, 120, 125, 150:154, 158:162, 200, 255, 300]
    pts = np.stack([ranges[moving] * np.cos(a[moving]), ranges[moving] * np.sin(a[moving])], axis=1)
    off = cluster_moving_points(pts, moving, ranges, 9.6,
                                ClusteringParams(local_minima_filter=False, min_object_beams=1), angle_increment=INC)
    assert off.beam_span.tolist() == [[100, 100], [120, 125], [150, 161], [200, 200], [255, 255], [300, 300]]
    assert ClusteringParams().min_object_beams == 2  # on by default
    on = cluster_moving_points(pts, moving, ranges, 9.6,
                               ClusteringParams(local_minima_filter=False, min_object_beams=2), angle_increment=INC)
    assert on.beam_span.tolist() == [[150, 161], [255, 255]]
    assert cluster_moving_points(pts, moving, ranges, 9.6,  # with eq. 7 as well: the same two
                                 ClusteringParams(min_object_beams=2), angle_increment=INC).count <= 2


def _features_by_definition(p: np.ndarray, b: np.ndarray, r: np.ndarray, a0: float, inc: float) -> dict[int, float]:
    """Features 2–5 and 7–12 of one cluster (points p (n, 2), beams b) straight from the module table, one
    cluster at a time, without the batched gathers."""
    n = len(p)
    out = {2: float(np.mean(np.linalg.norm(p - np.median(p, axis=0), axis=1)))}
    valid = np.flatnonzero(np.isfinite(r) & (r > 0))
    raw = np.stack([r * np.cos(a0 + inc * np.arange(len(r))), r * np.sin(a0 + inc * np.arange(len(r)))], axis=1)
    before, after = valid[valid < b[0]], valid[valid > b[-1]]
    out[3] = float(np.linalg.norm(raw[b[0]] - raw[before[-1]])) if before.size else np.inf
    out[4] = float(np.linalg.norm(raw[b[-1]] - raw[after[0]])) if after.size else np.inf
    out[5] = float(np.linalg.norm(p[-1] - p[0]))
    d = p - p.mean(axis=0)
    if n >= 3:
        sxx, syy, sxy = (d[:, 0] ** 2).sum(), (d[:, 1] ** 2).sum(), (d[:, 0] * d[:, 1]).sum()
        z = (d ** 2).sum(axis=1)
        sol = np.linalg.solve([[sxx, sxy, 0.0], [sxy, syy, 0.0], [0.0, 0.0, n]],
                              -np.array([(d[:, 0] * z).sum(), (d[:, 1] * z).sum(), z.sum()]))
        rad = np.sqrt(max((sol[0] ** 2 + sol[1] ** 2) / 4.0 - sol[2], 0.0))
        out[7] = float(((rad - np.linalg.norm(d + 0.5 * sol[:2], axis=1)) ** 2).sum())
        out[8] = float(rad)
    edges = np.linalg.norm(np.diff(p, axis=0), axis=1)
    out[9] = float(edges.sum())
    out[10] = float(np.std(edges, ddof=1)) if len(edges) >= 2 else 0.0
    if n >= 3:
        e1, e2 = p[1:-1] - p[:-2], p[2:] - p[1:-1]
        cross = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        abc = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1) * np.linalg.norm(p[2:] - p[:-2], axis=1)
        out[11] = float(np.mean(2.0 * cross / abc))
        out[12] = float(np.mean(np.arctan2(cross, (e1 * e2).sum(axis=1))))
    return out


def test_batched_gathers_equal_the_features_by_definition() -> None:
    """compute_features gathers the clusters' rows by take/compress (and the neighbouring returns by index):
    on random scans and clusters of 1–30 points (beams in order, gaps, no-return beams, clusters at the scan's
    edges), each feature of the table equals its definition computed cluster by cluster."""
    rng = np.random.default_rng(17)
    a0, inc = -np.pi / 2, np.deg2rad(0.5)
    checked = 0
    for _ in range(60):
        r = rng.uniform(0.5, 8.0, 361)
        r[rng.random(361) < 0.15] = np.nan
        sizes = rng.integers(1, 31, rng.integers(1, 8))
        starts = np.sort(rng.choice(np.arange(0, 361 - 31), len(sizes), replace=False))
        beams = np.concatenate([s + np.sort(rng.choice(31, k, replace=False))
                                for s, k in zip(starts, sizes, strict=True)])
        keep = np.concatenate([[True], np.diff(beams) > 0])  # clusters may touch: beams strictly increasing
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        seg = np.repeat(np.arange(len(sizes)), sizes)
        beams, seg = beams[keep], seg[keep]
        offsets = np.concatenate([[0], np.cumsum(np.bincount(seg, minlength=len(sizes)))])
        offsets = np.unique(offsets)
        rb = np.where(np.isfinite(r[beams]), r[beams], 3.0)
        ang = a0 + inc * beams
        pts = np.stack([rb * np.cos(ang), rb * np.sin(ang)], axis=1) + rng.normal(0, 0.01, (len(beams), 2))
        got = compute_features(pts, offsets, beams, r, a0, inc)
        for k in range(len(offsets) - 1):
            sl = slice(offsets[k], offsets[k + 1])
            for col, want in _features_by_definition(pts[sl], beams[sl], r, a0, inc).items():
                np.testing.assert_allclose(got[k, col], want, rtol=1e-9, atol=1e-12, err_msg=f"feature {col}")
                checked += 1
    assert checked > 2000


def test_cluster_selection_by_compress_and_take_equals_boolean_indexing() -> None:
    """select_clusters (the kept clusters' points by compress) and the beam-order sort by take, against
    boolean and integer indexing of the same arrays, on random point sets (some clusters dropped, none kept,
    all kept)."""
    from services.classifier.clustering import distance_clusters, select_clusters

    rng = np.random.default_rng(18)
    for trial in range(200):
        m = int(rng.integers(0, 60))
        bm = rng.permutation(m) * 2
        pts = rng.normal(0.0, 2.0, (m, 2))
        order = np.argsort(bm, kind="stable")
        cs = cluster_moving_points(pts, bm, np.full(200, 5.0), 10.0, ClusteringParams(min_points=1,
                                                                                       local_minima_filter=False))
        assert cs.points.tobytes() == pts[order].tobytes() and np.array_equal(cs.beams, bm[order])
        offsets = distance_clusters(pts[order], bm[order], 0.8)
        steps = np.linalg.norm(np.diff(pts[order], axis=0), axis=1)
        assert np.array_equal(offsets, np.concatenate([[0], np.flatnonzero(steps > 0.8) + 1, [m]]) if m else [0])
        keep = rng.random(len(offsets) - 1) < [0.0, 0.5, 1.0][trial % 3]
        sel = select_clusters(pts[order], bm[order], offsets, keep)
        point_keep = np.repeat(keep, np.diff(offsets))
        assert sel.points.tobytes() == pts[order][point_keep].tobytes()
        assert np.array_equal(sel.beams, bm[order][point_keep])
        assert np.array_equal(np.diff(sel.offsets), np.diff(offsets)[keep])
