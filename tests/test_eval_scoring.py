"""Scoring: CLEAR-MOT, GOSPA, frame conversion and the run statistics, on hand-computed cases."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from services.eval.scoring import (
    FrameTargets,
    FrameTracks,
    RunLog,
    ScoringConfig,
    category_profiles,
    chain_ids,
    clear_mot,
    finite_summary,
    gospa,
    nis_summary,
    recall_within,
    to_truth_frame,
    track_kinds,
)


def _tracks(frame: int, rows: list[tuple[int, float, float, bool]]) -> FrameTracks:
    ids = np.array([r[0] for r in rows], np.int64)
    xy = np.array([[r[1], r[2]] for r in rows], float).reshape(-1, 2)
    return FrameTracks(frame, frame * 0.08, ids, xy, np.zeros_like(xy), np.zeros(len(rows), np.int64),
                       np.array([r[3] for r in rows], bool))


def _targets(frame: int, rows: list[tuple[int, float, float]]) -> FrameTargets:
    return FrameTargets(frame, frame * 0.08, np.array([r[0] for r in rows], np.int64), ["person"] * len(rows),
                        np.array([[r[1], r[2]] for r in rows], float).reshape(-1, 2))


# --------------------------------------------------------------------------- GOSPA


@pytest.mark.parametrize(("x", "y", "expected"), [
    ([], [], 0.0),
    ([], [(0, 0), (3, 3)], math.sqrt(2 * 0.25 / 2)),  # two missed: c^p/α each
    ([(0, 0)], [(0.3, 0.4)], 0.5),  # exactly at the cut-off: same as one missed + one false
    ([(0, 0), (5, 5)], [(0.1, 0)], math.sqrt(0.01 + 0.125)),
    ([(0, 0), (1, 0)], [(0.9, 0), (0.2, 0)], math.sqrt(0.04 + 0.01)),  # optimal, not greedy in order
])
def test_gospa_hand_cases(x: list[tuple[float, float]], y: list[tuple[float, float]],
                          expected: float) -> None:
    assert gospa(np.array(x, float), np.array(y, float), c=0.5, p=2, alpha=2) == pytest.approx(expected)


def test_gospa_is_symmetric_and_capped() -> None:
    rng = np.random.default_rng(4)
    x, y = rng.uniform(0, 3, (5, 2)), rng.uniform(0, 3, (3, 2))
    assert gospa(x, y) == pytest.approx(gospa(y, x))
    # never more than every point unassigned
    assert gospa(x, y) <= math.sqrt(0.25 / 2 * 8) + 1e-12


# --------------------------------------------------------------------------- CLEAR-MOT


def test_clear_mot_hand_case() -> None:
    truth = [
        _targets(0, [(1, 0, 0), (2, 5, 0)]),
        _targets(1, [(1, 0, 0), (2, 5, 0), (3, 20, 20)]),
        _targets(2, [(1, 0, 0), (2, 5, 0)]),
    ]
    tracks = {
        0: _tracks(0, [(11, 0.1, 0, True)]),
        1: _tracks(1, [(11, 0.1, 0, True), (12, 5.2, 0, True), (13, 9, 9, True)]),
        2: _tracks(2, [(12, 0.05, 0, True), (19, 5.0, 0, False)]),  # 19 tentative: not a hypothesis
    }
    r = clear_mot(tracks, truth, gate_m=0.5)
    # 7 objects; misses: f0 B, f1 C, f2 B = 3; false positives: 13 = 1; switches: A 11 -> 12 = 1
    assert r.mota == pytest.approx(1 - (3 + 1 + 1) / 7)
    assert r.motp_m == pytest.approx((0.1 + 0.1 + 0.2 + 0.05) / 4)
    assert r.id_switches == 1
    assert r.false_tracks == 1  # 13 never matched
    assert r.missed_targets == 1  # C never matched
    assert sorted(r.confirmed_ids) == [11, 12, 13]
    # motmetrics counts a switch apart from the matches: 4 associated pairs = 3 matches + 1 switch
    assert r.counts == {"objects": 7, "matches": 3, "misses": 3, "false_positives": 1, "switches": 1}


def test_clear_mot_gate_excludes_far_pairs() -> None:
    truth = [_targets(0, [(1, 0, 0)])]
    tracks = {0: _tracks(0, [(5, 0.6, 0, True)])}
    assert clear_mot(tracks, truth, gate_m=0.5).mota == pytest.approx(1 - 2)  # 1 miss + 1 false positive
    assert clear_mot(tracks, truth, gate_m=0.7).mota == pytest.approx(1.0)


def test_unlabelled_frames_do_not_count() -> None:
    truth = [_targets(1, [(1, 0, 0)])]
    tracks = {0: _tracks(0, [(7, 9, 9, True)]), 1: _tracks(1, [(5, 0, 0, True)])}
    r = clear_mot(tracks, truth, gate_m=0.5)
    assert r.mota == 1.0 and r.false_tracks == 0


# --------------------------------------------------------------------------- frames


def test_to_truth_frame_world_and_laser() -> None:
    est = np.array([1.0, 2.0, math.pi / 2])  # the tracker's idea of the laser pose (heading +y)
    true = np.array([10.0, 0.0, 0.0])
    state = np.array([[1.0, 0.0, 3.0, 1.0, 0.0]])  # 1 m ahead of the laser, moving forward at 1 m/s
    xy, v = to_truth_frame(state, est, None)  # laser frame
    np.testing.assert_allclose(xy, [[1.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(v, [[1.0, 0.0]], atol=1e-12)
    xy, v = to_truth_frame(state, est, true)  # world frame
    np.testing.assert_allclose(xy, [[11.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(v, [[1.0, 0.0]], atol=1e-12)
    true2 = np.array([0.0, 0.0, math.pi])
    xy, v = to_truth_frame(state, est, true2)
    np.testing.assert_allclose(xy, [[-1.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(v, [[-1.0, 0.0]], atol=1e-12)


# --------------------------------------------------------------------------- run statistics


def test_rms_summary_skips_frames_without_a_value() -> None:
    s = finite_summary(np.array([0.1, np.nan, 0.3, np.inf]))
    np.testing.assert_allclose([s["mean"], s["std"], s["max"]], [0.2, 0.1, 0.3], rtol=1e-12)
    assert all(np.isnan(v) for v in finite_summary(np.array([np.nan])).values())


def test_nis_summary_counts_frames_inside_band() -> None:
    nis = np.array([1.0, 2.0, 5.0, np.nan])
    s = nis_summary(nis, np.array([0.5, 0.5, 0.5, 0.5]), np.array([3.0, 3.0, 3.0, 3.0]))
    assert s["inside_fraction"] == pytest.approx(2 / 3)
    assert s["mean"] == pytest.approx(8 / 3)
    assert s["lower"] == 0.5 and s["upper"] == 3.0
    assert s["below_upper_fraction"] == pytest.approx(2 / 3)
    s = nis_summary(np.array([0.2, 2.0]), np.array([0.5, 0.5]), np.array([3.0, 3.0]))
    assert s["inside_fraction"] == 0.5 and s["below_upper_fraction"] == 1.0


def test_nis_summary_applies_the_papers_one_sided_bound() -> None:
    """Fig. 6: the NIS is compared with the upper end of the one-sided 95 % region, χ²⁻¹_2n(0.95)/n, which
    lies below the two-sided band's upper end; a frame between the two passes only the two-sided test."""
    from scipy.stats import chi2

    from services.tracker.metrics import nis_band

    n = 20
    lo, up = nis_band(n)
    one_sided = chi2.ppf(0.95, 2 * n) / n
    assert lo < one_sided < up
    between = 0.5 * (one_sided + up)
    s = nis_summary(np.array([1.0, 2.0, between, up + 0.1]), np.full(4, lo), np.full(4, up))
    assert s["paper_upper"] == pytest.approx(one_sided, rel=1e-12)
    assert s["paper_inside_fraction"] == pytest.approx(2 / 4)
    assert s["below_upper_fraction"] == pytest.approx(3 / 4)
    assert s["inside_fraction"] == pytest.approx(2 / 4)  # 1.0 is below the two-sided band's lower end


