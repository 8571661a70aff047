"""The world-frame memory of static structure (services/background/static_memory.py; issue 20): distinct-scan
counting, rolling eviction, the verified-target exclusion, and on real scans, the moving beams and confirmed
tracks it removes while a target walking past static structure is still tracked."""

from __future__ import annotations

import functools
import math
import queue
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common import schema
from common.config import Params, ParamsError, StaticMemoryParams
from services.background.static_memory import FreeSpace, StaticMemory, cell_keys, memory_acts, near_points, veto_static
from services.classifier.pipeline import marked_clusters
from services.eval.chain import Chain
from services.eval.run import source_params
from services.eval.scoring import to_truth_frame
from services.eval.sources import open_source
from services.tracker.pipeline import TrackerStage
from tests.conftest import recording_steps

ON = ("background.static_memory.enabled=true",)
OFF = ("background.static_memory.enabled=false",)
GAP = 0.5  # classifier.clustering.break_distance_m
FRAMES = 300
CONFIRMED_BEFORE, CONFIRMED_AFTER = 2, 1  # measured with the defaults (the baseline of 0.2 m): 2 -> 1, moving beams
# a scan 6.80 -> 5.05; without the baseline 2 -> 0 (6.80 -> 5.49); before the registration's retry from the last
# motion 5 -> 2 (12.59 -> 9.92)


def _memory(**kw: float | bool) -> StaticMemory:
    """A memory that judges each beam by itself (the cluster veto, the moving margin, the verified hold and the
    baseline off unless asked for)."""
    base: dict[str, float | bool] = {"cluster_fraction": 0.0, "moving_margin_m": 0.0, "verified_hold_s": 0.0,
                                     "min_baseline_m": 0.0}
    return StaticMemory(StaticMemoryParams.model_validate({"enabled": True} | base | kw))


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


def _post_and_follower(x: float) -> tuple[np.ndarray, np.ndarray]:
    """Laser-frame (bearings, ranges) from a laser at (x, 0) heading +x: a post at (3, 1) in the world (beams
    0–4) and an arc 1.5 m ahead of the laser, across its line of travel (beams 5–9): what moves with the robot."""
    world_post = np.stack([np.full(5, 3.0), 1.0 + 0.02 * np.arange(5)], axis=1)
    follower = np.stack([np.full(5, x + 1.5), -0.1 + 0.05 * np.arange(5)], axis=1)
    d = np.concatenate([world_post, follower]) - np.array([x, 0.0])
    return np.arctan2(d[:, 1], d[:, 0]), np.hypot(d[:, 0], d[:, 1])


def test_with_a_baseline_only_scans_from_elsewhere_count_so_what_moves_with_the_robot_is_not_structure() -> None:
    """The robot drives 2 cm a scan; a post stands, an arc keeps 1.5 m ahead (a followed person). Eq. 4 held both
    static for twenty scans, then finds both moving. Every recent scan counted, the arc is structure too (its
    last scans' returns lie within r); with a baseline of 0.2 m only scans taken 0.2 m behind count, and there
    the arc was 0.2 m back."""
    vetoed: dict[float, list[int]] = {}
    for baseline in (0.0, 0.2):
        mem = _memory(min_scans=2, min_baseline_m=baseline, scans=40, window_s=5.0)
        for k in range(21):
            x = 0.02 * k
            bearings, ranges = _post_and_follower(x)
            moving = np.full(10, k == 20)
            out, static, _ = veto_static(mem, ranges, bearings, np.array([x, 0.0, 0.0]), moving, np.ones(10, bool),
                                         None, None, np.zeros(2), 0.08 * k, GAP)
        vetoed[baseline] = np.flatnonzero(static).tolist()
    assert vetoed[0.0] == list(range(10))  # the post and the follower
    assert vetoed[0.2] == list(range(5))  # the post only
    # the count itself: a place hit from where the laser is now does not count, from 0.3 m away it does
    mem = _memory(min_baseline_m=0.2)
    for k in range(2):
        mem.remember(0.1 * k, np.array([[2.0, 0.0]]), np.zeros(2))
    q = np.array([[2.0, 0.0]])
    assert mem.distinct_scans(q, 0.05, away_from=np.zeros(2)).tolist() == [0]
    assert mem.distinct_scans(q, 0.05, away_from=np.array([0.3, 0.0])).tolist() == [2]
    assert mem.distinct_scans(q, 0.05).tolist() == [2]  # no position asked: every scan


def test_near_points_equals_the_distance_to_every_centre() -> None:
    """The bounding-box shortcut leaves the answer as the plain nearest-centre distance test gives it."""
    rng = np.random.default_rng(11)
    for _ in range(50):
        n, k = int(rng.integers(1, 80)), int(rng.integers(1, 6))
        world = rng.uniform(-3.0, 3.0, (n, 2))
        valid = rng.random(n) < 0.8
        centres = rng.uniform(-3.0, 3.0, (k, 2))
        margin = float(rng.uniform(0.05, 1.5))
        d2 = np.min(np.sum((world[:, None, :] - centres[None, :, :]) ** 2, axis=2), axis=1)
        assert near_points(world, valid, centres, margin).tolist() == (valid & (d2 <= margin * margin)).tolist()


