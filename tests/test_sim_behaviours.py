"""Target kinds and behaviours added for the procedural suite: carts, stop-and-go (dwell at waypoints),
groups walking together (followers), an observer that stops at its waypoints; and their scenario keys'
errors. Without the new keys every scenario behaves as before (the bundled ones are byte-identical,
checked in tests/test_sim_simulator.py's digests and by the suite's documentation)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.scenario import ObserverSpec, ScenarioError, TargetSpec, load_scenario
from services.sim.world import Observer, SpeedProfile, Targets, WaypointPath


def positions(targets: Targets, times: np.ndarray) -> np.ndarray:
    """(times, targets, 2) body positions."""
    return np.array([targets.at(float(t))[0].poses[:, :2] for t in times])


def test_a_cart_is_open_at_its_back() -> None:
    t = Targets((TargetSpec(waypoints=((0.0, 0.0), (10.0, 0.0)), kind="cart", speed_mps=0.5, size=(0.9, 0.6)),))
    truth, shapes = t.at(2.0)
    assert truth.kinds == ["cart"] and truth.sizes.tolist() == [[0.9, 0.6]]
    assert len(shapes.segments) == 3 and shapes.segment_owner.tolist() == [1, 1, 1]
    x = truth.poses[0, 0]
    xs = shapes.segments[:, [0, 2]]
    # the front (at x + 0.45) is closed, the back (x − 0.45) has no side across it
    across = np.isclose(xs[:, 0], xs[:, 1])
    assert across.sum() == 1 and xs[across, 0][0] == pytest.approx(x + 0.45)


def test_dwell_stops_the_target_at_its_waypoint_for_the_given_time() -> None:
    path = WaypointPath(((0.0, 0.0), (4.0, 0.0), (4.0, 4.0)), loop=False)
    plain = SpeedProfile(path, 1.0)
    dwell = SpeedProfile(path, 1.0, dwell_s=(0.0, 5.0, 0.0))
    t = np.arange(0.0, 20.0, 0.01)
    s_plain = np.array([plain.arc_at(x) for x in t])
    s_dwell = np.array([dwell.arc_at(x) for x in t])
    at_corner = np.isclose(s_dwell, 4.0, atol=1e-9)
    assert np.sum(at_corner) * 0.01 == pytest.approx(5.0, abs=0.03)  # stands 5 s at the corner
    assert not np.any(np.isclose(s_plain, 4.0, atol=1e-9) & (np.gradient(s_plain, t) < 1e-6))
    assert np.all(np.diff(s_dwell) >= -1e-12)  # never walks back
    v = np.gradient(s_dwell, t)
    assert v.max() <= 1.0 + 1e-6 and np.max(np.abs(np.diff(v))) / 0.01 < 0.8 * 1.5  # slows at 0.8 m/s²
    # at the first waypoint: appears standing, then walks
    first = SpeedProfile(path, 1.0, dwell_s=(3.0, 0.0, 0.0))
    assert first.arc_at(2.9) == 0.0 and first.arc_at(4.0) > 0.0
    # the keys in a scenario file
    sc = load_scenario("[[targets]]\nwaypoints = [[0, 0], [4, 0]]\ndwell_s = [0, 2.5]\nloop = false\n")
    assert sc.targets[0].dwell_s == (0.0, 2.5)


def test_dwell_on_a_loop_waits_at_each_return() -> None:
    path = WaypointPath(((0.0, 0.0), (3.0, 0.0)), loop=True)
    p = SpeedProfile(path, 1.0, dwell_s=(2.0, 0.0))
    t = np.arange(0.0, 40.0, 0.01)
    s = np.array([path.arc(p.arc_at(x)) for x in t])
    home = np.isclose(s, 0.0, atol=1e-9) | np.isclose(s, path.length, atol=1e-9)
    runs = np.flatnonzero(np.diff(home.astype(int)) == 1)  # arrivals at home after the first wait
    assert len(runs) >= 3
    assert home[:199].all() and not home[210]  # appears standing 2 s first


def test_followers_walk_beside_their_leader_and_never_jump() -> None:
    sc = load_scenario("""
