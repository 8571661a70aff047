"""The procedural scenario suite (issue 19 §2): deterministic per seed, every file a valid scenario that
`artrack eval` runs, and no path through walls or boxes (the generator's own check refuses one)."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from services.cli import main
from services.eval.sources import scenario_source
from services.sim.generate import (
    GenerationError,
    Layout,
    check_scenario,
    densify,
    generate_scenario,
    layout_of,
    rect_distance,
    segment_distance,
)
from services.sim.scenario import TargetSpec, load_scenario, parse_scenario

SEEDS = range(6)


@pytest.fixture(scope="module")
def texts() -> dict[int, str]:
    return {s: generate_scenario(s) for s in SEEDS}


def test_same_seed_same_file_byte_for_byte(texts: dict[int, str], tmp_path: Path) -> None:
    assert generate_scenario(3) == texts[3]
    assert len(set(texts.values())) == len(texts)
    assert main(["scenarios", "generate", "--seed", "2", "--count", "3", "--out", str(tmp_path)]) == 0
    files = sorted(tmp_path.glob("*.toml"))
    assert [f.name for f in files] == ["gen-00002.toml", "gen-00003.toml", "gen-00004.toml"]
    assert [f.read_text() for f in files] == [texts[2], texts[3], texts[4]]


def test_every_file_is_a_valid_scenario_that_eval_runs(texts: dict[int, str]) -> None:
    kinds = set()
    for seed, text in texts.items():
        sc = parse_scenario(text)
        assert sc.name == f"gen-{seed:05d}" and sc.seed == seed and 25.0 <= sc.duration_s <= 45.0
        assert sc.effects.time_skew and sc.effects.mixed_pixels > 0.0
        assert len(sc.targets) <= 10
        check_scenario(sc, layout_of(sc))  # also from the file alone: walls, glass and boxes
        kinds |= {t.kind for t in sc.targets}
        kinds.add(sc.scanner.model)
        n = int(re.search(r"targets: (\d+)", text).group(1))  # type: ignore[union-attr]
        assert n == len(sc.targets)
    assert {"s300", "lms1xx", "urg-04lx"} & kinds and "person" in kinds
    src = scenario_source(texts[0], robot="r", max_frames=5)
    assert len(src.frames) == 5 and src.frames[0].scan.ranges.size > 100


def test_a_path_through_a_wall_or_a_box_is_refused(texts: dict[int, str]) -> None:
    sc = parse_scenario(texts[0])
    lay = layout_of(sc)
    wall = np.array(sc.world.walls[0])
    mid = 0.5 * (wall[:2] + wall[2:])
    normal = np.array([wall[1] - wall[3], wall[2] - wall[0]])
    normal /= np.linalg.norm(normal)
    through = TargetSpec(waypoints=(tuple(mid - 2 * normal), tuple(mid + 2 * normal)), speed_mps=1.0)
    bad = dataclasses.replace(sc, targets=sc.targets + (through,))
    with pytest.raises(GenerationError, match=rf"target {len(sc.targets) + 1}: a person comes 0\.\d\d m from the "
                                              "world"):
        check_scenario(bad, lay)
    if sc.world.boxes:
        cx, cy = sc.world.boxes[0][:2]
        into = TargetSpec(waypoints=((cx - 0.1, cy), (cx + 0.1, cy)), speed_mps=0.5)
        with pytest.raises(GenerationError, match="from the world"):
            check_scenario(dataclasses.replace(sc, targets=(into,)), lay)
    obs = dataclasses.replace(sc.observer, start=(*(mid - 1.0 * normal), 0.0), waypoints=(tuple(mid + normal),),
                              max_speed_mps=0.6)
    with pytest.raises(GenerationError, match="the observer comes"):
        check_scenario(dataclasses.replace(sc, observer=obs, targets=()), lay)


def test_geometry_helpers() -> None:
    pts = np.array([[0.0, 1.0], [3.0, 0.0], [0.5, 0.0]])
    d = segment_distance(pts, np.array([[0.0, 0.0, 1.0, 0.0]]))
    assert np.allclose(d[:, 0], [1.0, 2.0, 0.0])
    r = rect_distance(pts, np.array([[0.0, 0.0, 1.0, 1.0, 45.0]]))
    assert r[0, 0] == pytest.approx(1.0 - np.sqrt(0.5)) and r[2, 0] == 0.0
    line = densify(np.array([[0.0, 0.0], [1.0, 0.0]]), 0.25)
    assert line.shape == (5, 2) and np.allclose(line[:, 0], [0, 0.25, 0.5, 0.75, 1.0])
    room = Layout("t", walls=[(0.0, -5.0, 0.0, 5.0)], boxes=[(3.0, 0.0, 1.0, 1.0, 0.0)],
                  blocked=[(3.0, 0.0, 1.0, 1.0, 0.0)], regions=[(-10.0, -10.0, 10.0, 10.0)])
    assert not room.path_clear(np.array([[-1.0, 0.0], [1.0, 0.0]]), 0.3)  # through the wall
    assert room.path_clear(np.array([[1.0, 2.0], [5.0, 2.0]]), 0.3)  # past the box
    assert not room.path_clear(np.array([[1.0, 0.7], [5.0, 0.7]]), 0.3)  # grazing it
    assert room.hidden_from(np.array([1.0, 0.0]), np.array([5.0, 0.0]))  # the box hides what is behind it
    assert not room.hidden_from(np.array([1.0, 0.0]), np.array([1.0, 4.0]))


def test_the_generated_suite_has_static_worlds_and_every_scanner() -> None:
    """Over the first 20 development seeds (a coarse look at the distribution; docs/evaluation.md has the
    figures of the reporting seeds)."""
    scs = [load_scenario(generate_scenario(s)) for s in range(20)]
    assert 2 <= sum(1 for sc in scs if not sc.targets) <= 8  # a share of 0.2 are static worlds
    assert {sc.scanner.model for sc in scs} == {"s300", "lms1xx", "urg-04lx"}
    assert any(t.follow for sc in scs for t in sc.targets)  # groups
    assert any(t.dwell_s for sc in scs for t in sc.targets)  # stop-and-go, standing for a while
    assert any(sc.observer.waypoints for sc in scs) and any(not sc.observer.waypoints for sc in scs)
    assert any(sc.world.glass for sc in scs)