def test_near_points_by_columns_is_the_broadcast_distance_bit_for_bit() -> None:
    """near_points's column form (|p − c|² from the x and y columns, the box by columns) answers as the (n, k, 2)
    broadcast summed over its last axis: centres with NaN and inf, and returns at exactly the margin from a
    centre (quarter-metre grids: the squares are exact), where one rounding would flip the answer."""
    rng = np.random.default_rng(12)
    ties = 0
    for _ in range(300):
        n, k = int(rng.integers(1, 120)), int(rng.integers(1, 70))
        world = rng.integers(-12, 13, (n, 2)) * 0.25 if rng.random() < 0.5 else rng.uniform(-3.0, 3.0, (n, 2))
        centres = rng.integers(-12, 13, (k, 2)) * 0.25 if rng.random() < 0.5 else rng.uniform(-3.0, 3.0, (k, 2))
        centres[rng.random((k, 2)) < 0.05] = rng.choice([np.nan, np.inf, -np.inf])
        valid = rng.random(n) < 0.8
        margin = float(rng.choice([0.25, 0.5, 0.75])) if rng.random() < 0.5 else float(rng.uniform(0.05, 1.5))
        c = centres[np.isfinite(centres).all(axis=1)]
        want = np.zeros(n, dtype=bool)
        if c.shape[0]:
            d2 = np.min(np.sum((world[:, None, :] - c[None, :, :]) ** 2, axis=2), axis=1)
            want = valid & (d2 <= margin * margin)
            ties += int(np.count_nonzero(valid & (d2 == margin * margin)))
        got = near_points(world, valid, centres, margin)
        assert got.dtype == np.bool_ and got.tolist() == want.tolist()
    assert ties > 50


def _reference_distinct_scans(mem: StaticMemory, query: np.ndarray, radius: np.ndarray | float,
                              before: float = math.inf, away_from: np.ndarray | None = None) -> np.ndarray:
    """distinct_scans written plainly: every remembered point of the scans that count, against every query."""
    c = mem.config
    scans = [s for s in mem._scans if s[1] <= before]
    if away_from is not None and c.min_baseline_m > 0.0:
        here = np.asarray(away_from, dtype=np.float64)[:2]
        scans = [s for s in scans if float(np.sum((np.asarray(s[3]) - here) ** 2)) >= c.min_baseline_m ** 2]
    q = np.asarray(query, dtype=np.float64).reshape(-1, 2)
    r = np.minimum(np.broadcast_to(np.asarray(radius, dtype=np.float64), (q.shape[0],)), c.radius_max_m)
    out = np.zeros(q.shape[0], dtype=np.int64)
    for _, _, p, _ in scans:
        if p.shape[0]:
            d2 = np.sum((p[None, :, :] - q[:, None, :]) ** 2, axis=2)
            out += (d2 <= (r ** 2)[:, None]).any(axis=1)
    return out


def test_distinct_scans_is_the_plain_count_over_every_remembered_point() -> None:
    """The grid index (built by columns, the baseline on Python floats, scan numbers by repeat) counts as the
    plain all-pairs form: random memories with a baseline, a ``before``, per-point and scalar radii, points on
    cell boundaries and at exactly r."""
    rng = np.random.default_rng(13)
    asked = 0
    for trial in range(120):
        mem = _memory(min_baseline_m=float(rng.choice([0.0, 0.2, 0.5])), scans=int(rng.integers(1, 12)),
                      window_s=float(rng.choice([0.5, 1.0, 5.0])), radius_max_m=0.15)
        t = 0.0
        for _ in range(int(rng.integers(1, 15))):
            t += float(rng.choice([0.08, 0.1, -0.05])) if trial % 7 else 0.08
            m = int(rng.integers(0, 40))
            pts = rng.integers(-20, 21, (m, 2)) * 0.05 if rng.random() < 0.5 else rng.uniform(-1.0, 1.0, (m, 2))
            # laser positions on a 0.1 m grid with ``here`` at the origin put some at exactly the baseline
            at = None if rng.random() < 0.2 else rng.integers(-5, 6, 2) * 0.1 if rng.random() < 0.5 else \
                rng.uniform(-0.5, 0.5, 2)
            mem.remember(t, pts, at)
        for _ in range(3):
            nq = int(rng.integers(0, 25))
            q = rng.integers(-20, 21, (nq, 2)) * 0.05 if rng.random() < 0.5 else rng.uniform(-1.0, 1.0, (nq, 2))
            radius = rng.choice([0.05, 0.1, 0.3]) if rng.random() < 0.5 else rng.uniform(0.0, 0.2, nq)
            before = float(rng.choice([math.inf, t, t - 0.1]))
            here = None if rng.random() < 0.3 else np.zeros(2) if rng.random() < 0.5 else rng.uniform(-0.5, 0.5, 2)
            got = mem.distinct_scans(q, radius, before, here)
            assert got.dtype == np.int64
            assert got.tolist() == _reference_distinct_scans(mem, q, radius, before, here).tolist()
            asked += int(np.count_nonzero(got))
    assert asked > 200


