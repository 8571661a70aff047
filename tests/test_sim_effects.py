"""Real sensor and odometry effects of the simulator (issue 19 §3): each changes the scans (or the odometry)
as specified, and each test fails without its effect. Scanner models other than the S300 give the scan
itself, at their real geometry and rate."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common import schema
from services.eval.chain import Chain
from services.eval.sources import scenario_source
from services.sim import effects
from services.sim.scenario import ScenarioError, load_scenario
from services.sim.simulator import SimFrame, Simulator
from tests.conftest import need_data

# A closed 8 x 6 m room around the laser, a box 2 m ahead of the back wall (two depth edges), and two thin
# pillars; no range noise unless a test adds it.
ROOM = """
duration_s = {duration}
seed = 5
[scanner]
model = "{model}"
range_sigma_m = {sigma}
[effects]
{effects}
[world]
walls = [[-3, -3, 5, -3], [5, -3, 5, 3], [5, 3, -3, 3], [-3, 3, -3, -3]]
boxes = [[3.0, 0.0, 0.4, 1.0, 0.0]]
{world}
[observer]
{observer}
"""


def room(*, model: str = "lms1xx", sigma: float = 0.0, duration: float = 2.0, effects_: str = "",
         world: str = "", observer: str = "") -> str:
    return ROOM.format(model=model, sigma=sigma, duration=duration, effects=effects_, world=world,
                       observer=observer)


def scans(text: str) -> tuple[Simulator, list[SimFrame]]:
    sim = Simulator(load_scenario(text))
    return sim, list(sim.frames())


def ranges_of(sim: Simulator, f: SimFrame) -> np.ndarray:
    """The scan in metres (NaN: no return) for any model."""
    if f.ranges is not None:
        return f.ranges
    return np.where(f.words == 0x1FFF, np.nan, f.words / 100.0)


# --------------------------------------------------------------------------- scanner models


def test_scanner_models_have_their_real_geometry_and_rate() -> None:
    cases = {"s300": (541, 270.0, 12.5, 9.6), "lms1xx": (541, 270.0, 25.0, 20.0),
             "urg-04lx": (682, 681 * 360.0 / 1024.0, 10.0, 5.6)}
    for model, (n, span, rate, max_range) in cases.items():
        sc = load_scenario(room(model=model))
        assert sc.scanner.n_span == n and sc.scanner.span_deg == pytest.approx(span)
        assert sc.scanner.rate_hz == rate and sc.scanner.max_range_m == max_range
        assert Simulator(sc).n_frames == round(2.0 * rate)
    src = scenario_source(room(model="urg-04lx"), robot="r")
    scan = src.frames[3].scan
    assert scan.ranges.shape == (682,) and scan.stamp == 3 / 10.0 and scan.source == "urg-04lx"
    assert scan.angle_increment == pytest.approx(math.radians(360.0 / 1024.0))
    assert scan.angle_min == pytest.approx(-340.5 * math.radians(360.0 / 1024.0)) and scan.range_max == 5.6
    assert src.frames[3].beam_hit.shape == (682,)  # beam_hit over every beam of a model without telegram
    # a model's keys still override its defaults
    assert load_scenario('[scanner]\nmodel = "lms1xx"\nrate_hz = 50\n').scanner.rate_hz == 50.0
    with pytest.raises(ScenarioError, match=r"\[scanner\] model: unknown model 'lms200'"):
        load_scenario('[scanner]\nmodel = "lms200"\n')


def test_range_limit_per_model() -> None:
    """A wall 15 m away: the LMS1xx (20 m) sees it, the URG-04LX (5.6 m) does not."""
    far = "duration_s = 0.4\n[scanner]\nmodel = \"{}\"\n[world]\nwalls = [[15, -2, 15, 2]]\n"
    for model, seen in (("lms1xx", True), ("urg-04lx", False)):
        sim, frames = scans(far.format(model))
        ahead = np.abs(sim.angles) < math.radians(5)
        r = frames[0].ranges
        assert r is not None
        assert bool(np.all(np.isfinite(r[ahead]))) is seen
        if seen:
            assert np.allclose(r[ahead], 15.0 / np.cos(sim.angles[ahead]), atol=0.05)


# --------------------------------------------------------------------------- sensor effects


def depth_edge_neighbours(clean: np.ndarray, jump: float) -> list[set[int]]:
    """For each beam, its neighbours across a depth edge of the clean scan."""
    out: list[set[int]] = [set() for _ in clean]
    for i in effects.depth_edges(clean, jump):
        out[i].add(int(i) + 1)
        out[int(i) + 1].add(int(i))
    return out


def test_mixed_pixels_lie_strictly_between_the_two_surfaces_on_depth_edges_only() -> None:
    sim, clean = scans(room())
    _, mixed = scans(room(effects_="mixed_pixels = 1.0"))
    n_mixed = 0
    for c, m in zip(clean, mixed, strict=True):
        rc, rm = ranges_of(sim, c), ranges_of(sim, m)
        changed = np.flatnonzero(~np.isclose(rc, rm, atol=1e-3, equal_nan=True))
        across = depth_edge_neighbours(rc, 0.1)
        for i in changed:
            assert across[i], f"beam {i} changed but is on no depth edge"
            assert any(min(rc[i], rc[j]) < rm[i] < max(rc[i], rc[j]) for j in across[i])
        n_mixed += len(changed)
    # the box has two edges against the back wall and the pillars none: at least one beam per edge per scan
    assert n_mixed >= 2 * len(clean)


def test_mixed_pixels_take_the_beam_whose_footprint_holds_the_edge() -> None:
    # near surface at 2 m on beams 0-1, far at 4 m on beams 2-3: the edge between beams 1 and 2
    r = np.array([2.0, 2.0, 4.0, 4.0])
    edges = effects.depth_edges(r, 0.1)
    assert edges.tolist() == [1]
    beam, near, far = effects.straddling_beams(r, edges, np.array([2.0]))  # the boundary ray sees the near one
    assert beam.tolist() == [2] and near.tolist() == [2.0] and far.tolist() == [4.0]
    beam, _, _ = effects.straddling_beams(r, edges, np.array([4.0]))  # ... the far one
    assert beam.tolist() == [1]
    out, mixed = effects.mix_pixels(r, edges, np.array([4.0]), np.zeros((2, 4)), 1.0)
    assert mixed.tolist() == [False, True, False, False] and 2.0 < out[1] < 4.0
    out, mixed = effects.mix_pixels(r, edges, np.array([4.0]), np.ones((2, 4)) * 0.7, 0.5)  # 0.7 ≥ 0.5
    assert not mixed.any() and np.array_equal(out, r)


def test_range_noise_grows_with_range_as_specified() -> None:
    # a wall 1.5 m ahead and one 12 m to the left, seen by a standing LMS1xx
    text = ("duration_s = 8\nseed = 2\n[scanner]\nmodel = \"lms1xx\"\nrange_sigma_m = 0.01\n"
            "[effects]\nrange_sigma_per_m = {}\n[world]\nwalls = [[1.5, -0.5, 1.5, 0.5], [-2, 12, 2, 12]]\n")
    for per_m in (0.0, 0.02):
        sim, frames = scans(text.format(per_m))
        r = np.array([f.ranges for f in frames])
        near, far = np.abs(sim.angles) < math.radians(10), np.abs(sim.angles - math.pi / 2) < math.radians(5)
        std_near = np.nanstd(r[:, near], axis=0).mean()
        std_far = np.nanstd(r[:, far], axis=0).mean()
        mean_near, mean_far = np.nanmean(r[:, near]), np.nanmean(r[:, far])
        assert std_near == pytest.approx(0.01 + per_m * mean_near, rel=0.12)
        assert std_far == pytest.approx(0.01 + per_m * mean_far, rel=0.12)
    assert std_far > 5 * std_near  # with the effect: 0.25 m at 12 m against 0.04 m at 1.5 m
    s = effects.noisy_ranges(np.array([1.0, np.inf]), np.array([1.0, 1.0]), 0.01, 0.02)
    assert s[0] == pytest.approx(1.03) and s[1] == np.inf  # no return stays no return


def test_dropouts_at_the_given_rate() -> None:
    for rate in (0.0, 0.1):
        sim, frames = scans(room(duration=4.0, effects_=f"dropouts = {rate}"))
        none = np.mean([np.isnan(f.ranges).mean() for f in frames if f.ranges is not None])
        assert none == pytest.approx(rate, abs=0.01)  # the closed room returns every beam without it
        hit = np.concatenate([f.beam_hit for f in frames])
        assert np.mean(hit == -1) == pytest.approx(rate, abs=0.01)


def test_glass_returns_nothing_and_hides_what_is_behind_it() -> None:
    glass = "glass = [[2.0, -1.0, 2.0, 1.0]]"  # in front of the box at x = 3
    extra = "[[targets]]\nkind = \"disc\"\nwaypoints = [[4.0, 2.0]]\nspeed_mps = 0\n"  # behind the glass
    sim, clear = scans(room(observer="") + extra)
    _, dark = scans(room(world=glass) + extra)
    through = np.abs(np.arctan(1.0 / 2.0)) > np.abs(sim.angles)  # beams that cross the glass segment
    for c, d in zip(clear, dark, strict=True):
        assert d.ranges is not None and c.ranges is not None
        assert np.all(np.isnan(d.ranges[through])) and np.all(np.isfinite(c.ranges[through]))
        assert np.all(d.beam_hit[through] == -1) and np.all(c.beam_hit[through] >= 0)
        assert np.array_equal(d.ranges[~through], c.ranges[~through], equal_nan=True)
    # glass does not let a target behind it be seen either
    _, with_target = scans(room(world="glass = [[3.2, 0.9, 2.2, 1.9]]") + extra)
    _, without = scans(room() + extra)
    assert (without[0].beam_hit == 1).any() and not (with_target[0].beam_hit == 1).any()


def test_angle_jitter_moves_the_beams_by_the_given_sigma() -> None:
    """On a flat wall at x = d a beam at angle θ reads d / cos(θ + ε): recover ε."""
    text = ("duration_s = 4\nseed = 9\n[scanner]\nmodel = \"lms1xx\"\nrange_sigma_m = 0\n"
            "[effects]\nangle_jitter_deg = {}\n[world]\nwalls = [[3, -10, 3, 10]]\n")
    for sigma in (0.0, 0.5):
        sim, frames = scans(text.format(sigma))
        sel = (np.abs(sim.angles) > math.radians(30)) & (np.abs(sim.angles) < math.radians(60))
        eps = np.concatenate([np.arccos(np.clip(3.0 / f.ranges[sel], -1, 1)) - np.abs(sim.angles[sel])
                              for f in frames if f.ranges is not None])
        assert np.degrees(eps.std()) == pytest.approx(sigma, abs=0.02 + 0.1 * sigma)


def pillar_beams(sim: Simulator, f: SimFrame) -> tuple[float, float]:
    """Centre beam index of the two pillar returns (right pillar, left pillar)."""
    hit = np.flatnonzero(f.beam_hit == 0)
    r = ranges_of(sim, f)
    near = hit[r[hit] < 1.2]  # the pillars at 1 m, everything else farther
    right, left = near[near < len(r) // 2], near[near >= len(r) // 2]
    return float(right.mean()), float(left.mean())


def test_time_skew_measures_each_beam_from_the_pose_at_its_own_time() -> None:
    """An S300 turning on the spot at 45°/s: the first beam is measured 270/360 of a period (60 ms, 2.7°)
    before the last one. A pillar at the scanner's right (early beams) moves by 5.4 beams of 0.5°, one at
    its left (late beams) by nearly nothing; without skew neither moves."""
    text = ("duration_s = 1.2\nseed = 1\n[scanner]\nrange_sigma_m = 0\nfov_deg = 270\n"
            "[effects]\ntime_skew = {}\n"
            "[world]\nboxes = [[0, -1, 0.06, 0.06, 0], [0, 1, 0.06, 0.06, 0]]\n"
            "walls = [[-6, -6, 6, -6], [6, -6, 6, 6], [6, 6, -6, 6], [-6, 6, -6, -6]]\n"
            "[observer]\nwaypoints = [[-2.0, 0.1]]\nmax_turn_dps = 45\n")
    sim, still = scans(text.format("false"))
    _, skewed = scans(text.format("true"))
    k = 4  # turning at full rate, 3.6° per step
    assert skewed[k].true_pose[2] - skewed[k - 1].true_pose[2] == pytest.approx(math.radians(3.6))
    (r0, l0), (r1, l1) = pillar_beams(sim, still[k]), pillar_beams(sim, skewed[k])
    f_right = effects.beam_time_fractions(541, 270.0)[int(round(r0))]
    f_left = effects.beam_time_fractions(541, 270.0)[int(round(l0))]
    assert r1 - r0 == pytest.approx(f_right * 3.6 / 0.5, abs=0.6)  # ≈ 0.62 · 7.2 = 4.5 beams
    assert l1 - l0 == pytest.approx(f_left * 3.6 / 0.5, abs=0.6)  # ≈ 0.12 · 7.2 = 0.9 beams
    assert r1 - r0 > 3.5 and l1 - l0 < 1.5
    # a standing observer: the skew changes nothing
    _, a = scans(room())
    _, b = scans(room(effects_="time_skew = true"))
    assert all(np.array_equal(x.ranges, y.ranges, equal_nan=True) for x, y in zip(a, b, strict=True))


def test_poses_along_a_step_end_where_the_step_ends() -> None:
    start = np.array([1.0, 2.0, 0.3])
    p = effects.skewed_poses(start, np.array([0.0, 0.0, 0.0]), 0.5, 0.2, np.array([1.0, 0.5, 0.0]))
    assert np.allclose(p[0], start)
    end = np.array([1.0 + 0.5 * math.cos(0.4), 2.0 + 0.5 * math.sin(0.4), 0.5])
    assert np.allclose(p[2], end) and p[1, 2] == pytest.approx(0.4)
    f = effects.beam_time_fractions(5, 270.0)
    assert f.tolist() == [0.75, 0.5625, 0.375, 0.1875, 0.0]


# --------------------------------------------------------------------------- odometry


def run_odometry(observer: str, duration: float = 12.0) -> list[SimFrame]:
    text = f"duration_s = {duration}\nseed = 4\n[observer]\nodom_noise = [0, 0]\n{observer}\n"
    return list(Simulator(load_scenario(text), telegrams=False).frames())


def test_odometry_scale_bias() -> None:
    for scale in (1.0, 1.05):
        f = run_odometry(f"waypoints = [[3.0, 0.0]]\nodom_scale = {scale}")[-1]
        assert f.true_pose[0] == pytest.approx(3.0, abs=0.06)
        assert f.odom[0] == pytest.approx(scale * f.true_pose[0], abs=1e-9)


def test_odometry_heading_drift_while_moving() -> None:
    frames = run_odometry("waypoints = [[2.4, 0.0]]\nmax_speed_mps = 0.3\nodom_drift_dps = 1.0")
    moving = sum(1 for a, b in zip(frames, frames[1:], strict=False) if not np.array_equal(a.true_pose, b.true_pose))
    assert moving * 0.08 == pytest.approx(8.0, abs=0.3)  # 2.4 m at 0.3 m/s
    assert math.degrees(frames[-1].odom[2] - frames[-1].true_pose[2]) == pytest.approx(moving * 0.08, abs=1e-6)
    standing = run_odometry("odom_drift_dps = 1.0", duration=2.0)
    assert all(np.array_equal(f.odom, f.true_pose) for f in standing)  # no drift standing still
    assert all(np.allclose(f.odom, f.true_pose) for f in run_odometry("waypoints = [[2.4, 0.0]]"))


def test_odometry_wheel_slip_on_turns() -> None:
    for slip in (0.0, 0.1):
        f = run_odometry(f"waypoints = [[0.0, 2.0]]\nmax_turn_dps = 45\nodom_slip = {slip}", duration=10.0)[-1]
        turned = f.true_pose[2]
        assert turned == pytest.approx(math.pi / 2, abs=0.05)
        assert f.odom[2] == pytest.approx(turned * (1 + slip), abs=1e-9)


def test_late_odometry_arrives_with_a_later_scan() -> None:
    base = "waypoints = [[3.0, 0.0]]\n"
    on_time = run_odometry(base)
    late = run_odometry(base + "odom_latency_s = 0.1")  # 0.1 s at 12.5 Hz: two scans later (0.16 ≥ 0.1 > 0.08)
    assert [len(f.odoms) for f in late[:4]] == [0, 0, 1, 1]
    for k in range(2, len(late)):
        (o,) = late[k].odoms
        assert o.stamp == on_time[k - 2].stamp and np.array_equal(o.pose, on_time[k - 2].odom)
    # the in-process chain sees it as the distributed one would: no odometry at the scan stamp; from the
    # fourth scan on (two Odoms in hand, the newest 0.16 s old) the background extrapolates it
    text = "duration_s = 2\nseed = 4\n[world]\nwalls = [[-2, -3, 9, -3], [-2, 3, 9, 3]]\n[observer]\n"
    for extra, sources in (("", {"odom": 25}), ("odom_latency_s = 0.1", {"icp_only": 3, "extrapolated": 22})):
        src = scenario_source(text + base + extra, robot="r")
        assert [len(f.odom) for f in src.frames[:3]] == ([1, 1, 1] if not extra else [0, 0, 1])
        chain = Chain("r")
        for f in src.frames:
            chain.step(f.scan, f.odom)
        assert dict(chain.background.odom_sources) == sources


def test_odometry_at_another_rate() -> None:
    base = "waypoints = [[3.0, 0.0]]\n"
    on_time = run_odometry(base)
    fast = run_odometry(base + "odom_rate_hz = 25")  # two per scan: half-way through the step, and at it
    assert all(len(f.odoms) == 2 for f in fast[1:]) and len(fast[0].odoms) == 1
    for k in range(1, len(fast)):
        mid, at = fast[k].odoms
        assert at.stamp == pytest.approx(fast[k].stamp) and np.allclose(at.pose, on_time[k].odom)
        assert mid.stamp == pytest.approx(fast[k].stamp - 0.04)
        a, b = on_time[k - 1].odom, on_time[k].odom
        assert np.allclose(mid.pose[:2], 0.5 * (a[:2] + b[:2]), atol=1e-3)
    slow = run_odometry(base + "odom_rate_hz = 5")  # one every 2.5 scans: 0 or 1 per scan
    counts = [len(f.odoms) for f in slow]
    assert set(counts) == {0, 1} and sum(counts) == len([j for j in range(100) if j / 5 <= 11.92 + 1e-9])
    assert [o.index for f in slow for o in f.odoms] == list(range(sum(counts)))
    msgs = scenario_source("duration_s = 1\n[observer]\nodom_rate_hz = 50\n", robot="r").frames[5].odom
    assert [type(m) for m in msgs] == [schema.Odom] * 4 and msgs[-1].stamp == pytest.approx(5 * 0.08)


def test_same_seed_same_scans_with_every_effect() -> None:
    text = room(model="urg-04lx", sigma=0.01, duration=1.0,
                effects_="range_sigma_per_m = 0.01\nmixed_pixels = 0.5\ndropouts = 0.02\nangle_jitter_deg = 0.1\n"
                         "time_skew = true",
                observer="waypoints = [[1.0, 1.0]]\nodom_rate_hz = 20\nodom_latency_s = 0.05")
    a = [f.ranges.tobytes() for f in Simulator(load_scenario(text)).frames() if f.ranges is not None]
    b = [f.ranges.tobytes() for f in Simulator(load_scenario(text)).frames() if f.ranges is not None]
    c = [f.ranges.tobytes() for f in Simulator(load_scenario(text.replace("seed = 5", "seed = 6"))).frames()
         if f.ranges is not None]
    assert a == b and a != c


def test_the_simulator_refuses_a_recording_world() -> None:
    """An augmented scenario's scans are the recording's (services/sim/augment.py); simulating it would scan
    an empty world for the 11.6 days that ``duration_s`` defaults to."""
    need_data("tamu_example2.npz")
    sc = load_scenario("augment_tamu_example2")
    assert sc.world.recording
    with pytest.raises(ScenarioError, match="its world is the recording"):
        Simulator(sc)
