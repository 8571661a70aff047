"""The world-frame memory of static structure (services/background/static_memory.py; issue 20): distinct-scan
counting, rolling eviction, the verified-target exclusion, and on real scans, the moving beams and confirmed
tracks it removes while a target walking past static structure is still tracked."""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest

from common.config import Params, ParamsError, StaticMemoryParams
from services.background.static_memory import StaticMemory, cell_keys, veto_static
from services.eval.chain import Chain
from services.eval.run import source_params
from services.eval.sources import open_source
from tests.conftest import recording_steps

ON = ("background.static_memory.enabled=true",)
OFF = ("background.static_memory.enabled=false",)
GAP = 0.5  # classifier.clustering.break_distance_m
FRAMES = 300
CONFIRMED_BEFORE, CONFIRMED_AFTER = 5, 2  # measured: 5 -> 2, moving beams a scan 12.59 -> 9.92


def _memory(**kw: float) -> StaticMemory:
    """A memory that judges each beam by itself (the cluster veto, the moving margin and the verified hold off
    unless asked for)."""
    base: dict[str, float] = {"cluster_fraction": 0.0, "moving_margin_m": 0.0, "verified_hold_s": 0.0}
    return StaticMemory(StaticMemoryParams(enabled=True, **(base | kw)))


def test_a_place_counts_the_distinct_scans_that_hit_it_not_their_points() -> None:
    mem = _memory(radius_m=0.05, radius_max_m=0.15)
    mem.remember(0.0, np.array([[1.0, 0.0], [1.01, 0.0], [1.02, 0.0]]))  # one scan, three points
    mem.remember(0.1, np.array([[1.0, 0.02]]))
    mem.remember(0.2, np.array([[3.0, 3.0]]))
    q = np.array([[1.0, 0.0], [1.06, 0.0], [1.2, 0.0], [3.0, 3.04], [3.0, 3.06]])
    assert mem.distinct_scans(q, 0.05).tolist() == [2, 1, 0, 1, 0]
    # a radius per point, clipped to the grid's cell (0.15 m: the 0.18 m to (1.02, 0) is not reached)
    assert mem.distinct_scans(q[:3], np.array([0.01, 0.2, 0.2])).tolist() == [1, 2, 0]
    assert mem.points == 5


def test_neighbouring_cells_are_searched_across_cell_and_sign_boundaries() -> None:
    mem = _memory(radius_m=0.05, radius_max_m=0.15)
    for k, p in enumerate([(0.151, 0.0), (-0.001, -0.001), (0.149, 0.149)]):
        mem.remember(0.1 * k, np.array([p]))
    assert mem.distinct_scans(np.array([[0.149, 0.0], [0.001, 0.001], [0.151, 0.151]]), 0.05).tolist() == [1, 1, 1]
    # distinct cells, distinct keys (negative coordinates included)
    cells = np.array([[0, 0], [-1, 0], [0, -1], [-1, -1], [1, 0], [0, 1]])
    assert len(set(cell_keys(cells).tolist())) == len(cells)


def test_old_scans_roll_out_by_count_by_time_and_when_time_goes_back() -> None:
    at = np.array([[2.0, 1.0]])
    mem = _memory(scans=3, window_s=10.0)
    for k in range(5):
        mem.remember(0.1 * k, at)
    assert mem.distinct_scans(at, 0.05).tolist() == [3]  # the last 3 of 5
    mem = _memory(scans=10, window_s=1.0)
    for t in (0.0, 0.5, 1.4):
        mem.remember(t, at)
    assert mem.distinct_scans(at, 0.05).tolist() == [2]  # 0.0 is more than 1 s before 1.4
    mem.remember(0.2, at)  # a stamp before the newest kept: the memory starts again
    assert mem.distinct_scans(at, 0.05).tolist() == [1]
    mem.clear()
    assert mem.distinct_scans(at, 0.05).tolist() == [0] and mem.points == 0