def test_the_voxel_thinning_keeps_the_first_point_of_each_voxel_as_np_unique_does() -> None:
    """remember's thinning by one stable sort (and a copy when no voxel holds two points) keeps exactly the
    points ``np.unique(…, return_index=True)`` kept, in scan order, bit for bit."""
    rng = np.random.default_rng(14)
    for _ in range(200):
        m = int(rng.integers(1, 200))
        pts = rng.uniform(-2.0, 2.0, (m, 2)) if rng.random() < 0.5 else rng.integers(-30, 31, (m, 2)) * 0.005
        if rng.random() < 0.3:  # some scans hold no two points in one voxel
            pts = np.unique(np.floor(pts / 0.01), axis=0) * 0.01 + 0.005
        mem = _memory(voxel_m=0.01)
        mem.remember(0.0, pts)
        _, first = np.unique(cell_keys(np.floor(pts / 0.01).astype(np.int64)), return_index=True)
        kept = mem._scans[-1][2]
        want = pts[np.sort(first)]
        assert kept.dtype == want.dtype and kept.shape == want.shape and kept.tobytes() == want.tobytes()
        assert kept is not pts and kept.flags.c_contiguous


def test_world_points_is_eq5_of_moving_points_for_every_beam() -> None:
    """veto_static's world points of every beam are what attenuation.moving_points gives with every beam
    moving, bit for bit (float64 and float32 ranges, zero ranges of no return)."""
    from services.background.attenuation import moving_points
    from services.background.static_memory import world_points

    rng = np.random.default_rng(15)
    for _ in range(50):
        n = int(rng.integers(2, 1082))
        bearings = np.linspace(-2.35, 2.35, n)
        ranges = np.where(rng.random(n) < 0.1, 0.0, rng.uniform(0.1, 30.0, n))
        if rng.random() < 0.3:
            ranges = ranges.astype(np.float32)
        pose = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-np.pi, np.pi)])
        want, _ = moving_points(ranges, bearings, np.ones(n, dtype=bool), pose)
        got = world_points(ranges, bearings, pose)
        assert got.dtype == want.dtype and got.shape == want.shape and got.tobytes() == want.tobytes()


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


def test_a_place_is_seen_free_when_its_beam_and_the_beams_beside_went_farther() -> None:
    cfg = StaticMemoryParams.model_validate({"enabled": True, "free_window_s": 5.0, "free_margin_m": 0.3,
                                             "free_width_m": 0.015, "free_every_s": 0.2})
    free = FreeSpace(cfg)
    bearings, _ = _beams()  # 40 beams of 0.5° about the laser's heading; at 2-3.7 m the 1.5 cm width is 1 beam
    ranges = np.full(40, 4.0)
    ranges[25] = 2.0  # a thin leg on one beam
    ranges[30] = np.nan  # no return
    pose = np.array([1.0, 2.0, math.pi / 2])  # the laser at (1, 2) looking along +y
    free.remember(0.0, pose, ranges, bearings)

    def at(beam: int, rho: float) -> list[float]:
        a = bearings[beam] + pose[2]
        return [pose[0] + rho * math.cos(a), pose[1] + rho * math.sin(a)]

    q = np.array([at(20, 2.0), at(20, 3.69), at(20, 3.71), at(20, 5.0),  # free short of 3.7 m, not beyond
                  at(24, 2.0), at(26, 2.0), at(27, 2.0),  # beside the leg: its beam is in the window
                  at(30, 1.0), at(0, 1.0),  # no return; the first beam (no beam beside it on one side)
                  [3.0, 2.0]])  # behind the laser's field of view
    assert free.seen_free(q, 0.1).tolist() == [1, 1, 0, 0, 0, 0, 1, 0, 0, 0]
    assert free.seen_free(q[:1], 0.0).tolist() == [0]  # only scans before the one asking
    narrow = FreeSpace(cfg.model_copy(update={"free_width_m": 0.0}))  # the point's own beam only
    narrow.remember(0.0, pose, ranges, bearings)
    assert narrow.seen_free(q[4:8], 0.1).tolist() == [1, 1, 1, 0]
    wide = FreeSpace(cfg.model_copy(update={"free_width_m": 0.05}))  # 3 beams either side at 2 m
    wide.remember(0.0, pose, ranges, bearings)
    beside = np.array([at(22, 2.0), at(27, 2.0), at(20, 2.0)])  # the leg at 3 and 2 beams, or farther
    assert free.seen_free(beside, 0.1).tolist() == [1, 1, 1]
    assert wide.seen_free(beside, 0.1).tolist() == [0, 0, 1]
    free.remember(0.1, pose, ranges, bearings)  # within free_every_s of the kept one: not kept
    free.remember(0.3, pose, ranges, bearings)
    assert free.seen_free(q[:1], 1.0).tolist() == [2]
    assert free.seen_free(q[:1], 5.2).tolist() == [1]  # the scan at 0.0 is more than 5 s before
    free.remember(0.35, pose, ranges[:39], bearings[:39])  # other bearings: the scans before do not fit
    assert free.seen_free(q[:1], 1.0).tolist() == [1]  # only the new one is kept


