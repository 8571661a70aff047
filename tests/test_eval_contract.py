"""`artrack eval`: metrics.json, tracks.jsonl and truth.jsonl as DESIGN §6 says (mirrors
../shared/tools/contract-check), on a tiny scenario, real recordings and an own MCAP recording."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import ROOT, artrack_cmd, need_data

TINY = """
name = "contract-tiny"
duration_s = 8.0
seed = 3
[world]
walls = [[-1.0, -3.0, 10.0, -3.0], [-1.0, 3.0, 10.0, 3.0], [10.0, -3.0, 10.0, 3.0]]
[observer]
start = [0.0, 0.0, 0.0]
waypoints = [[1.0, 0.0]]
max_speed_mps = 0.2
max_turn_dps = 10.0
odom_noise = [0.01, 0.01]
[[targets]]
kind = "person"
waypoints = [[6.0, -2.0], [6.0, 2.0]]
speed_mps = 1.0
start_s = 0.0
loop = true
"""

METRICS = ["frames", "duration_s", "processing_fps", "tracks_confirmed", "rms_pred_error_m", "nis", "categories",
           "votes", "moving_points_per_frame"]
TRUTH_METRICS = ["mota", "motp_m", "id_switches", "false_tracks", "missed_targets", "gospa_mean"]


def _jsonl(path: Path) -> list[dict]:  # type: ignore[type-arg]
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _check_common(m: dict) -> None:  # type: ignore[type-arg]
    for k in METRICS:
        assert k in m, k
    assert set(m["rms_pred_error_m"]) >= {"mean", "std", "max"}
    assert set(m["nis"]) >= {"mean", "lower", "upper", "inside_fraction"}
    assert isinstance(m["votes"], list) and m["categories"] == len(m["votes"])


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("tiny")
    (d / "tiny.toml").write_text(TINY)
    out = d / "ev"
    r = subprocess.run(artrack_cmd("eval", str(d / "tiny.toml"), "--out", str(out)), cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return out


def test_tiny_scenario_contract(tiny_run: Path) -> None:
    m = json.loads((tiny_run / "metrics.json").read_text())
    _check_common(m)
    for k in [*TRUTH_METRICS, "static_false_moving_rate"]:
        assert k in m, k
    assert m["frames"] == 100 and m["duration_s"] == pytest.approx(8.0)
    assert 0.0 <= m["static_false_moving_rate"] <= 1.0
    tracks, truth = _jsonl(tiny_run / "tracks.jsonl"), _jsonl(tiny_run / "truth.jsonl")
    assert [r["frame"] for r in tracks] == list(range(100))
    assert [r["stamp"] for r in tracks] == pytest.approx([k / 12.5 for k in range(100)])
    assert len(truth) == 100
    for row in truth:
        (t,) = row["targets"]
        assert set(t) >= {"id", "kind", "x", "y"} and t["kind"] == "person"
        assert t["x"] == pytest.approx(6.0)  # world frame: the target walks along x = 6
    rows = [t for r in tracks for t in r["tracks"]]
    assert rows, "no tracks at all on a person walking 6 m in front of the scanner"
    assert set(rows[0]) >= {"id", "x", "y", "vx", "vy", "category", "confirmed"}
    confirmed = [t for t in rows if t["confirmed"]]
    # world frame: confirmed tracks sit on the walking line x = 6 (the laser starts at the origin)
    assert confirmed and np.median([abs(t["x"] - 6.0) for t in confirmed]) < 0.3


def test_tiny_scenario_report(tiny_run: Path) -> None:
    html = (tiny_run / "report.html").read_text()
    for f in ("topview.png", "rms_tracks.png", "nis.png", "votes.png", "categories.png"):
        assert (tiny_run / f).stat().st_size > 5000, f
        assert f in html


def test_tamu_recording_counts_people(tmp_path: Path) -> None:
    from services.eval.run import evaluate

    src = need_data("tamu_example3.npz")
    m = evaluate(str(src), tmp_path, figures=False)
    _check_common(m)
    assert m["frames"] == 71 and m["gt_unique_people"] == 2
    assert m["distinct_confirmed_tracks"] == m["tracks_confirmed"]
    assert not (tmp_path / "truth.jsonl").exists()  # no per-frame labels
    assert [r["frame"] for r in _jsonl(tmp_path / "tracks.jsonl")] == list(range(71))


def test_leg_labels_in_laser_frame(tmp_path: Path) -> None:
    from services.eval.run import evaluate

    src = need_data("mir_legs_test_front.npz")
    m = evaluate(str(src), tmp_path, figures=False, max_frames=60)
    for k in TRUTH_METRICS:
        assert k in m, k
    assert 0.0 <= m["leg_recall"] <= 1.0 and 0.0 <= m["leg_recall_clusters"] <= 1.0
    assert "static_false_moving_rate" not in m
    with np.load(src) as z:
        annotated = np.flatnonzero(z["annotated_scan"][:60])
        idx, xy = z["legs_scan_index"], z["legs_xy"]
    truth = _jsonl(tmp_path / "truth.jsonl")
    assert [r["frame"] for r in truth] == list(annotated)
    row = truth[0]
    got = sorted((t["x"], t["y"]) for t in row["targets"])
    want = sorted((float(a), float(b)) for a, b in xy[idx == row["frame"]])
    np.testing.assert_allclose(np.array(got), np.array(want), atol=1e-6)


def _record_mcap(path: Path, toml: Path, robot: str = "rec") -> None:
    """An own recording of a simulated run, in the layout of `artrack record`."""
    from common import keys, schema
    from services.eval.chain import Chain
    from services.eval.sources import open_source
    from services.observe.record import McapRecorder

    src = open_source(str(toml), robot=robot, max_frames=40)
    chain = Chain(robot)
    with path.open("wb") as fh:
        rec = McapRecorder(fh)
        t = 0

        def put(topic: tuple[str, str], msg: schema.Message) -> None:
            nonlocal t
            t += 1000
            rec.write(keys.key("artrack", robot, *topic), schema.encode(msg), t)

        for f in src.frames:
            assert len(f.odom) == 1 and f.truth is not None
            put(keys.ODOM, f.odom[0])
            put(keys.TRUTH, f.truth)
            put(keys.SCAN, f.scan)
            out = chain.step(f.scan, f.odom)
            put(keys.MOVING, out.moving)
            put(keys.CLUSTERS, out.clusters)
            put(keys.TRACKS, out.tracks)
            put(keys.VERIFIED, out.verified)
        rec.finish()


def test_own_mcap_recording(tmp_path: Path) -> None:
    from services.eval.run import evaluate

    toml = tmp_path / "tiny.toml"
    toml.write_text(TINY)
    _record_mcap(tmp_path / "run.mcap", toml)
    m_sc = evaluate(str(toml), tmp_path / "scenario", figures=False, max_frames=40, robot="rec")
    m_re = evaluate(str(tmp_path / "run.mcap"), tmp_path / "rerun", figures=False, robot="rec")
    m_as = evaluate(str(tmp_path / "run.mcap"), tmp_path / "asrec", figures=False, score_recorded=True)
    want = (tmp_path / "scenario" / "tracks.jsonl").read_text()
    assert want.count("\n") == 40
    assert (tmp_path / "rerun" / "tracks.jsonl").read_text() == want
    assert (tmp_path / "asrec" / "tracks.jsonl").read_text() == want
    assert (tmp_path / "rerun" / "truth.jsonl").read_text() == (tmp_path / "scenario" / "truth.jsonl").read_text()
    for m in (m_re, m_as):
        for k in ("mota", "gospa_mean", "static_false_moving_rate", "tracks_confirmed"):
            a, b = m_sc[k], m[k]
            assert (a == b) or (isinstance(a, float) and math.isnan(a) and math.isnan(b)), k


def test_person_track_labels_from_npz(tmp_path: Path) -> None:
    """gt_* labels (person tracks, laser frame) become truth.jsonl rows with their own identities."""
    from services.eval.run import evaluate

    n, beams = 30, 181
    rng = np.random.default_rng(5)
    ranges = (4.0 + 0.01 * rng.standard_normal((n, beams))).astype(np.float32)
    gt_index = np.array([3, 3, 4, 10], np.int32)
    gt_id = np.array([7, 8, 7, 8], np.int32)
    gt_xy = np.array([[1.0, 0.5], [2.0, -0.5], [1.1, 0.5], [2.0, -0.4]], np.float32)
    np.savez(tmp_path / "rec.npz", ranges=ranges, angle_min=np.float64(-np.pi / 2),
             angle_increment=np.float64(np.pi / (beams - 1)), range_min=np.float64(0.05),
             range_max=np.float64(10.0), frame_id=np.str_("laser"), stamp=np.arange(n) * 0.1,
             bag_time=np.arange(n) * 0.1, gt_scan_index=gt_index, gt_id=gt_id, gt_xy=gt_xy)
    m = evaluate(str(tmp_path / "rec.npz"), tmp_path / "ev", figures=False)
    truth = _jsonl(tmp_path / "ev" / "truth.jsonl")
    assert [r["frame"] for r in truth] == [3, 4, 10]
    assert truth[0]["targets"] == [{"id": 7, "kind": "person", "x": 1.0, "y": 0.5},
                                   {"id": 8, "kind": "person", "x": 2.0, "y": -0.5}]
    assert m["labelled_frames"] == 3 and m["true_targets"] == 2
    assert m["missed_targets"] == 2 and m["mota"] == 0.0  # a static wall: nothing is ever tracked