def _beams(n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    inc = math.radians(0.5)
    return -0.5 * n * inc + inc * np.arange(n), np.full(n, 3.0)


def test_a_moving_beam_on_a_place_of_two_scans_is_vetoed_but_not_on_a_verified_target() -> None:
    bearings, ranges = _beams()
    n = ranges.shape[0]
    valid = np.ones(n, bool)
    pose = np.array([1.0, -2.0, 0.3])
    mem = _memory(min_scans=2, verified_margin_m=0.03)
    still = np.zeros(n, bool)
    for k in range(2):  # two scans of a static surface, nothing verified: every beam remembered
        out, _, vetoed = veto_static(mem, ranges, bearings, pose, still, valid, None, None, np.zeros(2), 0.1 * k, GAP)
        assert vetoed == 0 and not out.any()
    assert mem.points == 2 * n
    moving = np.zeros(n, bool)
    moving[[5, 20, 21, 30]] = True
    frozen = np.zeros(n, bool)
    frozen[20] = True  # a verified target's bin; beams 19 and 21 are 2.6 cm from it (within the margin)
    never = np.zeros(n, bool)
    never[35] = True  # a veiling point
    out, _, vetoed = veto_static(mem, ranges, bearings, pose, moving, valid, frozen, never, np.zeros(2), 0.2, GAP)
    assert vetoed == 2 and np.flatnonzero(out).tolist() == [20, 21]
    # this scan remembered its static beams only: not the moving (vetoed) ones, the verified ones nor the
    # veiling point; a target's trail does not become "structure"
    assert mem.points == 3 * n - 6
    # only one scan of that place: not yet structure
    mem = _memory(min_scans=2)
    veto_static(mem, ranges, bearings, pose, still, valid, None, None, np.zeros(2), 0.0, GAP)
    out, _, vetoed = veto_static(mem, ranges, bearings, pose, moving, valid, None, None, np.zeros(2), 0.1, GAP)
    assert vetoed == 0 and out.tolist() == moving.tolist()


def test_pose_error_widens_the_radius_up_to_its_cap() -> None:
    bearings, ranges = _beams()
    n = ranges.shape[0]
    valid = np.ones(n, bool)
    mem = _memory(min_scans=1, radius_m=0.03, pose_sigmas=2.0, radius_max_m=0.15)
    veto_static(mem, ranges, bearings, np.zeros(3), np.zeros(n, bool), valid, None, None, np.zeros(2), 0.0, GAP)
    moving = np.ones(n, bool)
    shifted = np.array([0.08, 0.0, 0.0])  # the whole scan 8 cm off (a pose error)
    out, _, vetoed = veto_static(mem, ranges, bearings, shifted, moving, valid, None, None, np.zeros(2), 0.1, GAP)
    assert vetoed == 0
    mem.clear()
    veto_static(mem, ranges, bearings, np.zeros(3), np.zeros(n, bool), valid, None, None, np.zeros(2), 0.0, GAP)
    sigma = np.array([0.03, 0.0])
    out, _, vetoed = veto_static(mem, ranges, bearings, shifted, moving, valid, None, None, sigma, 0.1, GAP)
    assert vetoed == n  # r = 0.03 + 2 × 0.03 = 0.09 m


def _remember_wall(mem: StaticMemory, scans: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    bearings, ranges = _beams()
    valid = np.ones(ranges.shape[0], bool)
    for k in range(scans):
        veto_static(mem, ranges, bearings, np.zeros(3), np.zeros(ranges.shape[0], bool), valid, None, None,
                    np.zeros(2), 0.1 * k, GAP)
    return bearings, ranges, valid


def test_a_cluster_goes_whole_when_half_of_it_lies_on_structure_else_none_of_it() -> None:
    mem = _memory(cluster_fraction=0.5)
    bearings, ranges, valid = _remember_wall(mem)  # a wall at 3 m over beams 0-39, two scans
    # beams 10-13: one cluster (2.6 cm apart); two of them on the wall, two 0.3 m in front of it
    r = ranges.copy()
    r[[12, 13]] = 2.7
    moving = np.zeros(r.shape[0], bool)
    moving[10:14] = True
    out, _, vetoed = veto_static(mem, r, bearings, np.zeros(3), moving, valid, None, None, np.zeros(2), 0.2, GAP)
    assert vetoed == 4 and not out.any()
    # three of four in front: the cluster stays, the one beam on the wall with it
    r[11] = 2.7
    out, _, vetoed = veto_static(mem, r, bearings, np.zeros(3), moving, valid, None, None, np.zeros(2), 0.3, GAP)
    assert vetoed == 0 and np.flatnonzero(out).tolist() == [10, 11, 12, 13]
    # judged beam by beam, the cluster loses its beam on the wall (its centre of gravity jumps)
    mem = _memory()
    _remember_wall(mem)
    out, _, vetoed = veto_static(mem, r, bearings, np.zeros(3), moving, valid, None, None, np.zeros(2), 0.2, GAP)
    assert vetoed == 1 and np.flatnonzero(out).tolist() == [11, 12, 13]


def test_what_eq4_held_static_beside_a_moving_beam_is_not_remembered() -> None:
    bearings, ranges = _beams()
    n = ranges.shape[0]
    valid = np.ones(n, bool)
    moving = np.zeros(n, bool)
    moving[20] = True
    for margin, kept in ((0.0, n - 1), (0.06, n - 5)):  # beams 18, 19, 21, 22 are within 6 cm of beam 20
        mem = _memory(moving_margin_m=margin)
        veto_static(mem, ranges, bearings, np.zeros(3), moving, valid, None, None, np.zeros(2), 0.0, GAP)
        assert mem.points == kept


def test_where_a_verified_target_was_lately_is_neither_remembered_nor_vetoed() -> None:
    # a target verified at beams 18-22 in scan 0, then its track lost (no frozen bins) while it stands there
    bearings, ranges = _beams()
    n = ranges.shape[0]
    valid = np.ones(n, bool)
    frozen = np.zeros(n, bool)
    frozen[18:23] = True
    still = np.zeros(n, bool)
    moving = np.zeros(n, bool)
    moving[20] = True
    for hold, vetoes in ((0.0, 1), (5.0, 0)):
        mem = _memory(verified_hold_s=hold, verified_margin_m=0.03)
        veto_static(mem, ranges, bearings, np.zeros(3), still, valid, frozen, None, np.zeros(2), 0.0, GAP)
        for k in (1, 2):  # it stands there, not verified: remembered without the hold
            veto_static(mem, ranges, bearings, np.zeros(3), still, valid, None, None, np.zeros(2), 0.1 * k, GAP)
        out, _, vetoed = veto_static(mem, ranges, bearings, np.zeros(3), moving, valid, None, None, np.zeros(2), 0.3,
                                  GAP)
        assert vetoed == vetoes and bool(out[20]) == (vetoes == 0)


def test_the_radius_cannot_exceed_the_grid_cell() -> None:
    with pytest.raises(ParamsError, match="radius_m"):
        Params().with_overrides({"background.static_memory.radius_m": 0.2})


# ---- on real scans, and a target that walks past static structure


@functools.lru_cache(maxsize=4)
def _mit_csail(sets: tuple[str, ...]) -> tuple[int, float, float]:
    """The first FRAMES scans of mit-csail.clf.gz (a robot with odometry driving and turning through offices,
    few people): confirmed tracks, moving beams a scan, vetoed beams a scan."""
    confirmed: set[int] = set()
    moving = vetoed = scans = 0
    for _, out in recording_steps("mit-csail.clf.gz", sets, FRAMES):
        scans += 1
        moving += int(np.asarray(out.moving.moving).sum())
        vetoed += int(out.moving.diagnostics.get("static_memory", 0))
        confirmed |= {int(i) for i, c in zip(out.tracks.ids, out.tracks.confirmed, strict=True) if c}
    return len(confirmed), moving / scans, vetoed / scans


def test_on_real_scans_the_memory_removes_moving_beams_and_confirmed_tracks_on_static_structure() -> None:
    before = _mit_csail(OFF)
    after = _mit_csail(ON)
    print(f"mit-csail, first {FRAMES} scans: confirmed {before[0]} -> {after[0]}, moving beams a scan "
          f"{before[1]:.2f} -> {after[1]:.2f} (vetoed {after[2]:.2f})")
    assert before[2] == 0.0 and after[2] >= 1.0
    assert before[1] >= 12.0 and after[1] <= 0.82 * before[1]
    assert before[0] >= CONFIRMED_BEFORE and after[0] <= CONFIRMED_AFTER


PAST_STRUCTURE = """
name = "past_structure"
duration_s = 40.0
seed = 3

[world]
# a 6 m wide room with a wall stub, four posts 10 cm across in a row 0.3 m from the person's path and a box
walls = [[-1.0, -3.0, 12.0, -3.0], [-1.0, 3.0, 12.0, 3.0], [-1.0, -3.0, -1.0, 3.0], [12.0, -3.0, 12.0, 3.0],
         [6.0, -3.0, 6.0, -1.5]]
boxes = [[3.0, 2.5, 0.1, 0.1, 0.0], [5.0, 2.5, 0.1, 0.1, 0.0], [7.0, 2.5, 0.1, 0.1, 0.0], [9.0, 2.5, 0.1, 0.1, 0.0],
         [4.0, -2.0, 0.6, 0.6, 30.0]]

[observer]
# the robot weaves and turns (up to 15°/s) while the person walks past the posts, to and fro
start = [0.0, 0.0, 0.0]
waypoints = [[2.0, -0.8], [3.5, 0.8], [5.0, -0.8], [3.0, 0.0], [1.0, 0.5]]
max_speed_mps = 0.3
max_turn_dps = 15.0
odom_noise = [0.02, 0.01]

[[targets]]
kind = "person"
waypoints = [[10.5, 2.2], [2.0, 2.2], [10.5, 2.2]]
speed_mps = 0.9
loop = true
"""


def _past_structure(path: Path, sets: tuple[str, ...]) -> tuple[float, float, int]:
    """The person of PAST_STRUCTURE: the fraction of its beams moving, of the frames it is seen in (≥ 3 beams)
    with a confirmed track within 0.5 m of it, and the beams the memory vetoed."""
    src = open_source(str(path), robot="t")
    chain = Chain("t", source_params(src, sets=sets), through_wire=False)
    seen = tracked = hit = moving = vetoed = 0
    for f in src.frames:
        out = chain.step(f.scan, f.odom)
        if out is None or f.beam_hit is None or f.targets is None:
            continue
        vetoed += int(out.moving.diagnostics.get("static_memory", 0))
        on = np.asarray(f.beam_hit) > 0
        if on.sum() < 3:
            continue
        seen += 1
        hit += int(on.sum())
        moving += int((np.asarray(out.moving.moving, bool) & on).sum())
        state, confirmed = np.asarray(out.tracks.state), np.asarray(out.tracks.confirmed, bool)
        if confirmed.any():
            x, y = f.targets.xy[0]
            tracked += bool(np.min(np.hypot(state[confirmed, 0] - x, state[confirmed, 2] - y)) < 0.5)
    return moving / hit, tracked / seen, vetoed


def test_a_person_walking_past_posts_and_walls_stays_moving_and_tracked(tmp_path: Path) -> None:
    path = tmp_path / "past_structure.toml"
    path.write_text(PAST_STRUCTURE)
    m_off, t_off, _ = _past_structure(path, OFF)
    m_on, t_on, vetoed = _past_structure(path, ON)
    print(f"person past posts: beams moving {m_off:.3f} -> {m_on:.3f}, frames tracked {t_off:.3f} -> {t_on:.3f}, "
          f"vetoed {vetoed}")
    assert vetoed >= 40  # the memory is at work in this scene (the posts and walls a turning robot sees)
    assert m_on >= 0.9 and m_on >= m_off - 0.01
    assert t_on >= 0.45 and t_on >= t_off - 0.02