def test_what_stands_where_the_robot_saw_free_space_is_not_vetoed_a_wall_end_is() -> None:
    bearings, _ = _beams()
    n = bearings.shape[0]
    valid = np.ones(n, bool)
    before = np.full(n, 5.0)  # the far wall
    before[:10] = 3.0  # a near wall that ends at beam 9: the depth edge
    now = before.copy()
    now[30:35] = 2.5  # a person who walked in and stopped, held static by eq. 4 (remembered)
    moving = np.zeros(n, bool)
    moving[[8, 9]] = True  # the wall's end: "nearer" than the far wall in its rebinned history
    moving[30:35] = True  # the person moves again: eq. 4 finds the beams moving
    marked = {}
    for window in (0.0, 5.0):
        mem = _memory(min_scans=2, cluster_fraction=0.5, free_window_s=window)
        for t, r in [(0.0, before), (1.0, now), (1.1, now)]:
            veto_static(mem, r, bearings, np.zeros(3), np.zeros(n, bool), valid, None, None, np.zeros(2), t, GAP)
        out, static, _ = veto_static(mem, now, bearings, np.zeros(3), moving, valid, None, None, np.zeros(2),
                                     1.2, GAP)
        marked[window] = np.flatnonzero(static).tolist()
    assert marked[0.0] == [8, 9, 30, 31, 32, 33, 34]  # without the free-space rule the person is structure
    assert marked[5.0] == [8, 9]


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


def test_with_the_birth_veto_a_beam_on_structure_stays_moving_and_is_marked() -> None:
    bearings, ranges = _beams()
    n = ranges.shape[0]
    valid, still, pose = np.ones(n, bool), np.zeros(n, bool), np.array([1.0, -2.0, 0.3])
    mem = _memory(veto_births=True)
    for k in range(2):  # a wall end seen static in two scans
        veto_static(mem, ranges, bearings, pose, still, valid, None, None, np.zeros(2), 0.1 * k, GAP)
    moving = np.zeros(n, bool)
    moving[[5, 6]] = True
    out, marked, count = veto_static(mem, ranges, bearings, pose, moving, valid, None, None, np.zeros(2), 0.2, GAP)
    assert out.tolist() == moving.tolist()  # the beams a confirmed track may take stay moving
    assert count == 2 and np.flatnonzero(marked).tolist() == [5, 6]
    assert mem.points == 3 * n - 2  # the marked beams are not remembered: a mark never feeds itself


def test_the_returns_of_the_trackers_tracks_are_neither_remembered_nor_marked() -> None:
    """A person who stands (or walks with the robot), tracked but never verified: eq. 4 holds their returns
    static; within ``track_margin_m`` of a track the tracker holds (Verified.tracked) they are not
    structure."""
    bearings, ranges = _beams()
    n = ranges.shape[0]
    valid, still, pose = np.ones(n, bool), np.zeros(n, bool), np.zeros(3)
    person = np.array([[3.0, 0.0]])  # beam 20 at 3 m (bearing 0)
    mem = _memory(veto_births=True, track_margin_m=0.05)
    for k in range(3):
        veto_static(mem, ranges, bearings, pose, still, valid, None, None, np.zeros(2), 0.1 * k, GAP, tracked=person)
    # beams 19–21 lie within 5 cm of the track (2.6 cm apart at 3 m): never remembered
    assert mem.points == 3 * (n - 3)
    moving = np.zeros(n, bool)
    moving[[5, 19, 20]] = True
    out, marked, _ = veto_static(mem, ranges, bearings, pose, moving, valid, None, None, np.zeros(2), 0.3, GAP,
                                 tracked=person)
    assert out.tolist() == moving.tolist() and np.flatnonzero(marked).tolist() == [5]
    # without the tracker's word the person is structure, like any wall
    mem = _memory(veto_births=True, track_margin_m=0.05)
    for k in range(3):
        veto_static(mem, ranges, bearings, pose, still, valid, None, None, np.zeros(2), 0.1 * k, GAP)
    _, marked, _ = veto_static(mem, ranges, bearings, pose, moving, valid, None, None, np.zeros(2), 0.3, GAP)
    assert np.flatnonzero(marked).tolist() == [5, 19, 20]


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
    # one-beam clusters kept (min_object_beams = 1): the default drops them, and then these scans give 2 confirmed
    # tracks with the memory and without (moving beams a scan 7.11 -> 5.31): what the memory took here, dropping
    # them takes too
    kept = ("classifier.clustering.min_object_beams=1",)
    before = _mit_csail(OFF + kept)
    after = _mit_csail(ON + kept)
    print(f"mit-csail, first {FRAMES} scans: confirmed {before[0]} -> {after[0]}, moving beams a scan "
          f"{before[1]:.2f} -> {after[1]:.2f} (vetoed {after[2]:.2f})")
    assert before[2] == 0.0 and after[2] >= 1.0
    assert before[1] >= 6.0 and after[1] <= 0.85 * before[1]
    assert before[0] >= CONFIRMED_BEFORE and after[0] <= CONFIRMED_AFTER


