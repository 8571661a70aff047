"""`artrack eval --distributed` (real router, sim on a pty, driver, background, classifier, tracker as
separate processes) gives the same tracks.jsonl as the in-process chain. When it does not, the test names
the first frame and stage whose output differs, and the fields."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import ROOT, artrack_cmd, need_data

SHORT = """
name = "short-mixed"
duration_s = 12.0
seed = 11
[world]
walls = [[-2.0, -2.5, 14.0, -2.5], [-2.0, 2.5, 14.0, 2.5], [14.0, -2.5, 14.0, 2.5]]
boxes = [[5.0, 2.2, 0.8, 0.4, 0.0]]
[observer]
start = [0.0, 0.0, 0.0]
waypoints = [[1.5, 0.3], [2.5, 0.0]]
max_speed_mps = 0.3
max_turn_dps = 10.0
odom_noise = [0.02, 0.01]
[[targets]]
kind = "person"
waypoints = [[7.0, 1.2], [3.0, 1.2]]
speed_mps = 1.0
[[targets]]
kind = "robot"
waypoints = [[4.0, -1.3], [8.0, -1.3]]
speed_mps = 0.4
size = [0.6, 0.45]
start_s = 1.0
"""


def _same(x: Any, y: Any) -> bool:
    if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
        return x is not None and y is not None and np.shape(x) == np.shape(y) and \
            bool(np.array_equal(x, y, equal_nan=x.dtype.kind == "f"))
    if isinstance(x, dict):
        return json.dumps(x, sort_keys=True) == json.dumps(y, sort_keys=True)
    if isinstance(x, float) and isinstance(y, float):
        return x == y or (math.isnan(x) and math.isnan(y))
    return bool(x == y)


def first_difference(src: Any, collector: Any, params: Any = None) -> str | None:
    """Replay the in-process chain beside what the processes published; the first stage output that
    differs (frame, stage, fields), or None."""
    from common import keys
    from services.eval.chain import Chain

    chain = Chain("eval", params)
    for f in src.frames:
        out = chain.step(f.scan, f.odom)
        for name, topic in (("moving", keys.MOVING), ("clusters", keys.CLUSTERS), ("tracks", keys.TRACKS),
                            ("verified", keys.VERIFIED)):
            theirs, mine = collector.by_topic[topic].get(f.stamp), getattr(out, name)
            if theirs is None:
                return f"frame {f.frame}: no {name} message from the distributed run"
            fields = [fl.name for fl in dataclasses.fields(mine)
                      if fl.name not in ("seq", "robot") and not _same(getattr(mine, fl.name),
                                                                          getattr(theirs, fl.name))]
            if fields:
                detail = "; ".join(f"{n}: in-process {getattr(mine, n)!r:.300} / distributed "
                                   f"{getattr(theirs, n)!r:.300}" for n in fields)
                return f"frame {f.frame}: {name} differs in {fields}: {detail}"
    return None


@pytest.mark.timeout(180)
def test_distributed_scenario_equals_in_process(tmp_path: Path) -> None:
    from services.eval.distributed import _log_collected, collect
    from services.eval.run import evaluate, source_params, write_outputs
    from services.eval.scoring import RunLog, ScoringConfig
    from services.eval.sources import open_source

    toml = tmp_path / "short.toml"
    toml.write_text(SHORT)
    m_in = evaluate(str(toml), tmp_path / "inproc", figures=False)
    src = open_source(str(toml), robot="eval")
    collector = collect(src, str(toml), "eval", source_params(src), timeout=20)
    log = RunLog()
    _log_collected(src, collector, log)  # exactly what run_distributed does after collecting
    m_di = log.metrics(ScoringConfig(), scenario=True)
    write_outputs(log, m_di, tmp_path / "dist")
    a = (tmp_path / "inproc" / "tracks.jsonl").read_text().splitlines()
    b = (tmp_path / "dist" / "tracks.jsonl").read_text().splitlines()
    assert len(a) == 150
    assert any(json.loads(line)["tracks"] for line in a), "the scenario produced no tracks at all"
    if a != b:
        pytest.fail(f"tracks.jsonl differ ({len(a)} / {len(b)} lines); {first_difference(src, collector)}")
    assert (tmp_path / "inproc" / "truth.jsonl").read_text() == (tmp_path / "dist" / "truth.jsonl").read_text()
    for k in ("mota", "gospa_mean", "tracks_confirmed", "votes", "categories", "rms_pred_error_m", "nis",
              "static_false_moving_rate", "moving_points_per_frame"):
        assert json.dumps(m_in[k]) == json.dumps(m_di[k]), k


NON_DEFAULT = """
[background.attenuation]
delta_m = 0.35
[classifier.fuzzy_art]
rho = 0.9
[tracker.management.confirmation.unfamiliar]
m = 3
"""


@pytest.mark.timeout(150)
def test_distributed_recording_cli_equals_in_process_with_a_parameter_file(tmp_path: Path) -> None:
    """Every process reads the same non-default tree: the distributed run still equals the in-process one,
    and the tree did change the result (against the defaults)."""
    rec = need_data("tamu_example3.npz")
    params = tmp_path / "params.toml"
    params.write_text(NON_DEFAULT)
    runs = (("default", []), ("inproc", ["--params", str(params)]),
            ("dist", ["--params", str(params), "--distributed", "--timeout", "20"]))
    for name, extra in runs:
        r = subprocess.run(artrack_cmd("eval", str(rec), "--out", str(tmp_path / name), "--no-figures", *extra),
                           cwd=ROOT, capture_output=True, text=True, timeout=100)
        assert r.returncode == 0, r.stderr[-3000:]
    a = (tmp_path / "inproc" / "tracks.jsonl").read_text()
    assert a.count("\n") == 71 and '"confirmed": true' in a
    assert (tmp_path / "dist" / "tracks.jsonl").read_text() == a
    assert (tmp_path / "default" / "tracks.jsonl").read_text() != a  # the parameters took effect
    ma = json.loads((tmp_path / "inproc" / "metrics.json").read_text())
    mb = json.loads((tmp_path / "dist" / "metrics.json").read_text())
    assert mb["distributed"] is True and ma["distributed"] is False
    assert mb["votes"] == ma["votes"] and mb["tracks_confirmed"] == ma["tracks_confirmed"]
    assert ma["params"]["classifier"]["fuzzy_art"]["rho"] == 0.9 and ma["params_hash"] == mb["params_hash"]


# A scanner without telegram (the sim publishes the scans itself: no pty, no driver), with sensor effects and
# odometry at another rate, late: the in-process chain gets the same Odom messages before each scan as the
# background service receives.
SHORT_URG = SHORT.replace('name = "short-mixed"\nduration_s = 12.0', 'name = "short-urg"\nduration_s = 5.0') \
    .replace("[world]", """[scanner]
