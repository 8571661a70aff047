"""`artrack bench --json --quick`: the DESIGN §7 contract (one JSON object, every key), the peers doing the
same work as artrack, every scan of the distributed run answered. No assertion on any timing."""

from __future__ import annotations

import json
import math
import subprocess

import pytest

from services.eval.bench import GOALS, goal_report, percentile
from tests.conftest import ROOT, artrack_cmd

DESIGN_KEYS = {"pipeline_fps": None, "stage_fps": ("decode", "background", "classifier", "tracker"),
               "latency_ms": ("p50", "p99"), "cpu_share": None, "tracker_hz": ("1", "10", "50"),
               "peers": ("stonesoup_jpda", "filterpy_imm", "artlib_fuzzyart")}


@pytest.fixture(scope="module")
def bench() -> dict:
    proc = subprocess.run(artrack_cmd("bench", "--json", "--quick"), cwd=ROOT, capture_output=True, text=True,
                          timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    assert lines, proc.stderr[-2000:]
    return json.loads(lines[-1])


def positive(v: object) -> bool:
    return isinstance(v, int | float) and math.isfinite(v) and v > 0


@pytest.mark.timeout(300)
def test_every_design_key_is_a_positive_number(bench: dict) -> None:
    for key, subs in DESIGN_KEYS.items():
        assert key in bench
        if subs is None:
            assert positive(bench[key]), (key, bench[key])
        else:
            for s in subs:
                assert positive(bench[key][s]), (key, s, bench[key].get(s))
    assert bench["cpu_share"] < 2.0  # a fraction of one core for three services on a 12.5 Hz stream
    assert bench["latency_ms"]["p50"] <= bench["latency_ms"]["p99"]
    assert bench["quick"] is True and bench["beams"] == 361


@pytest.mark.timeout(300)
def test_distributed_run_answered_every_scan(bench: dict) -> None:
    lat = bench["latency_ms"]
    assert lat["frames"] >= 20
    assert lat["received"] == lat["frames"]
    assert set(bench["cpu_share_by_service"]) == {"background", "classifier", "tracker", "router"}
    assert bench["cpu_share"] == pytest.approx(sum(v for k, v in bench["cpu_share_by_service"].items()
                                                   if k != "router"), abs=1e-3)


@pytest.mark.timeout(300)
def test_peers_do_the_same_work(bench: dict) -> None:
    for name, targets in (("filterpy_imm", 1), ("filterpy_imm_10_targets", 10)):
        imm = bench["peer_details"][name]
        assert imm["targets"] == targets
        assert imm["max_state_difference"] < 1e-9  # filterpy's IMM and ours give the same estimates
    art = bench["peer_details"]["artlib_fuzzyart"]
    assert art["samples"] >= 10 and art["same_labels"] is True


def test_goal_report_says_by_how_much_a_goal_is_missed() -> None:
    out = {"pipeline_fps": 125.0, "latency_ms": {"p99": 20.0}, "cpu_share": 0.1, "tracker_hz": {"10": 600.0},
           "peers": {"stonesoup_jpda": 5.0, "filterpy_imm": math.nan}}
    rep = goal_report(out)
    assert set(rep) == {path for path, _, _ in GOALS}
    assert rep["pipeline_fps"]["met"] is False and rep["pipeline_fps"]["missed_by_factor"] == pytest.approx(2.0)
    assert rep["latency_ms.p99"]["missed_by_factor"] == pytest.approx(2.0)
    assert rep["cpu_share"]["met"] is True and rep["tracker_hz.10"]["met"] is True
    assert rep["peers.stonesoup_jpda"]["missed_by_factor"] == pytest.approx(2.0)
    assert rep["peers.filterpy_imm"]["met"] is None and rep["tracker_hz.50"]["value"] is None
    assert percentile([1.0, 2.0, 3.0, 4.0, 5.0], 50) == 3.0


def test_fuzzy_art_column_sums_are_the_sequential_row_sums() -> None:
    """The speed-up in FuzzyART.learn (docs/performance.md) keeps artlib's left-to-right sums bit for bit."""
    import numpy as np

    from services.classifier.fuzzy_art import l1_columns, l1_rows

    rng = np.random.default_rng(7)
    for c in (1, 2, 3, 9, 300, 9000):
        a = np.minimum(rng.random(28)[:, None], rng.random((28, c + 3))[:, :c] * 10.0 ** rng.integers(-6, 2))
        np.testing.assert_array_equal(l1_columns(a), l1_rows(np.ascontiguousarray(a.T)))


def test_one_query_for_both_inlier_checks_equals_two() -> None:
    import numpy as np

    from services.background.registration import FrameRegistration

    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 1.0, 200)
    ref = np.concatenate([np.stack([4.0 * t, np.full_like(t, 2.0)], 1), np.stack([np.full_like(t, 4.0), 2 * t], 1)])
    reg = FrameRegistration()
    reg.set_reference(ref)
    pts = ref[::3] + rng.normal(0.0, 0.02, ref[::3].shape)
    a, b = np.array([0.01, -0.02, 0.01]), np.array([0.2, 0.1, -0.05])
    both = reg._inlier_stats(pts, a, b)
    assert both == [reg._inlier_stats(pts, a)[0], reg._inlier_stats(pts, b)[0]]
    assert 0.5 < both[0][0] <= 1.0 and both[1][0] < both[0][0]  # the worse motion has fewer inliers
