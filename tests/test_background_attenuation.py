"""Unit tests of the pure background attenuation (paper eq. 2–6): each case of eq. 4 and eq. 6, the
refresh at weight 1, the occlusion freeze, σ adapting to a noisy bin and the eq. 3 re-binning under a
known rotation and translation, for any scanner geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.config import BackgroundParams, Params
from services.background.attenuation import (
    CASE_CONSISTENT,
    CASE_FARTHER,
    CASE_NEARER,
    CASE_REVEALED,
    BackgroundMap,
    attenuate_background,
    background_sigma,
    beam_bearings,
    clean_ranges,
    initialise_background,
    moving_points,
    observed_free,
    occlusion_mask,
    propagate_background,
    rebin_by_bearing,
    update_background,
)
from services.background.surfaces import complete_verified, free_standing

CFG = Params().background
MAX_RANGE = Params().scanner.max_range_m  # 9.6 m, the paper's range limit


def bg_params(overrides: dict[str, object]) -> BackgroundParams:
    """The background table with ``{"table.key": value}`` overrides (keys under ``background.``)."""
    return Params().with_overrides({f"background.{k}": v for k, v in overrides.items()}).background
N, AMIN, INC = 361, -math.pi / 2, math.pi / 360


def _update(r_prior, w_prior, ranges, *, sigma=0.0, frozen=None, no_return=None, unobserved=None,
            config=CFG):
    r_prior = np.asarray(r_prior, float)
    n = r_prior.shape[0]
    ranges = np.asarray(ranges, float)
    return update_background(
        r_prior, np.asarray(w_prior, np.int32), ranges,
        np.zeros(n, bool) if no_return is None else np.asarray(no_return, bool),
        np.full(n, float(sigma)), np.zeros(n, bool) if frozen is None else np.asarray(frozen, bool),
        config, MAX_RANGE, None if unobserved is None else np.asarray(unobserved, bool))


# --------------------------------------------------------------------------- eq. 4 and eq. 6


def test_eq4_case1_consistent_takes_reading_and_weight_grows():
    printed = bg_params({"slow_approach.follow_nearer": 1.0})  # eq. 4 as printed
    r_back, w, moving, case, refreshed = _update([5.0, 5.0, 5.0], [10, 20, 1], [5.1, 4.7, 5.39], config=printed)
    np.testing.assert_allclose(r_back, [5.1, 4.7, 5.39])
    assert w.tolist() == [11, 20, 2]  # +1, capped at w_max = 20
    assert case.tolist() == [CASE_CONSISTENT] * 3
    assert not moving.any() and not refreshed.any()
    # the default: a nearer consistent reading pulls the background only 5 % of the way
    r_back, w, _, case, _ = _update([5.0, 5.0, 5.0], [10, 20, 1], [5.1, 4.7, 5.39])
    np.testing.assert_allclose(r_back, [5.1, 5.0 - 0.05 * 0.3, 5.39])
    assert w.tolist() == [11, 20, 2] and case.tolist() == [CASE_CONSISTENT] * 3


def test_a_slow_approach_along_the_beam_becomes_moving():
    """A surface coming 3 cm per scan towards the scanner (0.4 m/s at 12.5 Hz) stays inside δ from scan to
    scan; eq. 4 as printed follows it for ever, the slow follow lets it leave the tolerance."""
    n = 20
    for cfg, expect in ((bg_params({"free_space.enabled": False}), True),
                        (bg_params({"free_space.enabled": False, "slow_approach.follow_nearer": 1.0}), False)):
        bg = initialise_background(np.full(n, 6.0), AMIN, INC, MAX_RANGE, cfg)
        seen = False
        for k in range(1, 40):
            scan = np.full(n, 6.0)
            scan[8:12] = 6.0 - 0.032 * k
            bg, res = attenuate_background(bg, scan, np.zeros(3), cfg)
            seen |= bool(res.moving[8:12].all())
            assert not res.moving[:8].any() and not res.moving[12:].any()
        assert seen == expect


def test_eq4_case2_farther_takes_reading_and_weight_jumps_to_20():
    r_back, w, moving, case, _ = _update([5.0, 5.0], [3, 17], [5.4, 8.0])  # 5.4 == r* + δ: case 2
    np.testing.assert_allclose(r_back, [5.4, 8.0])
    assert w.tolist() == [20, 20]
    assert case.tolist() == [CASE_FARTHER] * 2
    assert not moving.any()


def test_eq4_case3_nearer_keeps_background_weight_falls_and_is_moving():
    r_back, w, moving, case, refreshed = _update([5.0, 5.0], [10, 20], [4.59, 1.0])
    np.testing.assert_allclose(r_back, [5.0, 5.0])  # the background is kept
    assert w.tolist() == [9, 19]
    assert case.tolist() == [CASE_NEARER] * 2
    assert moving.tolist() == [True, True] and not refreshed.any()


def test_eq4_lower_boundary_is_consistent():
    _, _, moving, case, _ = _update([5.0], [10], [4.6])  # r == r* - δ: the paper's "≥" is case 1
    assert case.tolist() == [CASE_CONSISTENT] and not moving.any()


def test_eq4_sigma_widens_the_band():
    _, _, moving0, _, _ = _update([5.0], [10], [4.3], sigma=0.0)
    _, _, moving1, case1, _ = _update([5.0], [10], [4.3], sigma=0.35)
    assert moving0.tolist() == [True]
    assert moving1.tolist() == [False] and case1.tolist() == [CASE_CONSISTENT]


def test_eq6_weight_refresh_at_one_takes_current_reading():
    r_back, w, moving, _, refreshed = _update([5.0, 5.0], [2, 3], [2.0, 2.0])
    assert w.tolist() == [1, 2]
    assert refreshed.tolist() == [True, False]
    np.testing.assert_allclose(r_back, [2.0, 5.0])  # weight fell to 1: the bin takes r(k)
    assert moving.tolist() == [True, True]  # eq. 5 still reports it in this frame
    # once refreshed, the same reading is consistent background
    r2, w2, moving2, case2, _ = _update(r_back, w, [2.0, 2.0])
    assert case2.tolist() == [CASE_CONSISTENT, CASE_NEARER] and moving2.tolist() == [False, True]
    assert w2.tolist() == [2, 1]


def test_eq6_weight_stays_at_one_minimum():
    _, w, _, _, _ = _update([5.0], [1], [2.0])
    assert w.tolist() == [1]


def test_occlusion_freeze_keeps_weights_and_never_refreshes():
    frozen = [True, True, True, False]
    r_back, w, moving, _, refreshed = _update([5.0, 5.0, 5.0, 5.0], [2, 7, 12, 2], [2.0, 5.0, 9.0, 2.0],
                                              frozen=frozen)
    assert w.tolist() == [2, 7, 12, 1]  # frozen bins keep w(k-1) whatever the case; the free one falls
    assert refreshed.tolist() == [False, False, False, True]
    np.testing.assert_allclose(r_back, [5.0, 5.0, 9.0, 2.0])
    assert moving.tolist() == [True, False, False, True]


def test_no_return_behind_surface_is_weak_evidence():
    r_back, w, moving, _, refreshed = _update([5.0, 5.0], [10, 2], [9.6, 9.6], no_return=[True, True])
    np.testing.assert_allclose(r_back, [5.0, 9.6])  # a dropout does not wipe the surface ...
    assert w.tolist() == [9, 1] and refreshed.tolist() == [False, True]  # ... unless it persists
    assert not moving.any()


def test_unknown_bins_take_the_reading_with_initial_weight():
    r_back, w, moving, _, _ = _update([np.nan, np.nan], [5, 5], [3.0, 9.6], no_return=[False, True])
    np.testing.assert_allclose(r_back, [3.0, 9.6])
    assert w.tolist() == [CFG.attenuation.w_init, CFG.attenuation.w_no_return] and not moving.any()


def test_a_verified_target_in_an_unknown_bin_is_not_learned():
    """A hole of eq. 3 behind a verified target: the reading is the target, so the bin is left free to the
    range limit (a no return's weight), and the target is nearer than it on the next scan, i.e. moving."""
    r_back, w, moving, _, _ = _update([np.nan, np.nan, np.nan], [5, 5, 5], [3.0, 3.0, 9.6],
                                      frozen=[True, False, True], no_return=[False, False, True])
    np.testing.assert_allclose(r_back, [MAX_RANGE, 3.0, 9.6])
    a = CFG.attenuation
    assert w.tolist() == [a.w_no_return, a.w_init, a.w_no_return] and not moving.any()
    _, _, moving, case, _ = _update(r_back, w, [3.02, 3.02, 9.6], frozen=[True, False, True],
                                    no_return=[False, False, True])
    assert moving.tolist() == [True, False, False] and case[0] == CASE_NEARER


def test_complete_verified_extends_moving_beams_along_the_target_surface_only():
    """A verified robot seen as 12 beams at 4 m, of which eq. 4 found 3 (the rest were absorbed): inside the
    frozen span its whole surface becomes moving, but not a wall beyond a range jump, not beams outside the
    span, and not a surface farther than completion_radius_m from every eq. 4 moving beam."""
    b = beam_bearings(N, AMIN, INC)
    r = np.full(N, 8.0)
    robot = np.arange(170, 182)
    r[robot] = 4.0 / np.cos(b[robot])  # a flat face at x = 4 m
    moving = np.zeros(N, bool)
    moving[[179, 180, 181]] = True
    frozen = occlusion_mask(np.array([[165, 186]]), N)
    out = complete_verified(moving, r, b, frozen, CFG.surface.gap_m, CFG.verified.completion_radius_m)
    assert set(np.flatnonzero(out)) == set(robot)  # the wall at 8 m is frozen too but not joined to the face
    # a longer face: beams more than completion_radius_m from every moving beam stay as they were
    r2 = np.full(N, 8.0)
    face = np.arange(150, 182)
    r2[face] = 4.0 / np.cos(b[face])
    wide = occlusion_mask(np.array([[140, 190]]), N)
    out2 = complete_verified(moving, r2, b, wide, CFG.surface.gap_m, CFG.verified.completion_radius_m)
    y = 4.0 * np.tan(b)
    joined = np.flatnonzero(out2)
    assert joined.min() > 150 and np.all(np.abs(y[joined] - y[179]) < CFG.verified.completion_radius_m + 0.05)
    # no eq. 4 moving beam in the span: nothing is made up; outside the frozen bins nothing changes
    assert not complete_verified(np.zeros(N, bool), r, b, frozen, 0.15, 0.6).any()
    np.testing.assert_array_equal(complete_verified(moving, r, b, None, 0.15, 0.6), moving)
    np.testing.assert_array_equal(complete_verified(moving, r, b, frozen, 0.15, 0.0), moving)


def test_revealed_reading_is_not_moving_and_becomes_background():
    r_back, w, moving, case, _ = _update([5.0, 5.0], [20, 20], [2.0, 2.0], unobserved=[True, False])
    assert case.tolist() == [CASE_REVEALED, CASE_NEARER]
    assert moving.tolist() == [False, True]
    np.testing.assert_allclose(r_back, [2.0, 5.0])
    assert w.tolist() == [CFG.attenuation.w_init, 19]


def test_clean_ranges_no_return_kinds():
    r = clean_ranges(np.array([np.nan, np.inf, -1.0, 0.0, 12.0, 3.0]), 9.6)
    np.testing.assert_allclose(r, [9.6, 9.6, 9.6, 9.6, 9.6, 3.0])


# --------------------------------------------------------------------------- σ


def test_sigma_is_std_of_last_ten_values_and_zero_when_short():
    hist = np.zeros((10, 3))
    hist[:, 1] = np.arange(10.0)
    np.testing.assert_allclose(background_sigma(hist, 10), [0.0, np.std(np.arange(10.0)), 0.0])
    assert background_sigma(hist, 1).tolist() == [0.0, 0.0, 0.0]
    np.testing.assert_allclose(background_sigma(hist, 4)[1], np.std([0.0, 1.0, 2.0, 3.0]))


def test_sigma_adapts_to_a_noisy_bin():
    rng = np.random.default_rng(3)
    n = 50
    base = np.full(n, 5.0)
    # eq. 4 as printed: σ of the readings
    cfg = bg_params({"free_space.enabled": False, "slow_approach.follow_nearer": 1.0})
    bg = initialise_background(base, AMIN, INC, MAX_RANGE, cfg)
    still = np.zeros(3)
    for _ in range(23):
        scan = base + rng.normal(0.0, 0.005, n)
        scan[20] = 5.0 + rng.choice([-0.3, 0.3])  # a bin with ±0.3 m noise
        prev = bg
        bg, res = attenuate_background(bg, scan, still, cfg)
    assert res.sigma[20] > 0.2 and np.max(np.delete(res.sigma, 20)) < 0.02
    # the running sums used per frame give the ring buffer's σ
    np.testing.assert_allclose(res.sigma, background_sigma(prev.history, prev.frames), atol=1e-9)
    # 0.55 m in front of the background: beyond δ alone, inside δ + σ of the noisy bin only
    scan = bg.r_back.copy()
    scan[[10, 20]] -= 0.55
    bg, res = attenuate_background(bg, scan, still, cfg)
    assert res.moving[10] and not res.moving[20]


# --------------------------------------------------------------------------- eq. 2, 3


def _wall_ranges(bearings: np.ndarray, x_wall: float) -> np.ndarray:
    with np.errstate(divide="ignore"):
        r = x_wall / np.cos(bearings)
    return np.where(np.abs(bearings) < math.radians(80.0), r, np.nan)


def test_propagate_background_moves_points_into_the_new_frame():
    bearings = np.array([0.0, math.pi / 2])
    pts = propagate_background(np.array([5.0, 2.0]), bearings, np.array([1.0, 0.0, math.pi / 2]))
    # the laser moved 1 m forward and turned left by 90°: (5, 0) is now at (0, -4), (0, 2) at (2, 1)
    np.testing.assert_allclose(pts, [[0.0, -4.0], [2.0, 1.0]], atol=1e-12)


def test_rebin_pure_rotation_shifts_bins_exactly():
    bearings = beam_bearings(N, AMIN, INC)
    r = 3.0 + np.sin(np.arange(N) / 7.0)
    moved = propagate_background(r, bearings, np.array([0.0, 0.0, 10 * INC]))
    out, source = rebin_by_bearing(moved, N, AMIN, INC)
    np.testing.assert_allclose(out[:-10], r[10:], atol=1e-9)
    assert np.isnan(out[-10:]).all() and (source[-10:] == -1).all()
    assert (source[:-10] == np.arange(10, N)).all()


@pytest.mark.parametrize("negative", [False, True])
def test_rebin_known_rotation_and_translation(negative: bool):
    amin, inc = (math.pi / 2, -INC) if negative else (AMIN, INC)
    bearings = beam_bearings(N, amin, inc)
    r = _wall_ranges(bearings, 5.0)  # a wall at x = 5 m, seen over ±80°
    tx, ty, th = 1.0, 0.5, math.radians(5.0)
    valid = np.isfinite(r)
    moved = propagate_background(r[valid], bearings[valid], np.array([tx, ty, th]))
    out, _ = rebin_by_bearing(moved, N, amin, inc, connect_m=0.5)
    # in the new frame the wall is at range (5 - tx) / cos(φ' + θ)
    expected = (5.0 - tx) / np.cos(bearings + th)
    check = np.abs(bearings + th) < math.radians(60.0)
    assert check.sum() > 200
    # eq. 3 puts a point in its nearest bin: at most half a beam of bearing error, i.e. half a beam of the
    # wall's range slope dr/dφ = r·tan(φ' + θ)
    quantisation = 0.5 * INC * np.abs(expected * np.tan(bearings + th))
    err = np.abs(out - expected)[check]
    assert np.all(err <= 0.005 + quantisation[check])
    assert np.median(err) < 0.02
    # literal eq. 3 (points only): within the same bound wherever a point landed
    lit, _ = rebin_by_bearing(moved, N, amin, inc, connect_m=0.0)
    hit = check & np.isfinite(lit)
    assert hit.sum() > 150
    assert np.all(np.abs(lit - expected)[hit] <= 0.005 + quantisation[hit])


def test_rebin_nearest_point_wins_a_bin():
    pts = np.array([[5.0, 0.0], [2.0, 0.001], [7.0, -0.001]])
    out, source = rebin_by_bearing(pts, 3, -INC, INC)
    assert out[1] == pytest.approx(math.hypot(2.0, 0.001)) and source[1] == 1


def test_rebin_fills_holes_between_spreading_points_but_not_across_jumps():
    bearings = beam_bearings(N, AMIN, INC)
    r = _wall_ranges(bearings, 2.0)
    valid = np.isfinite(r)
    moved = propagate_background(r[valid], bearings[valid], np.array([1.2, 0.0, 0.0]))  # close in on it
    lit, _ = rebin_by_bearing(moved, N, AMIN, INC, connect_m=0.0)
    filled, _ = rebin_by_bearing(moved, N, AMIN, INC, connect_m=0.5)
    side = np.abs(bearings) < math.radians(75.0)
    assert np.isnan(lit[side]).sum() > 20  # eq. 3 alone leaves holes near the wall's sides
    assert np.isnan(filled[side]).sum() == 0
    # two separate surfaces (a 3 m jump) are not joined
    pts = np.array([[2.0, 0.0], [5.0, 5 * 4 * INC]])
    out, _ = rebin_by_bearing(pts, 8, -INC, INC, connect_m=0.5)
    assert np.isfinite(out).sum() == 2


# --------------------------------------------------------------------------- free space, eq. 5, spans


def test_observed_free_in_front_of_but_not_behind_the_previous_background():
    bearings = beam_bearings(N, AMIN, INC)
    prev = np.full(N, 5.0)
    ranges = np.full(N, 3.0)
    ranges[100:110] = 6.0  # behind the wall seen at k-1: never seen free
    free = observed_free(ranges, bearings, np.zeros(3), prev, AMIN, INC, 0.4)
    assert free[:100].all() and not free[100:110].any() and free[110:].all()
    # turned by 10 beams: the last 10 bearings were outside the field of view at k-1 (never seen)
    turned = observed_free(np.full(N, 3.0), bearings, np.array([0.0, 0.0, 10 * INC]), prev, AMIN, INC, 0.4)
    assert turned[:-10].all() and not turned[-10:].any()
    # a point between two beams counts as seen free only if both passed beyond it
    prev2 = prev.copy()
    prev2[200] = 2.0
    half = observed_free(np.full(N, 3.0), bearings, np.array([0.0, 0.0, 0.5 * INC]), prev2, AMIN, INC, 0.4)
    assert not half[199] and not half[200] and half[198] and half[201]


def test_moving_points_eq5_absolute_coordinates():
    bearings = np.array([0.0, math.pi / 2])
    pts, beams = moving_points(np.array([3.0, 1.0]), bearings, np.array([True, True]),
                               np.array([1.0, 2.0, math.pi / 2]))
    np.testing.assert_allclose(pts, [[1.0, 5.0], [0.0, 2.0]], atol=1e-12)
    assert beams.tolist() == [0, 1]


def test_occlusion_mask_spans_inclusive_and_clipped():
    m = occlusion_mask(np.array([[2, 4], [10, 10], [-5, 0], [7, 3], [11, 99]]), 12)
    assert np.flatnonzero(m).tolist() == [0, 2, 3, 4, 10, 11]
    assert not occlusion_mask(None, 5).any()
    assert not occlusion_mask(np.zeros((0, 2), np.int32), 5).any()


def test_attenuate_freeze_over_frames_versus_absorption():
    """A target standing still in front of the background: without the freeze it is absorbed once the
    weight falls to 1; with its bins frozen (verified target) it stays moving."""
    n = 40
    base = np.full(n, 6.0)
    scan = base.copy()
    scan[18:22] = 2.0
    frozen = occlusion_mask(np.array([[17, 22]]), n)
    cfg = CFG
    out = {}
    for freeze in (False, True):
        bg = initialise_background(base, AMIN, INC, MAX_RANGE, cfg)
        for _ in range(5):
            bg, _ = attenuate_background(bg, base, np.zeros(3), cfg)  # weights reach 15
        counts = []
        for _ in range(30):
            bg, res = attenuate_background(bg, scan, np.zeros(3), cfg, frozen if freeze else None)
            counts.append(int(res.moving[18:22].sum()))
        out[freeze] = (counts, bg.weight[18:22].copy())
    counts, w = out[False]
    assert counts[:13] == [4] * 13 and counts[-1] == 0  # 15 -> 1 after 14 frames, then background
    counts, w = out[True]
    assert counts == [4] * 30 and (w == 15).all()


def test_verified_target_is_not_learned_into_the_background():
    """Bins frozen by a verified target: σ capped at frozen_sigma_max_m (a target 1 m in front of the surface
    is nearer even where the bin's history gives σ = 1.5 m), a consistent nearer reading does not pull the
    background, and the reveal rule does not apply there."""
    frozen = [True, False, True, False, True, False]
    r_back, w, moving, case, _ = _update(
        [5.0, 5.0, 5.0, 5.0, 5.0, 5.0], [10] * 6, [4.0, 4.0, 4.9, 4.9, 3.0, 3.0], sigma=1.5, frozen=frozen,
        unobserved=[False, False, False, False, True, True])
    assert moving.tolist() == [True, False, False, False, True, False]
    assert case.tolist() == [CASE_NEARER, CASE_CONSISTENT, CASE_CONSISTENT, CASE_CONSISTENT, CASE_NEARER,
                             CASE_REVEALED]
    # frozen: the surface behind is kept; free: 4.0 is followed by follow_nearer, 3.0 revealed is taken
    assert r_back[[0, 2, 4]].tolist() == [5.0, 5.0, 5.0]
    assert r_back[1] == pytest.approx(5.0 - CFG.slow_approach.follow_nearer * 1.0)
    assert r_back[5] == 3.0
    assert w.tolist() == [10, 11, 10, 11, 10, CFG.attenuation.w_init]


# --------------------------------------------------------------------------- receding targets


def _box_scan(b: np.ndarray, box_range: float, rng: np.random.Generator | None = None) -> np.ndarray:
    """A flat 0.6 m face at x = box_range in front of a wall at x = 8 m (beam-wise ranges)."""
    y = 8.0 * np.tan(b)
    r = 8.0 / np.cos(b)
    face = np.abs(box_range * np.tan(b)) < 0.3
    r[face] = box_range / np.cos(b[face])
    if rng is not None:
        r = r + rng.normal(0.0, 0.02, r.shape)
    del y
    return r


def test_a_target_receding_along_the_beams_is_moving_only_with_the_recession_cue():
    """A box in the first scan (so in the first background) drives straight away from a still scanner at
    0.4 m/s (3.2 cm a scan, range noise 2 cm): eq. 4 finds it consistent in every scan. With the recession
    cue beams of its face are moving once its background has been pushed back by more than
    recession_threshold_m (the completion of a verified target then takes the rest of its face), and no beam
    of the wall is."""
    b = beam_bearings(N, AMIN, INC)
    for threshold in (math.inf, CFG.recession.threshold_m):
        rng = np.random.default_rng(3)
        cfg = bg_params({"recession.threshold_m": threshold})
        bg = initialise_background(_box_scan(b, 4.0), AMIN, INC, MAX_RANGE, cfg)
        on_face, elsewhere = [], 0
        for k in range(1, 31):
            rk = 4.0 + 0.032 * k
            bg, res = attenuate_background(bg, _box_scan(b, rk, rng), np.zeros(3), cfg)
            face = np.abs(rk * np.tan(b)) < 0.3
            on_face.append(int((res.moving & face).sum()))
            elsewhere += int((res.moving & ~face).sum())
        assert elsewhere == 0
        if math.isinf(threshold):
            assert sum(on_face) == 0
        else:
            assert sum(on_face[:3]) == 0  # not before the face has receded by about the threshold
            assert all(f > 0 for f in on_face[10:]), on_face


def test_a_still_scene_with_range_noise_has_no_receding_surface():
    b = beam_bearings(N, AMIN, INC)
    rng = np.random.default_rng(4)
    bg = initialise_background(_box_scan(b, 4.0), AMIN, INC, MAX_RANGE, CFG)
    for _ in range(200):
        bg, res = attenuate_background(bg, _box_scan(b, 4.0, rng), np.zeros(3), CFG)
        assert res.counts["receding"] == 0 and not res.moving.any()


def test_free_standing_is_a_compact_surface_in_front_of_what_is_behind_it():
    b = beam_bearings(N, AMIN, INC)
    r = _box_scan(b, 4.0)
    face = np.abs(4.0 * np.tan(b)) < 0.3
    ok = free_standing(r, b, 0.15, 1.2, 0.1)
    assert ok[face].all() and not ok[~face].any()  # the wall is one long segment on each side
    # the same face touching a nearer surface on one side (a box corner): not free-standing
    r2 = r.copy()
    r2[face.argmax() - 5: face.argmax()] = 3.0  # a nearer object right beside it, a separate segment
    assert not free_standing(r2, b, 0.15, 1.2, 0.1)[face].any()
    # a face longer than max_extent_m: not free-standing
    assert not free_standing(r, b, 0.15, 0.5, 0.1)[face].any()


# --------------------------------------------------------------------------- the last free range


def _stood_verified(cfg: BackgroundParams, proved: bool = True) -> tuple[BackgroundMap, np.ndarray, np.ndarray]:
    """A wall at 6 m (10 scans); a target comes and stands at 2 m in beams 18–21, verified (frozen) for 20
    scans, always moving. ``proved``: its track had travelled far enough. The map, the wall and the scan."""
    n = 40
    base = np.full(n, 6.0)
    scan = base.copy()
    scan[18:22] = 2.0
    frozen = occlusion_mask(np.array([[17, 22]]), n)
    bg = initialise_background(base, AMIN, INC, MAX_RANGE, cfg)
    for _ in range(10):
        bg, _ = attenuate_background(bg, base, np.zeros(3), cfg)
    for _ in range(20):
        bg, res = attenuate_background(bg, scan, np.zeros(3), cfg, frozen, proved=frozen & proved)
        assert res.moving[18:22].all()
    return bg, base, scan


def _stand_then_lose_track(cfg: BackgroundParams, proved: bool = True) -> tuple[list[int], BackgroundMap]:
    """:func:`_stood_verified`, then its track is lost: 100 scans (8 s at 12.5 Hz) without a verified target.
    Moving beams of the target per unverified scan."""
    bg, _, scan = _stood_verified(cfg, proved)
    counts = []
    for _ in range(100):
        bg, res = attenuate_background(bg, scan, np.zeros(3), cfg)
        assert not res.moving[:18].any() and not res.moving[22:].any()  # the wall is never moving
        counts.append(int(res.moving[18:22].sum()))
    return counts, bg


def test_a_standing_target_keeps_its_free_range_after_its_track_is_lost():
    """Without the last free range the standing target is absorbed once the weights run out (the refresh of
    section I.C, 20 → 1 in 19 scans) and is never moving again; with ``free_range_frames = 125`` (10 s) its
    bins keep the wall behind it and its 4 beams stay moving through all 100 unverified scans; a target
    whose track had not travelled ``free_range_min_travel_m`` (not proved) is absorbed as before."""
    counts, bg = _stand_then_lose_track(bg_params({"verified.free_range_frames": 0}))
    assert counts[:19] == [4] * 19 and counts[20:] == [0] * 80
    assert bg.free_range is None and np.allclose(bg.r_back[18:22], 2.0)
    cfg = bg_params({"verified.free_range_frames": 125})
    counts, bg = _stand_then_lose_track(cfg, proved=False)
    assert counts[:19] == [4] * 19 and counts[20:] == [0] * 80
    counts, bg = _stand_then_lose_track(cfg)
    assert counts == [4] * 100
    assert np.allclose(bg.r_back[18:22], 6.0) and (bg.weight[18:22] == CFG.attenuation.w_max).all()
    assert bg.free_range is not None and np.allclose(bg.free_range[18:22], 2.0)
    assert np.isnan(np.delete(bg.free_range, range(18, 22))).all()
    assert bg.free_age is not None and (bg.free_age[18:22] == 100).all()


def test_the_free_range_expires_and_is_forgotten_when_the_space_behind_is_seen_again():
    """``free_range_frames = 50``: the weights are held 50 scans after the loss, then fall (19 scans) and the
    target is absorbed. A target that walks away (the wall seen again) leaves nothing: a box put down in its
    place later, never verified, is absorbed as eq. 4 alone would; and a reading in a remembered bin that is
    not the target (a box at 4 m where it stood at 2 m) is not held either."""
    counts, _ = _stand_then_lose_track(bg_params({"verified.free_range_frames": 50}))
    assert counts[:69] == [4] * 69 and counts[70:] == [0] * 30
    cfg = bg_params({"verified.free_range_frames": 1000})
    for box_range, leave in ((2.0, True), (4.0, False)):
        bg, base, _ = _stood_verified(cfg)
        if leave:
            bg, res = attenuate_background(bg, base, np.zeros(3), cfg)  # the target left
            assert not res.moving.any() and bg.free_range is not None and np.isnan(bg.free_range).all()
        box = base.copy()
        box[18:22] = box_range
        counts = []
        for _ in range(60):
            bg, res = attenuate_background(bg, box, np.zeros(3), cfg)
            counts.append(int(res.moving.sum()))
        assert counts[:19] == [4] * 19 and counts[20:] == [0] * 40


def test_the_free_range_moves_with_the_observer():
    """The observer turns 0.5° (one beam) a scan: the remembered place moves with its bins as the background
    does (eq. 2, eq. 3): 40 scans after the track is lost the target, standing in the world, is still moving
    and the remembered ranges are in exactly its 4 beams, 40 beams lower than where it was verified."""
    n = 120
    delta = np.array([0.0, 0.0, INC])
    bearings = AMIN + INC * np.arange(n)

    def scan_at(k: int) -> np.ndarray:
        r = np.full(n, 6.0)
        world = bearings + k * INC  # the scanner's bearings in the world frame after k scans
        r[(world >= AMIN + 98.5 * INC) & (world < AMIN + 102.5 * INC)] = 2.0
        return r

    cfg = bg_params({"verified.free_range_frames": 125})
    bg = initialise_background(np.full(n, 6.0), AMIN, INC, MAX_RANGE, cfg)
    k = 0
    for _ in range(10):
        k += 1
        bg, _ = attenuate_background(bg, np.full(n, 6.0), delta, cfg)
    for _ in range(20):
        k += 1
        frozen = np.convolve(scan_at(k) < 6.0, np.ones(3), "same") > 0
        bg, res = attenuate_background(bg, scan_at(k), delta, cfg, frozen)
    verified_at = np.flatnonzero(scan_at(k) < 6.0)
    counts = []
    for _ in range(40):
        k += 1
        s = scan_at(k)
        bg, res = attenuate_background(bg, s, delta, cfg)
        assert not res.moving[s >= 6.0].any()
        counts.append(int(res.moving[s < 6.0].sum()))
    assert counts == [4] * 40
    assert bg.free_range is not None
    held = np.flatnonzero(np.isfinite(bg.free_range))
    assert held.tolist() == np.flatnonzero(scan_at(k) < 6.0).tolist() == (verified_at - 40).tolist()
    assert np.allclose(bg.free_range[held], 2.0)


def test_a_remembered_target_is_moving_whatever_the_background_learned_since():
    """``free_range_moving``: the target stood at 2 m before the wall at 6 m, verified 20 scans, then its
    track is lost and its bins have learned it (r* = 2 m: what the nearest-wins rebinning of a moving
    observer's background brings in from the beside bins). The weights held alone (the last free range) leave
    it consistent with r*, never moving; with the option its 4 beams are moving through 50 unverified scans
    (it still stands δ in front of the range it freed). With ``free_range_frames = 25`` a place renewed by
    one verified scan lasts 25 scans from then, not from the scan it was taken; a target that walks away (the
    wall seen again) is forgotten at once."""
    def lose(cfg: BackgroundParams, scans: int, bg: BackgroundMap | None = None) -> tuple[list[int], BackgroundMap]:
        if bg is None:
            bg, _, _ = _stood_verified(cfg)
            bg.r_back[18:22] = 2.0
        scan = np.full(40, 6.0)
        scan[18:22] = 2.0
        counts = []
        for _ in range(scans):
            bg, res = attenuate_background(bg, scan, np.zeros(3), cfg)
            assert not res.moving[:18].any() and not res.moving[22:].any()
            counts.append(int(res.moving[18:22].sum()))
        return counts, bg

    held = bg_params({"verified.free_range_frames": 125})
    assert lose(held, 50)[0] == [0] * 50
    moving = bg_params({"verified.free_range_frames": 125, "verified.free_range_moving": True})
    assert lose(moving, 50)[0] == [4] * 50
    short = bg_params({"verified.free_range_frames": 25, "verified.free_range_moving": True})
    counts, bg = lose(short, 20)
    assert counts == [4] * 20
    scan = np.full(40, 6.0)
    scan[18:22] = 2.0
    frozen = occlusion_mask(np.array([[17, 22]]), 40)
    bg, res = attenuate_background(bg, scan, np.zeros(3), short, frozen, proved=frozen)  # verified once more
    assert res.moving[18:22].all()
    counts, bg = lose(short, 30, bg)
    assert counts[:25] == [4] * 25 and counts[25:] == [0] * 5  # 25 scans from the renewal, then gone
    counts, bg = lose(moving, 5)
    bg, res = attenuate_background(bg, np.full(40, 6.0), np.zeros(3), moving)  # it walks away
    assert not res.moving.any() and bg.free_range is not None and np.isnan(bg.free_range).all()


def test_the_cached_trigonometry_of_a_geometry_is_the_computed_one_and_read_only() -> None:
    """``beam_trig`` gives the bearings of ``beam_bearings`` and their cos and sin bit for bit, shared
    (one computation per geometry) and read-only; ``complete_verified`` with it gives what it gives
    computing them, on random scans, targets and the 361- and 1081-beam geometries."""
    from services.background.attenuation import beam_bearings, beam_trig

    rng = np.random.default_rng(11)
    completed = 0
    for n, a0, inc in ((361, -np.pi / 2, np.pi / 360), (1081, -3 * np.pi / 4, np.radians(0.25))):
        b, c, s = beam_trig(n, a0, inc)
        assert beam_trig(n, a0, inc)[1] is c and not (b.flags.writeable or c.flags.writeable or s.flags.writeable)
        ref = beam_bearings(n, a0, inc)
        assert b.tobytes() == ref.tobytes() and c.tobytes() == np.cos(ref).tobytes()
        assert s.tobytes() == np.sin(ref).tobytes()
        for _ in range(100):
            r = np.where(rng.random(n) < 0.1, np.nan, rng.uniform(0.5, 8.0, n))
            r[n // 3:n // 3 + 40] = rng.uniform(1.9, 2.1)  # a target in front
            frozen = np.zeros(n, bool)
            frozen[n // 3 - 5:n // 3 + 45] = rng.random(50) < 0.9
            moving = frozen & (rng.random(n) < 0.3)
            args = (moving, r, b, frozen, 0.2, 0.5, 1.0, 0.3)
            got, want = complete_verified(*args, trig=(c, s)), complete_verified(*args)
            assert np.array_equal(got, want)
            completed += int(want.sum() > moving.sum())
    assert completed > 20


def test_occlusion_mask_by_bincount_equals_the_add_at_form() -> None:
    """occlusion_mask's +1/−1 edges by two bincounts against np.add.at of the same edges, on random spans
    (reversed, empty, beyond either end of the scan, overlapping), and no spans."""
    from services.background.attenuation import occlusion_mask

    rng = np.random.default_rng(29)
    for _ in range(300):
        n = int(rng.integers(1, 400))
        spans = np.sort(rng.integers(-20, n + 20, (int(rng.integers(0, 12)), 2)), axis=1)
        spans[: len(spans) // 4] = spans[: len(spans) // 4, ::-1]  # some reversed: ignored
        s = spans.reshape(-1, 2)
        first, last = np.maximum(s[:, 0], 0), np.minimum(s[:, 1], n - 1)
        ok = first <= last
        edges = np.zeros(n + 1, dtype=np.int64)
        np.add.at(edges, first[ok], 1)
        np.add.at(edges, last[ok] + 1, -1)
        assert np.array_equal(occlusion_mask(spans, n), np.cumsum(edges[:n]) > 0)