def _msgs(k: int, track_xy: tuple[float, float], moving: list[bool]) -> dict[str, object]:
    tracks = SimpleNamespace(state=np.array([[track_xy[0], 0, track_xy[1], 0, 0]]), pose=np.zeros(3),
                             ids=np.array([4]), category=np.array([1]), confirmed=np.array([True]),
                             rms=0.1 * (k + 1), nis=2.0, nis_lower=1.0, nis_upper=3.0)
    m = np.array(moving)
    mv = SimpleNamespace(pose=np.zeros(3), moving=m, points=np.zeros((int(m.sum()), 2)))
    cl = SimpleNamespace(cog=np.array([[track_xy[0], track_xy[1]]]), category=np.array([2]),
                         votes=np.array([0.0, 3.0, 7.0]))
    ver = SimpleNamespace(clusters=np.array([0]), track_ids=np.array([4]))
    return {"tracks": tracks, "moving": mv, "clusters": cl, "verified": ver}


def test_runlog_metrics_by_hand() -> None:
    log = RunLog()
    beam_hit = np.array([0, 0, 0, 0, 5, -1])
    for k in range(4):
        moving = [k == 0, False, False, False, True, False]  # 1 static beam marked moving, in frame 0
        log.add(k, k * 0.08, **_msgs(k, (1.0, 0.0), moving), targets=_targets(k, [(5, 1.0, 0.1)]),
                true_pose=np.zeros(3), beam_hit=beam_hit)
    log.processing_s = 2.0
    m = log.metrics(ScoringConfig(), scenario=True, rate_hz=12.5)
    assert m["frames"] == 4 and m["duration_s"] == pytest.approx(0.32)
    assert m["processing_fps"] == pytest.approx(2.0)
    assert m["tracks_confirmed"] == 1
    assert m["rms_pred_error_m"]["mean"] == pytest.approx(0.25)
    assert m["rms_pred_error_m"]["max"] == pytest.approx(0.4)
    assert m["static_false_moving_rate"] == pytest.approx(1 / 16)
    assert m["mota"] == 1.0 and m["motp_m"] == pytest.approx(0.1)
    assert m["false_tracks"] == 0 and m["missed_targets"] == 0
    assert m["gospa_mean"] == pytest.approx(0.1)
    assert m["votes"] == [0.0, 3.0, 7.0] and m["categories"] == 3
    assert m["moving_points_per_frame"] == pytest.approx((2 + 1 + 1 + 1) / 4)
    np.testing.assert_array_equal(log.histograms[4], [0, 0, 4])
    # moving points sit at the origin (1 m away): the funnel says the background lost it, not the tracker
    assert m["detection_funnel"] == {"person": {"frames": 4, "visible": 4, "moving": 0, "clustered": 4,
                                                "tracked": 4}}
    kinds = track_kinds(log.mot(ScoringConfig()).matches, {5: "person"})
    assert kinds == {4: "person"}
    assert category_profiles(log.histograms, kinds) == {"person": [0.0, 0.0, 1.0]}


