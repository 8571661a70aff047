"""`artrack bench --json --quick`: the DESIGN §7 contract (one JSON object, every key), each figure with its
spread over the runs, the peers doing the same work as artrack, every scan of the distributed runs answered,
the growth figure written. No assertion on any timing."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import pytest

from services.eval.bench import GOALS, goal_report, percentile, spread_of
from tests.conftest import ROOT, artrack_cmd

DESIGN_KEYS = {"pipeline_fps": None, "stage_fps": ("decode", "background", "classifier", "tracker"),
               "latency_ms": ("p50", "p99"), "cpu_share": None, "tracker_hz": ("1", "10", "50", "200"),
               "peers": ("stonesoup_jpda", "filterpy_imm", "artlib_fuzzyart")}


@pytest.fixture(scope="module")
def figure(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("bench") / "growth.png"


@pytest.fixture(scope="module")
def bench(figure: Path) -> dict:
    proc = subprocess.run(artrack_cmd("bench", "--json", "--quick", "--figure", str(figure)), cwd=ROOT,
                          capture_output=True, text=True, timeout=240)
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
def test_every_headline_is_the_median_of_its_runs(bench: dict) -> None:
    spread = bench["spread"]
    assert bench["runs"] == 3
    for path in ("pipeline_fps", "stage_fps.background", "tracker_hz.200", "peers.stonesoup_jpda_ehm_50",
                 "pipeline_fps_1081", "latency_ms.p99", "cpu_share", "distributed_1081.p99"):
        s = spread[path]
        assert len(s["runs"]) == 3, path
        assert s["min"] <= s["median"] <= s["max"], path
        assert s["median"] == pytest.approx(sorted(s["runs"])[1]), path
    assert bench["pipeline_fps"] == spread["pipeline_fps"]["median"]
    assert bench["latency_ms"]["p99"] == spread["latency_ms.p99"]["median"]
    assert len(bench["machine"]["load_avg_runs"]) == 4 and len(bench["machine"]["load_avg_start"]) == 3


@pytest.mark.timeout(300)
def test_distributed_run_answered_every_scan(bench: dict) -> None:
    lat = bench["latency_ms"]
    assert lat["frames"] >= 20 and lat["windows"] == 3
    assert lat["received"] == lat["frames"]
    assert set(bench["cpu_share_by_service"]) == {"background", "classifier", "tracker", "router"}
    assert bench["cpu_share"] == pytest.approx(sum(v for k, v in bench["cpu_share_by_service"].items()
                                                   if k != "router"), abs=1e-3)
    # the end-to-end latency comes with its parts, each scan followed through the four messages
    assert list(bench["latency_hops_ms"]) == ["scan→moving", "moving→clusters", "clusters→verified",
                                              "verified→tracks"]
    assert sum(h["mean"] for h in bench["latency_hops_ms"].values()) == pytest.approx(lat["mean"], rel=1e-3)
    internals = bench["service_internals"]
    assert set(internals) == {"background", "classifier", "tracker"}
    assert "model_tick" in internals["classifier"]["timer_max_ms"]  # the model's publication and save
    assert all(len(v["gc_collections"]) == 3 and v["rss_mb"] > 0 for v in internals.values())
    # each input's handler time (wall and CPU apart) and each output's put time, per service
    for name, parts in {"background": ("handle_scan", "handle_scan_cpu", "handle_odom", "handle_verified",
                                       "put_moving"),
                        "classifier": ("handle_moving", "handle_moving_cpu", "handle_verified", "put_clusters"),
                        "tracker": ("handle_clusters", "handle_clusters_cpu", "put_verified", "put_tracks")}.items():
        for part in parts:
            v = internals[name]
            assert 0 <= v[f"{part}_p50_ms"] <= v[f"{part}_p99_ms"] <= v[f"{part}_max_ms"], (name, part)
    assert set(bench["rss_mb"]) == {"background", "classifier", "tracker", "router"}
    assert bench["rss_mb_max"] == max(bench["rss_mb"].values()) and bench["rss_after_s"] > 0


def test_the_procedural_suite_median_is_of_every_scene_with_its_own_scanner(bench: dict) -> None:
    suite = bench["pipeline_fps_suite"]
    assert set(suite["by_seed"]) == {"0", "1"}  # the quick run's seeds
    assert all(positive(v) for v in suite["by_seed"].values())
    runs = bench["spread"]["pipeline_fps_suite.median"]["runs"]  # each run's median over the scenes
    assert len(runs) == 3 and suite["median"] == pytest.approx(sorted(runs)[1])
    assert bench["goals"]["pipeline_fps_suite.median"]["goal"] == ">= 250"


@pytest.mark.timeout(300)
def test_the_1081_beam_scanner_runs_in_process_and_distributed(bench: dict) -> None:
    assert positive(bench["pipeline_fps_1081"]) and positive(bench["stage_fps_1081"]["background"])
    wide = bench["distributed_1081"]
    assert wide["beams"] == 1081 and wide["rate_hz"] == 25.0 and wide["period_ms"] == 40.0
    assert wide["received"] == wide["frames"] >= 25
    assert wide["real_time"] == (wide["p99"] <= 40.0)
    assert bench["goals"]["distributed_1081.real_time"]["met"] == wide["real_time"]


@pytest.mark.timeout(300)
def test_growth_figure_against_beams_and_targets(bench: dict, figure: Path) -> None:
    g = bench["growth"]
    assert set(g["beams"]) == {"361", "541", "1081"}
    assert set(g["targets"]) == {"1", "10", "50", "200"}
    for v in [*g["targets"].values(), *(b["pipeline_ms"] for b in g["beams"].values())]:
        assert 0 < v["min"] <= v["median"] <= v["max"]
    assert g["targets"]["200"]["median"] == pytest.approx(1e3 / bench["tracker_hz"]["200"], rel=1e-4)
    assert bench["figure"] == str(figure) and figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.timeout(300)
def test_peers_do_the_same_work(bench: dict) -> None:
    for name, targets in (("filterpy_imm", 1), ("filterpy_imm_10_targets", 10)):
        imm = bench["peer_details"][name]
        assert imm["targets"] == targets
        assert imm["max_state_difference"] < 1e-9  # filterpy's IMM and ours give the same estimates
    art = bench["peer_details"]["artlib_fuzzyart"]
    assert art["samples"] >= 10 and art["same_labels"] is True
    # Stone Soup's fast associator beside the brute-force one, at 10 and 50 targets
    assert positive(bench["peers"]["stonesoup_jpda_ehm_10"]) and positive(bench["peers"]["stonesoup_jpda_ehm_50"])
    assert bench["peer_details"]["stonesoup_jpda_ehm_50"]["targets"] == 50


def test_goal_report_says_by_how_much_a_goal_is_missed() -> None:
    out = {"pipeline_fps": 150.0, "latency_ms": {"p99": 20.0}, "cpu_share": 0.1, "tracker_hz": {"10": 900.0},
           "peers": {"stonesoup_jpda": 5.0, "filterpy_imm": math.nan}, "distributed_1081": {"real_time": False}}
    rep = goal_report(out)
    assert set(rep) == {path for path, _, _ in GOALS}
    assert rep["pipeline_fps"]["met"] is False and rep["pipeline_fps"]["missed_by_factor"] == pytest.approx(2.0)
    assert rep["latency_ms.p99"]["missed_by_factor"] == pytest.approx(2.0)
    assert rep["cpu_share"]["met"] is True and rep["tracker_hz.10"]["met"] is True
    assert rep["peers.stonesoup_jpda"]["missed_by_factor"] == pytest.approx(2.0)
    assert rep["peers.filterpy_imm"]["met"] is None and rep["tracker_hz.50"]["value"] is None
    assert rep["distributed_1081.real_time"]["met"] is False and rep["latency_ms_busy_core.p99"]["met"] is None
    assert percentile([1.0, 2.0, 3.0, 4.0, 5.0], 50) == 3.0


def test_spread_is_min_median_max_of_the_finite_runs() -> None:
    assert spread_of([3.0, 1.0, math.nan, 2.0]) == {"min": 1.0, "median": 2.0, "max": 3.0, "runs": [3.0, 1.0, 2.0]}
    assert math.isnan(spread_of([math.nan])["median"])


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