model = "urg-04lx"
[effects]
range_sigma_per_m = 0.01
mixed_pixels = 0.5
dropouts = 0.01
angle_jitter_deg = 0.05
time_skew = true
[world]""").replace("odom_noise = [0.02, 0.01]",
                    "odom_noise = [0.02, 0.01]\nodom_rate_hz = 25.0\nodom_latency_s = 0.05")


@pytest.mark.timeout(180)
def test_distributed_scanner_without_telegram_equals_in_process(tmp_path: Path) -> None:
    from services.eval.distributed import _log_collected, collect
    from services.eval.run import evaluate, source_params, write_outputs
    from services.eval.scoring import RunLog, ScoringConfig
    from services.eval.sources import open_source

    toml = tmp_path / "short_urg.toml"
    toml.write_text(SHORT_URG)
    evaluate(str(toml), tmp_path / "inproc", figures=False)
    src = open_source(str(toml), robot="eval")
    assert src.frames[0].scan.source == "urg-04lx" and len(src.frames) == 50
    assert [len(f.odom) for f in src.frames[:4]] == [0, 2, 2, 3]  # 25 Hz odometry, 0.05 s late, 10 Hz scans
    params = source_params(src)  # the scanner of the scenario: 682 beams, 5.6 m
    assert params.scanner.model == "urg-04lx" and params.scanner.max_range_m == 5.6
    collector = collect(src, str(toml), "eval", params, timeout=20)
    log = RunLog()
    _log_collected(src, collector, log)
    write_outputs(log, log.metrics(ScoringConfig(), scenario=True), tmp_path / "dist")
    a = (tmp_path / "inproc" / "tracks.jsonl").read_text().splitlines()
    b = (tmp_path / "dist" / "tracks.jsonl").read_text().splitlines()
    assert len(a) == 50 and any(json.loads(line)["tracks"] for line in a)
    if a != b:
        pytest.fail(f"tracks.jsonl differ ({len(a)} / {len(b)} lines); {first_difference(src, collector, params)}")
    assert (tmp_path / "inproc" / "truth.jsonl").read_text() == (tmp_path / "dist" / "truth.jsonl").read_text()