def test_without_odometry_the_memory_stands_aside() -> None:
    """leigh_person_following_outdoor_1 has no odometry: ICP alone (or the constant-velocity guess) places the
    scans, and ICP holds the robot to the person it follows, who is then static in the world. With
    ``requires = "odometry"`` (the default) the memory clears on such a frame and vetoes nothing: the chain's moving
    beams are those of the memory off, beam for beam; without it the memory vetoes the person's."""
    def moving(sets: tuple[str, ...]) -> tuple[list[list[int]], int]:
        masks, vetoed = [], 0
        for _, out in recording_steps("leigh_person_following_outdoor_1.npz", sets, 400):
            masks.append(np.flatnonzero(out.moving.moving).tolist())
            vetoed += int(out.moving.diagnostics.get("static_memory", 0))
        return masks, vetoed
    off, _ = moving(OFF)
    on, vetoed_on = moving(ON)
    always, vetoed_always = moving(ON + ("background.static_memory.requires=any",))
    print(f"leigh, 400 scans: vetoed {vetoed_on} requiring odometry, {vetoed_always} with any frame")
    assert on == off and vetoed_on == 0
    assert vetoed_always >= 50 and always != off


def test_which_frames_the_memory_acts_on() -> None:
    """``requires``: odometry — only frames with odometry; registration — odometry or an accepted ICP; any."""
    frames = [(True, False), (True, True), (False, True), (False, False)]  # (from odometry, ICP used)
    assert [memory_acts("odometry", o, i) for o, i in frames] == [True, True, False, False]
    assert [memory_acts("registration", o, i) for o, i in frames] == [True, True, True, False]
    assert [memory_acts("any", o, i) for o, i in frames] == [True, True, True, True]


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


def _confirmed_near_target(out: Any, f: Any) -> bool:
    """Whether a confirmed track lies within 0.5 m of the frame's first target, in the truth frame (the tracker's
    absolute frame is the one of the estimated poses, which the odometry's drift moves off the world)."""
    confirmed = np.asarray(out.tracks.confirmed, bool)
    if not confirmed.any():
        return False
    xy, _ = to_truth_frame(np.asarray(out.tracks.state)[confirmed], np.asarray(out.moving.pose), f.true_pose)
    return bool(np.min(np.hypot(*(xy - f.targets.xy[0]).T)) < 0.5)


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
        tracked += _confirmed_near_target(out, f)
    return moving / hit, tracked / seen, vetoed


def test_a_person_walking_past_posts_and_walls_stays_moving_and_tracked(tmp_path: Path) -> None:
    """With the memory at its strongest (no baseline: every recent scan counts, the robot's 0.3 m/s gives the
    default 0.2 m within the window only now and then) and with the defaults."""
    path = tmp_path / "past_structure.toml"
    path.write_text(PAST_STRUCTURE)
    m_off, t_off, _ = _past_structure(path, OFF)
    m_on, t_on, vetoed = _past_structure(path, ON + ("background.static_memory.min_baseline_m=0",))
    m_def, t_def, vetoed_def = _past_structure(path, ON)
    print(f"person past posts: beams moving {m_off:.3f} -> {m_on:.3f}, frames tracked {t_off:.3f} -> {t_on:.3f}, "
          f"vetoed {vetoed}; defaults {m_def:.3f}, {t_def:.3f}, vetoed {vetoed_def}")
    assert vetoed >= 40  # the memory is at work in this scene (the posts and walls a turning robot sees)
    assert m_on >= 0.9 and m_on >= m_off - 0.01
    assert t_on >= 0.9 and t_on >= t_off - 0.02
    assert vetoed_def > 0 and m_def >= m_off - 0.01 and t_def >= t_off - 0.02