def test_recall_and_leg_identities() -> None:
    frames = [(0, 0.0, np.array([[1.0, 0.0], [1.0, 0.3]])), (1, 0.1, np.array([[1.05, 0.3], [1.02, 0.0]])),
              (5, 0.5, np.array([[1.0, 0.0]]))]
    t = chain_ids(frames)
    assert list(t[0].ids) == [1, 2] and list(t[1].ids) == [2, 1]
    assert list(t[2].ids) == [3]  # a gap of more than two frames starts a new identity
    pts = {0: np.array([[1.0, 0.1]]), 1: np.zeros((0, 2))}
    assert recall_within(t, pts, 0.25) == pytest.approx(2 / 5)


def test_time_to_track_from_first_beam_hit() -> None:
    log = RunLog()
    for k in range(5):
        msgs = _msgs(k, (2.0, 0.0), [False] * 3)
        msgs["tracks"].confirmed = np.array([k >= 3])  # confirmed from frame 3 on
        hit = np.array([0, 7, 0]) if k >= 1 else np.array([0, 0, 0])  # a beam hits target 7 from frame 1
        log.add(k, k * 0.08, **msgs, targets=_targets(k, [(7, 2.0, 0.0)]), true_pose=np.zeros(3), beam_hit=hit)
    m = log.metrics(ScoringConfig(), scenario=True)
    t = m["time_to_track_s"]["7"]
    assert t["appeared_s"] == 0.0 and t["first_seen_s"] == pytest.approx(0.08)
    assert t["tracked_s"] == pytest.approx(0.24) and t["delay_s"] == pytest.approx(0.16)
    assert m["mota"] == pytest.approx(1 - 3 / 5)  # three frames missed
    assert m["mota_visible"] == pytest.approx(1 - 2 / 4)  # frame 0: no beam hit it, not counted