[[targets]]
waypoints = [[0, 0], [6, 0], [6, 5]]
speed_mps = 1.2
[[targets]]
follow = 1
[[targets]]
follow = 1
offset = [-0.6, -0.5]
""")
    assert sc.targets[1].follow == 1 and sc.targets[1].offset == (0.0, 0.7)
    assert sc.targets[1].waypoints == sc.targets[0].waypoints and sc.targets[2].speed_mps == 1.2
    t = np.arange(0.0, 40.0, 0.08)
    xy = positions(Targets(sc.targets), t)
    gap1 = np.hypot(*(xy[:, 1] - xy[:, 0]).T)
    gap2 = np.hypot(*(xy[:, 2] - xy[:, 0]).T)
    straight = (xy[:, 0, 0] > 1.0) & (xy[:, 0, 0] < 5.0) & (xy[:, 0, 1] == 0.0)
    assert np.allclose(gap1[straight], 0.7) and np.allclose(gap2[straight], math.hypot(0.6, 0.5))
    assert np.allclose(xy[straight, 1, 1], 0.7)  # on the leader's left
    step = np.hypot(*np.diff(xy, axis=0).transpose(2, 0, 1))
    assert step.max() < 2.5 * 1.2 * 0.08  # no jump, also at the corners and at the U-turns of the loop
    assert gap1.min() > 0.3  # never walks through the leader


@pytest.mark.parametrize("toml, error", [
    ("[[targets]]\nfollow = 1\n", r"targets\[0\]\.follow: target 1 is not an earlier target"),
    ("[[targets]]\nwaypoints = [[0, 0]]\n[[targets]]\nfollow = 1\nspeed_mps = 2\n",
     r"targets\[1\]\.speed_mps: a follower takes"),
    ("[[targets]]\nwaypoints = [[0, 0]]\noffset = [0, 1]\n", r"targets\[0\]\.offset: offset applies to followers"),
    ("[[targets]]\nwaypoints = [[0, 0]]\n[[targets]]\nfollow = 1\n[[targets]]\nfollow = 2\n",
     r"targets\[2\]\.follow: target 2 follows target 1 itself"),
    ("[[targets]]\nwaypoints = [[0, 0], [1, 0]]\ndwell_s = [1]\n", r"targets\[0\]\.dwell_s: has 1 entries for 2"),
    ("[observer]\nwaypoints = [[1, 0]]\ndwell_s = [-1]\n", r"\[observer\] dwell_s\[0\]: dwell time -1 must be"),
    ("[[targets]]\nkind = \"tram\"\nwaypoints = [[0, 0]]\n", r"unknown kind 'tram' \(allowed: person, robot, cart"),
    ("[world]\nglass = [[1, 1, 1, 1]]\n", r"\[world\] glass\[0\]: a segment has zero length"),
    ("[effects]\ndropouts = 1.5\n", r"\[effects\] dropouts: probability 1.5 is above the limit 1"),
    ("[effects]\nfog = 1\n", r"\[effects\]: unknown key 'fog'"),
    ("[observer]\nodom_rate_hz = 0\n", r"\[observer\] odom_rate_hz: rate 0 must be > 0"),
    ("[observer]\nodom_scale = 3\n", r"\[observer\] odom_scale: scale 3 is above the limit 1.5"),
])
def test_bad_new_keys_name_the_field(toml: str, error: str) -> None:
    with pytest.raises(ScenarioError, match=error):
        load_scenario(toml)


def test_the_observer_stands_at_a_waypoint_with_a_dwell() -> None:
    dt = 0.08
    spec = ObserverSpec(waypoints=((1.0, 0.0), (2.0, 0.0)), max_speed_mps=0.5, dwell_s=(3.0, 0.0))
    obs = Observer(spec, dt)
    xs = []
    for _ in range(150):
        obs.step()
        xs.append(float(obs.pose[0]))
    x = np.array(xs)
    standing = np.flatnonzero(np.abs(x - x[np.argmax(x > 0.95)]) < 1e-12)
    assert len(standing) * dt == pytest.approx(3.0 + dt, abs=2 * dt)
    assert x[-1] == pytest.approx(2.0, abs=0.06)
    plain = Observer(ObserverSpec(waypoints=((1.0, 0.0), (2.0, 0.0)), max_speed_mps=0.5), dt)
    for _ in range(40):
        plain.step()
    assert plain.pose[0] > 1.2  # without the dwell it drives straight on