# ---- the tracker's side: no birth nor confirmation on structure, and the extended feedback

RATE_DT = 0.08


def _clusters(k: int, cog: np.ndarray, on_structure: list[bool] | None) -> schema.Clusters:
    z = np.asarray(cog, dtype=float).reshape(-1, 2)
    q = z.shape[0]
    return schema.Clusters(
        robot="t", seq=k, stamp=k * RATE_DT, scan_seq=k, pose=np.zeros(3), points=z.copy(),
        offsets=np.arange(q + 1, dtype=np.int32), cog=z, features=np.zeros((q, 14)),
        category=np.full(q, -1, np.int32), dominant=np.zeros(q, bool),
        beam_span=np.tile(np.array([[100, 110]], np.int32), (q, 1)), votes=np.zeros(0),
        on_structure=None if on_structure is None else np.asarray(on_structure, dtype=bool))


def _walk(marks: Callable[[int], bool | None], frames: int = 40, params: Params | None = None
          ) -> tuple[int | None, int]:
    """A target walking at 1 m/s, 2 m from the laser, its cluster marked on structure in the frames
    ``marks`` says (None: the message carries no marks): the frame it is confirmed in (None: never) and how
    many tracks were started."""
    stage = TrackerStage(params)
    rng = np.random.default_rng(4)
    confirmed_at = None
    for k in range(frames):
        z = np.array([2.0 + 1.0 * k * RATE_DT, 0.5]) + rng.normal(0.0, 0.03, 2)
        mark = marks(k)
        out = stage.on_clusters(_clusters(k, z, None if mark is None else [mark]))
        assert out is not None
        if confirmed_at is None and out[0].confirmed.any():
            confirmed_at = k
    return confirmed_at, int(stage.stats["initiated"])


def test_a_tentative_track_on_remembered_structure_is_not_confirmed_and_none_is_born_there() -> None:
    free, born = _walk(lambda k: None)
    assert free is not None and free <= 10 and born == 1  # the plain walker: confirmed within 10 frames
    assert _walk(lambda k: False) == (free, 1)  # marks that say "not on structure" change nothing
    # born off structure, then on a remembered wall end in every frame: tentative for good
    on_wall, born = _walk(lambda k: k > 0)
    assert on_wall is None and born == 1
    # on structure from the first frame: no track is started at all
    assert _walk(lambda k: True) == (None, 0)
    # a confirmed track keeps taking clusters on structure: the target is not cut out of its own track
    stage = TrackerStage()
    for k in range(40):
        z = np.array([2.0 + 1.0 * k * RATE_DT, 0.5])
        tracks, verified = stage.on_clusters(_clusters(k, z, [k > 20]))  # type: ignore[misc]
    assert tracks.confirmed.tolist() == [True] and verified.clusters.tolist() == [0]


def test_a_tentative_track_mostly_on_structure_is_not_confirmed_with_the_window_rule() -> None:
    window = Params().tracker.management.confirmation.window
    assert window == 6  # the marks below put 4 of every 6 frames on structure
    def four_of_six(k: int) -> bool:
        return k % 3 != 0  # the birth frame and every third one off structure
    # the frame rule alone: the track confirms in a frame whose cluster is not marked
    plain, _ = _walk(four_of_six)
    assert plain is not None and plain % 3 == 0
    # with the window rule: 4 of 6 hits on structure is more than half, so never confirmed (and deleted: each
    # unmarked frame starts a new tentative track, which goes the same way)
    frac = Params().with_overrides({"tracker.management.structure_fraction": 0.5})
    never, born = _walk(four_of_six, params=frac)
    assert never is None and born > 1
    # a track marked in fewer than half its frames is confirmed as before
    assert _walk(lambda k: k % 3 == 1, params=frac)[0] == _walk(lambda k: k % 3 == 1)[0] is not None
    # a confirmed track keeps its marked clusters, whatever the fraction
    stage = TrackerStage(frac)
    for k in range(40):
        z = np.array([2.0 + 1.0 * k * RATE_DT, 0.5])
        tracks, verified = stage.on_clusters(_clusters(k, z, [k > 20]))  # type: ignore[misc]
    assert tracks.confirmed.tolist() == [True] and verified.clusters.tolist() == [0]
    assert stage.tracks.structure.tolist() == [[True] * window] and stage.stats["initiated"] == 1


