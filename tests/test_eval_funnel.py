"""The funnel diagnostic (services/eval/funnel.py): every missed visible target-frame gets one cause."""

from __future__ import annotations

from pathlib import Path

from services.eval.funnel import STAGE, diagnose_source, summarise

SCENE = """name = "stand_then_walk"
duration_s = 8.0
seed = 3
[world]
walls = [[-1.0, -3.0, 8.0, -3.0], [-1.0, 3.0, 8.0, 3.0], [8.0, -3.0, 8.0, 3.0]]
[observer]
start = [0.0, 0.0, 0.0]
[[targets]]
kind = "person"
waypoints = [[4.0, 1.5], [4.0, -1.5]]
dwell_s = [3.0, 0.0]
speed_mps = 1.0
loop = false
"""


def test_a_person_standing_in_the_first_scan_is_lost_to_the_background_until_it_walks(tmp_path: Path) -> None:
    scene = tmp_path / "stand.toml"
    scene.write_text(SCENE)
    row = diagnose_source(str(scene))
    s = summarise([row])
    assert s["misses"] == row["counts"]["misses"] == s["mot_misses"]  # every miss has exactly one cause
    assert set(s["causes"]) <= set(STAGE)
    # 3 s standing where the first scan put it into the background (37 frames at 12.5 Hz), never tracked yet
    absorbed = s["causes"].get("absorbed, standing/slow", 0)
    assert absorbed >= 30 and s["after_track"].get("absorbed, standing/slow", 0) == 0
    assert s["stages"]["background"] >= 0.8 * s["misses"]
    # once it walks it is tracked, and it keeps its track where it stops at the end (the verified freeze)
    assert s["misses"] <= absorbed + 10
