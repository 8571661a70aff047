"""Ray casting against hand-computed ranges: walls at known distances and angles, discs, rectangles,
occlusion, and the max range of the simulated scanner."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.raycast import RayCaster, cast_rays
from services.sim.scenario import load_scenario
from services.sim.simulator import NO_RETURN, Simulator
from services.sim.world import Shapes, rectangle_segments


def shapes(segments=(), circles=(), seg_owner=None, circ_owner=None) -> Shapes:  # type: ignore[no-untyped-def]
    seg = np.asarray(segments, float).reshape(-1, 4)
    cir = np.asarray(circles, float).reshape(-1, 3)
    return Shapes(seg, np.asarray(seg_owner if seg_owner is not None else [0] * len(seg), np.int32),
                  cir, np.asarray(circ_owner if circ_owner is not None else [1] * len(cir), np.int32))


def test_wall_at_known_distance_and_angle() -> None:
    # laser at (1, 2) heading 30°, wall x = 5: range = 4 / cos(30° + α) for beam angle α
    world = shapes([[5.0, -20.0, 5.0, 20.0]])
    alpha = np.radians([-30.0, 0.0, 15.0, -75.0, 70.0, 90.0])  # world bearings 0, 30, 45, -45, 100, 120°
    r, owner = cast_rays([1.0, 2.0, math.radians(30.0)], alpha, world)
    assert r[:4] == pytest.approx([4.0, 4.0 / math.cos(math.radians(30.0)), 4.0 * math.sqrt(2.0),
                                   4.0 * math.sqrt(2.0)], rel=1e-12)
    assert np.isinf(r[4]) and np.isinf(r[5])  # pointing away from the wall
    assert owner.tolist() == [0, 0, 0, 0, -1, -1]


def test_oblique_wall_and_segment_ends() -> None:
    # wall from (0, 3) to (3, 0): the line x + y = 3, laser at the origin heading 0
    world = shapes([[0.0, 3.0, 3.0, 0.0]])
    alpha = np.radians([45.0, 10.0, 0.0, 90.0, -1.0, 91.0, 180.0])
    r, owner = cast_rays([0.0, 0.0, 0.0], alpha, world)
    a10 = math.radians(10.0)
    assert r[0] == pytest.approx(3.0 / math.sqrt(2.0), rel=1e-12)  # perpendicular distance
    assert r[1] == pytest.approx(3.0 / (math.cos(a10) + math.sin(a10)), rel=1e-12)
    assert r[2] == pytest.approx(3.0) and r[3] == pytest.approx(3.0)  # the two end points
    assert np.all(np.isinf(r[4:])) and owner.tolist() == [0, 0, 0, 0, -1, -1, -1]  # past the ends, behind


def test_disc_ranges() -> None:
    # disc centre (4, 0), r = 0.5; laser at the origin heading 0
    world = shapes(circles=[[4.0, 0.0, 0.5]], circ_owner=[7])
    alpha = np.radians([0.0, 5.0, -5.0, 7.0, 8.0, 180.0])
    r, owner = cast_rays([0.0, 0.0, 0.0], alpha, world)
    a = math.radians(5.0)
    expected5 = 4.0 * math.cos(a) - math.sqrt(0.25 - 16.0 * math.sin(a) ** 2)  # 3.6264 m
    assert r[0] == pytest.approx(3.5, rel=1e-12)
    assert r[1] == pytest.approx(expected5, rel=1e-12) and r[2] == pytest.approx(expected5, rel=1e-12)
    assert r[1] == pytest.approx(3.62637, abs=1e-5)
    assert r[3] < 4.0  # 7° is inside the tangent angle asin(0.5 / 4) = 7.18°
    assert np.isinf(r[4]) and np.isinf(r[5])  # 8° passes beside it; 180° looks away
    assert owner.tolist() == [7, 7, 7, 7, -1, -1]


def test_laser_turned_and_moved_sees_the_same_disc() -> None:
    # the same geometry seen from (10, -3) heading 90°: disc at (10, 1), i.e. 4 m ahead
    r, owner = cast_rays([10.0, -3.0, math.pi / 2], np.radians([0.0]), shapes(circles=[[10.0, 1.0, 0.5]]))
    assert r[0] == pytest.approx(3.5, rel=1e-12) and owner[0] == 1


def test_disc_occludes_the_wall_behind_it() -> None:
    world = shapes([[5.0, -10.0, 5.0, 10.0]], circles=[[3.0, 0.0, 0.3]], circ_owner=[2])
    alpha = np.radians([0.0, 3.0, 10.0, -10.0])
    r, owner = cast_rays([0.0, 0.0, 0.0], alpha, world)
    a3 = math.radians(3.0)
    assert r[0] == pytest.approx(2.7) and owner[0] == 2
    assert r[1] == pytest.approx(3.0 * math.cos(a3) - math.sqrt(0.09 - 9.0 * math.sin(a3) ** 2))
    assert owner[1] == 2
    assert r[2] == pytest.approx(5.0 / math.cos(math.radians(10.0))) and owner[2] == 0
    assert r[3] == pytest.approx(r[2]) and owner[3] == 0


def test_nearer_wall_occludes_farther_wall_and_rectangle_faces() -> None:
    # a 1 m x 0.6 m robot centred at (2, 0) heading 0 in front of a wall at x = 6
    rect = rectangle_segments(2.0, 0.0, 1.0, 0.6, 0.0)
    world = shapes(np.vstack([[[6.0, -5.0, 6.0, 5.0]], rect]), seg_owner=[0, 3, 3, 3, 3])
    r, owner = cast_rays([0.0, 0.0, 0.0], np.radians([0.0, 5.0, 30.0]), world)
    assert r[0] == pytest.approx(1.5) and owner[0] == 3  # the rear face at x = 1.5
    assert r[1] == pytest.approx(1.5 / math.cos(math.radians(5.0))) and owner[1] == 3
    assert r[2] == pytest.approx(6.0 / math.cos(math.radians(30.0))) and owner[2] == 0
    # turned by 90°: the 0.6 m width now lies along the beam, the near face at x = 2 - 0.6 / 2 = 1.7
    rot = rectangle_segments(2.0, 0.0, 1.0, 0.6, math.pi / 2)
    r2, _ = cast_rays([0.0, 0.0, 0.0], np.radians([0.0]), shapes(rot, seg_owner=[3] * 4))
    assert r2[0] == pytest.approx(1.7)


def test_batched_caster_matches_one_beam_at_a_time() -> None:
    rng = np.random.default_rng(5)
    segs = rng.uniform(-8, 8, (30, 4))
    circles = np.column_stack([rng.uniform(-6, 6, (10, 2)), rng.uniform(0.05, 0.5, 10)])
    world = shapes(segs, circles, seg_owner=np.arange(30) % 3, circ_owner=np.arange(10) + 10)
    angles = np.radians(np.linspace(-135, 135, 541))
    pose = [0.3, -0.2, 0.7]
    r, owner = RayCaster(angles).cast(pose, world)
    for i in range(0, 541, 37):
        ri, oi = cast_rays(pose, angles[i:i + 1], world)
        assert ri[0] == r[i] and oi[0] == owner[i]
    assert np.all((owner == -1) == np.isinf(r))


def _sim_words(text: str) -> tuple[Simulator, np.ndarray, np.ndarray]:
    sim = Simulator(load_scenario(text), telegrams=False)
    frame = next(iter(sim.frames()))
    return sim, frame.words, frame.beam_hit


NOISELESS = "duration_s = 0.08\n[scanner]\nrange_sigma_m = 0.0\n"


def test_max_range_gives_no_return() -> None:
    # wall 9 m ahead: inside 9.6 m; the forward beam reads 900 cm
    sim, words, hit = _sim_words(NOISELESS + "[world]\nwalls = [[9.0, -50.0, 9.0, 50.0]]\n")
    fwd = int(np.argmin(np.abs(sim.angles)))
    assert words.shape == (541,) and words.dtype == np.uint16 and words[fwd] == 900
    in_range = np.abs(9.0 / np.cos(sim.angles)) <= 9.6
    in_range &= np.cos(sim.angles) > 0
    assert np.all((words != NO_RETURN) == in_range)  # oblique beams beyond 9.6 m: no return
    assert np.all(words[in_range] == np.rint(900.0 / np.cos(sim.angles[in_range])))
    fov = sim.angles[sim.fov]
    assert np.array_equal(hit == 0, (np.abs(9.0 / np.cos(fov)) <= 9.6) & (np.cos(fov) > 0))
    assert np.all(hit[~((np.abs(9.0 / np.cos(fov)) <= 9.6) & (np.cos(fov) > 0))] == -1)
    # the same wall at 12 m: nothing comes back at all
    _, words12, hit12 = _sim_words(NOISELESS + "[world]\nwalls = [[12.0, -50.0, 12.0, 50.0]]\n")
    assert np.all(words12 == NO_RETURN) and np.all(hit12 == -1)
    assert NO_RETURN == 0x1FFF


def test_beam_geometry_is_the_s300_convention() -> None:
    # a wall on the right (y = -2) is seen by beam 0 at -135° ... and the left side is empty
    sim, words, _ = _sim_words(NOISELESS + "[world]\nwalls = [[-20.0, -2.0, 20.0, -2.0]]\n")
    assert sim.angles[0] == pytest.approx(math.radians(-135.0)) and sim.angles[-1] == pytest.approx(math.radians(135))
    assert words[0] == round(200 / math.sin(math.radians(135.0)))  # 2 / sin 45° = 2.83 m
    assert words[90] == 200  # beam 90 at -90°: straight to the right
    assert words[180] == round(200 * math.sqrt(2.0))  # beam 180 at -45°
    assert np.all(words[270:] == NO_RETURN)  # left half sees nothing
    assert sim.fov == slice(90, 451) and sim.fov_angles[0] == pytest.approx(-math.pi / 2)