def test_the_extended_feedback_round_trips_and_an_old_form_message_still_decodes() -> None:
    stage = TrackerStage()
    for k in range(15):  # a walker (confirmed) and a static object (tentative)
        z = np.array([[2.0 + 1.0 * k * RATE_DT, 0.5], [0.0, -3.0]])
        tracks, verified = stage.on_clusters(_clusters(k, z, [False, False]))  # type: ignore[misc]
    assert tracks.confirmed.tolist() == [True, False]
    back = schema.decode(schema.encode(verified), schema.Verified)
    assert back.tracked is not None and back.tracked_kind is not None
    np.testing.assert_allclose(back.tracked, tracks.state[:, [0, 2]])  # every track held, tentative ones too
    assert back.tracked_kind.tolist() == [schema.TRACK_PROVED, schema.TRACK_TENTATIVE]  # it travelled 1.1 m
    assert back.tracked_travelled is not None
    np.testing.assert_allclose(back.tracked_travelled, [14 * RATE_DT, 0.0], atol=1e-6)
    # the marks of the background and of the classifier
    moving = schema.Moving(robot="t", seq=0, stamp=0.0, scan_seq=0, ranges=np.ones(4, np.float32), angle_min=0.0,
                           angle_increment=0.01, moving=np.array([1, 1, 0, 1], bool), points=np.zeros((3, 2)),
                           beams=np.array([0, 1, 3], np.int32), pose=np.zeros(3),
                           on_structure=np.array([1, 0, 0, 0], bool))
    m = schema.decode(schema.encode(moving), schema.Moving)
    assert m.on_structure is not None and m.on_structure.tolist() == [True, False, False, False]
    c = schema.decode(schema.encode(_clusters(0, np.zeros((2, 2)), [True, False])), schema.Clusters)
    assert c.on_structure is not None and c.on_structure.tolist() == [True, False]
    # the old form (no track positions, no marks) decodes with None, and the stages take it
    old = schema.Verified(robot="t", seq=1, stamp=0.0, scan_seq=0, clusters=np.zeros(0, np.int32),
                          track_ids=np.zeros(0, np.int32), occluded=np.zeros((0, 2), np.int32))
    old_back = schema.decode(schema.encode(old), schema.Verified)
    assert old_back.tracked is None and old_back.tracked_kind is None
    chain = Chain("t", Params().with_overrides({"background.static_memory.enabled": True,
                                                "background.static_memory.veto_births": True,
                                                "background.static_memory.track_margin_m": 0.5}))
    chain.background.on_verified(old_back)
    assert chain.background._tracked is None
    chain.background.on_verified(back)
    assert chain.background._tracked is not None and chain.background._tracked.shape == (2, 2)
    # a tentative flag that does not fit its positions is a bad message, refused with the field named
    verified.tracked_kind = np.zeros(3, np.int8)
    with pytest.raises(schema.SchemaError, match="tracked"):
        schema.encode(verified)


def test_the_classifier_marks_a_cluster_when_that_fraction_of_its_points_is_marked() -> None:
    marked = np.array([1, 1, 0, 0, 1, 0, 0, 0], bool)
    beams = np.array([0, 1, 2, 3, 4, 5, 6], np.int64)
    offsets = np.array([0, 2, 4, 7, 7], np.int64)  # four clusters, the last one empty
    assert marked_clusters(marked, beams, offsets, 0.5).tolist() == [True, False, False, False]
    assert marked_clusters(marked, beams, offsets, 0.3).tolist() == [True, False, True, False]


def test_the_background_service_takes_old_and_new_feedback_and_survives_a_bad_one(router, zenoh_client) -> None:
    """``artrack background`` on a real router, the memory on with the birth veto and the tracks' margin: an
    old-form Verified (no track positions), a new one and a payload that is no message; every scan still gives
    its Moving, with the marks."""
    fleet, robot = "smtest", "r1"
    n, inc = 361, math.pi / 360

    def key(node: str, topic: str) -> str:
        return f"{fleet}/{robot}/{node}/{topic}"

    proc = router.start("background-sm", "background", "--robot", robot, "--fleet", fleet,
                        "--set", "background.static_memory.enabled=true",
                        "--set", "background.static_memory.veto_births=true",
                        "--set", "background.static_memory.track_margin_m=0.5",
                        "--set", "background.static_memory.requires=any")  # these scans come without
    got: queue.Queue[schema.Moving] = queue.Queue()
    sub = zenoh_client.declare_subscriber(key("background", "moving"),
                                          lambda s: got.put(schema.decode(s.payload.to_bytes(), schema.Moving)))
    ready: queue.Queue[bool] = queue.Queue()
    stats = zenoh_client.declare_subscriber(key("background", "stats"), lambda s: ready.put(True))
    ready.get(timeout=20.0)
    stats.undeclare()
    time.sleep(0.3)
    pub_scan = zenoh_client.declare_publisher(key("driver", "scan"))
    pub_ver = zenoh_client.declare_publisher(key("tracker", "verified"))
    empty = {"clusters": np.zeros(0, np.int32), "track_ids": np.zeros(0, np.int32),
             "occluded": np.zeros((0, 2), np.int32)}
    feedback = [
        schema.encode(schema.Verified(robot=robot, seq=0, stamp=0.0, scan_seq=0, **empty)),  # old form
        b"\x92\x01not a message",
        schema.encode(schema.Verified(robot=robot, seq=2, stamp=0.16, scan_seq=2, tracked=np.array([[2.0, 0.0]]),
                                      tracked_kind=np.array([schema.TRACK_TENTATIVE], np.int8), **empty)),
    ]
    ranges = np.full(n, 6.0, dtype=np.float32)
    for k in range(4):
        pub_scan.put(schema.encode(schema.Scan(robot=robot, seq=k, stamp=k * 0.08, ranges=ranges,
                                               angle_min=-math.pi / 2, angle_increment=inc, range_max=9.6)))
        m = got.get(timeout=10.0)
        assert m.scan_seq == k
        if k:  # the map's first scan is its reset: the memory starts on the second
            assert m.on_structure is not None and m.on_structure.shape == (n,) and not m.on_structure.any()
        if k < len(feedback):
            pub_ver.put(feedback[k])
            time.sleep(0.2)
    assert proc.poll() is None
    sub.undeclare()


