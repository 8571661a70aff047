"""`artrack eval --distributed` on an augmented scenario: the driver replays the augmented scans (written as an
npz recording) through the real processes, and the tracks, truth and scores equal the in-process run's."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from tests.conftest import ROOT, artrack_cmd, need_data


@pytest.mark.timeout(150)
def test_distributed_augmented_scenario_equals_in_process(tmp_path: Path) -> None:
    need_data("tamu_example2.npz")  # stationary, no odometry, 512 beams; its own people "unknown"
    for name, extra in (("inproc", []), ("dist", ["--distributed", "--timeout", "20"])):
        r = subprocess.run(artrack_cmd("eval", "augment_tamu_example2", "--out", str(tmp_path / name),
                                       "--no-figures", "--max-frames", "60", *extra),
                           cwd=ROOT, capture_output=True, text=True, timeout=140)
        assert r.returncode == 0, r.stderr[-3000:]
    a = (tmp_path / "inproc" / "tracks.jsonl").read_text()
    assert a.count("\n") == 60 and '"confirmed": true' in a
    assert (tmp_path / "dist" / "tracks.jsonl").read_text() == a
    assert (tmp_path / "dist" / "truth.jsonl").read_text() == (tmp_path / "inproc" / "truth.jsonl").read_text()
    ma = json.loads((tmp_path / "inproc" / "metrics.json").read_text())
    mb = json.loads((tmp_path / "dist" / "metrics.json").read_text())
    assert mb["distributed"] is True and mb["source_kind"] == "augment"
    for k in ("mota", "mota_visible", "false_tracks_per_min", "static_tracks", "static_false_moving_rate", "votes"):
        assert json.dumps(ma[k]) == json.dumps(mb[k]), k