STAND_THEN_WALK = """
name = "stand_then_walk"
duration_s = 30.0
seed = 5

[world]
# a 4 m wide corridor with two wall stubs and a box; the person stands 0.6 m before the left wall, then walks
# slowly along it
walls = [[-1.0, -2.0, 14.0, -2.0], [-1.0, 2.0, 14.0, 2.0], [-1.0, -2.0, -1.0, 2.0], [14.0, -2.0, 14.0, 2.0],
         [5.0, 2.0, 5.0, 1.2], [9.0, -2.0, 9.0, -1.2]]
boxes = [[7.0, 1.6, 0.3, 0.3, 0.0]]

[observer]
start = [0.0, 0.0, 0.0]
waypoints = [[1.5, 0.3], [3.0, -0.3], [4.0, 0.0]]
max_speed_mps = 0.15
max_turn_dps = 15.0
odom_noise = [0.02, 0.01]

[[targets]]
kind = "person"
waypoints = [[3.0, 1.4], [12.5, 1.4], [3.0, 1.4]]
dwell_s = [8.0, 0.0, 0.0]
speed_mps = 0.2
loop = true
"""
#: the memory's variant B (docs/evaluation.md): the cluster veto on verified targets that travelled only (the
#: defaults but for the baseline)
VARIANT_B = ON + ("background.static_memory.moving_margin_m=0", "background.static_memory.verified_hold_s=0")
#: ... with the returns of the tracker's tracks that travelled 0.3 m, and of those resuming a lost one, the proved
#: and the lost ones kept out
TRACKS_OUT = VARIANT_B + ("background.static_memory.track_margin_m=0.5",
                          "background.static_memory.track_min_travel_m=0.3")


def _tracked_while_walking(path: Path, sets: tuple[str, ...], stands_s: float) -> float:
    """The fraction of the frames after the person starts walking (and is seen on ≥ 3 beams) with a confirmed
    track within 0.5 m of them."""
    src = open_source(str(path), robot="t")
    chain = Chain("t", source_params(src, sets=sets), through_wire=False)
    t0, seen, tracked = None, 0, 0
    for f in src.frames:
        out = chain.step(f.scan, f.odom)
        t0 = float(f.scan.stamp) if t0 is None else t0
        if out is None or f.beam_hit is None or f.targets is None or float(f.scan.stamp) - t0 < stands_s:
            continue
        if int((np.asarray(f.beam_hit) > 0).sum()) < 3:
            continue
        seen += 1
        tracked += _confirmed_near_target(out, f)
    return tracked / max(seen, 1)


def test_a_person_who_stood_before_a_wall_then_walks_slowly_is_still_tracked(tmp_path: Path) -> None:
    """Standing, the person is held static by eq. 4 and remembered; walking at 0.2 m/s their moving beams stay
    near what was remembered of them a scan before. With only verified targets kept out (variant B) and every
    recent scan counted, their track is lost and they are vetoed out of the next; with the tracker's tracks kept
    out, or with the baseline (the defaults: this robot drives at 0.15 m/s, so no scan of the last second was
    taken 0.2 m away), they are tracked as with the memory off."""
    path = tmp_path / "stand_then_walk.toml"
    path.write_text(STAND_THEN_WALK)
    no_baseline = ("background.static_memory.min_baseline_m=0",)
    off = _tracked_while_walking(path, OFF, 8.0)
    b = _tracked_while_walking(path, VARIANT_B + no_baseline, 8.0)
    out = _tracked_while_walking(path, TRACKS_OUT + no_baseline, 8.0)
    default = _tracked_while_walking(path, ON, 8.0)
    print(f"stood, then walks: frames tracked off {off:.3f}, variant B {b:.3f}, the tracks kept out {out:.3f}, "
          f"the defaults {default:.3f}")
    assert b <= off - 0.2  # the failure this guards against
    assert out >= off - 0.05 and default >= off - 0.05
