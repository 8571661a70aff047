"""World objects and motion: waypoint following, appearance, the walking gait, the observer's limits and
the odometry drift."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from services.sim.scenario import ObserverSpec, TargetSpec, load_scenario
from services.sim.simulator import SimFrame, Simulator
from services.sim.world import (
    STRIDE_M,
    SWING_AMPLITUDE_M,
    Observer,
    Odometry,
    Targets,
    WaypointPath,
    static_shapes,
)


def test_waypoint_path_loops_back_and_forth_or_stops() -> None:
    loop = WaypointPath(((0.0, 0.0), (4.0, 0.0)), loop=True)
    assert loop.length == 8.0
    assert loop.at(1.0) == pytest.approx((1.0, 0.0, 0.0))
    assert loop.at(5.0) == pytest.approx((3.0, 0.0, math.pi))  # on the way back
    assert loop.at(9.5) == pytest.approx((1.5, 0.0, 0.0))  # second lap
    stop = WaypointPath(((0.0, 0.0), (3.0, 4.0), (3.0, 6.0)), loop=False)
    assert stop.length == 7.0
    assert stop.at(2.5)[:2] == pytest.approx((1.5, 2.0))
    assert stop.at(6.0) == pytest.approx((3.0, 5.0, math.pi / 2))
    assert stop.at(100.0) == pytest.approx((3.0, 6.0, math.pi / 2))  # stays at the end
    still = WaypointPath(((2.0, 1.0),), loop=True)
    assert still.at(3.0) == (2.0, 1.0, 0.0)


def test_targets_appear_at_start_and_move_at_their_speed() -> None:
    targets = Targets((
        TargetSpec(waypoints=((0.0, 0.0), (10.0, 0.0)), kind="robot", speed_mps=0.5, size=(0.6, 0.4)),
        TargetSpec(waypoints=((0.0, 2.0), (0.0, 8.0)), kind="disc", speed_mps=2.0, start_s=3.0, radius=0.25,
                   size=(0.5, 0.5)),
        TargetSpec(waypoints=((5.0, 5.0), (5.0, 9.0)), kind="person", speed_mps=1.0, start_s=1.0, loop=False),
    ))
    truth, shapes = targets.at(2.0)
    assert truth.ids.tolist() == [1, 3] and truth.kinds == ["robot", "person"]
    assert truth.poses == pytest.approx(np.array([[1.0, 0.0, 0.0], [5.0, 6.0, math.pi / 2]]))
    assert truth.sizes.tolist() == [[0.6, 0.4], [0.06, 0.2]]
    assert shapes.segments.shape == (4, 4) and set(shapes.segment_owner.tolist()) == {1}
    assert shapes.circles.shape == (2, 3) and shapes.circle_owner.tolist() == [3, 3]
    truth, shapes = targets.at(4.0)
    assert truth.ids.tolist() == [1, 2, 3]
    assert truth.poses[1] == pytest.approx([0.0, 4.0, math.pi / 2]) and truth.sizes[1].tolist() == [0.5, 0.5]
    assert shapes.circles[0].tolist() == [0.0, 4.0, 0.25]
    truth, _ = targets.at(60.0)
    assert truth.poses[2] == pytest.approx([5.0, 9.0, math.pi / 2])  # the person stopped at the end
    # robot corners: 0.6 long along x, 0.4 wide
    _, shapes = targets.at(0.0)
    xs, ys = shapes.segments[:, [0, 2]], shapes.segments[:, [1, 3]]
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == pytest.approx((-0.3, 0.3, -0.2, 0.2))


def legs_over_time(t: np.ndarray, spec: TargetSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    targets = Targets((spec,))
    left, right, body = [], [], []
    for ti in t:
        truth, shapes = targets.at(float(ti))
        left.append(shapes.circles[0, :2])
        right.append(shapes.circles[1, :2])
        body.append(truth.poses[0])
    return np.array(left), np.array(right), np.array(body)


def test_gait_alternates_the_legs() -> None:
    dt = 0.01
    t = np.arange(0.0, 6.0, dt)
    spec = TargetSpec(waypoints=((0.0, 0.0), (50.0, 0.0)), speed_mps=1.0, size=(0.06, 0.2))
    left, right, body = legs_over_time(t, spec)
    fwd_left, fwd_right = left[:, 0] - body[:, 0], right[:, 0] - body[:, 0]
    # legs swing in anti-phase along the walking direction, at a constant 0.2 m across it
    assert np.allclose(fwd_left, -fwd_right)
    assert np.allclose(left[:, 1] - right[:, 1], 0.2)
    assert np.abs(fwd_left).max() == pytest.approx(SWING_AMPLITUDE_M, rel=1e-3)
    # the leading leg alternates: once per step, two steps per stride of STRIDE_M
    lead = np.sign(fwd_left - fwd_right)
    changes = np.count_nonzero(np.diff(lead[lead != 0]) != 0)
    assert changes == pytest.approx(2 * 6.0 / STRIDE_M, abs=1)
    # stance and swing: each leg comes to rest in the world while the other moves at about twice the speed
    v_left = np.abs(np.diff(left[:, 0])) / dt
    v_right = np.abs(np.diff(right[:, 0])) / dt
    assert v_left.min() < 0.02 and v_right.min() < 0.02
    assert v_left.max() > 1.95 and v_right.max() > 1.95
    assert np.all(np.minimum(v_left, v_right) <= 1.0 + 1e-9)  # never both swinging fast
    assert np.allclose(0.5 * (v_left + v_right), 1.0)  # the body moves at the walking speed
    # when the left leg is at rest, the right one is at full swing
    i = int(np.argmin(v_left))
    assert v_right[i] > 1.9


def test_standing_person_does_not_swing() -> None:
    spec = TargetSpec(waypoints=((1.0, 1.0), (5.0, 1.0)), speed_mps=0.0)
    left, right, _ = legs_over_time(np.arange(0.0, 3.0, 0.1), spec)
    assert np.ptp(left, axis=0).max() == 0.0 and np.ptp(right, axis=0).max() == 0.0


def observer_run(spec: ObserverSpec, dt: float, steps: int) -> tuple[np.ndarray, Observer]:
    obs = Observer(spec, dt)
    poses = [obs.pose.copy()]
    for _ in range(steps):
        obs.step()
        poses.append(obs.pose.copy())
    return np.array(poses), obs


def test_observer_respects_its_limits_and_reaches_its_waypoints() -> None:
    dt = 0.08
    spec = ObserverSpec(start=(0.0, 0.0, 90.0), waypoints=((3.0, 0.0), (3.0, 2.0), (0.5, 2.5), (1.0, -1.0)),
                        max_speed_mps=0.3, max_turn_dps=10.0)
    poses, obs = observer_run(spec, dt, 4000)
    speed = np.hypot(*np.diff(poses[:, :2], axis=0).T) / dt
    turn = np.abs((np.diff(poses[:, 2]) + np.pi) % (2 * np.pi) - np.pi) / dt
    assert speed.max() <= 0.3 + 1e-9 and speed.max() > 0.29
    assert turn.max() <= math.radians(10.0) + 1e-9 and turn.max() > math.radians(9.9)
    assert obs.done and np.hypot(*(poses[-1, :2] - (1.0, -1.0))) < 0.05
    # every waypoint was passed close by
    for wx, wy in spec.waypoints:
        assert np.hypot(poses[:, 0] - wx, poses[:, 1] - wy).min() < 0.3
    assert np.all(speed[-10:] == 0.0)  # stopped at the end


@functools.cache
def paper_frames() -> list[SimFrame]:
    return list(Simulator(load_scenario("paper"), telegrams=False).frames())


def test_observer_limits_hold_in_the_paper_scenario() -> None:
    poses = np.array([f.true_pose for f in paper_frames()])
    dt = 1.0 / 12.5
    speed = np.hypot(*np.diff(poses[:, :2], axis=0).T) / dt
    turn = np.abs((np.diff(poses[:, 2]) + np.pi) % (2 * np.pi) - np.pi) / dt
    assert speed.max() <= 0.3 + 1e-9 and turn.max() <= math.radians(10.0) + 1e-9
    assert np.hypot(*(poses[-1, :2] - poses[0, :2])) > 3.0  # it did drive


def test_odometry_without_noise_is_the_true_pose() -> None:
    sc = load_scenario("duration_s = 20\n[observer]\nwaypoints = [[2, 0], [2, 2]]\nodom_noise = [0, 0]\n")
    frames = list(Simulator(sc, telegrams=False).frames())
    assert all(np.array_equal(f.odom, f.true_pose) for f in frames)
    assert frames[-1].true_pose[1] > 0.5


def test_odometry_noise_is_fractional() -> None:
    rng = np.random.default_rng(11)
    odo = Odometry(np.zeros(3), (0.02, 0.01), rng)
    d, dth = 0.024, 0.0
    samples = np.array([odo.update(d, dth) for _ in range(4000)])
    assert samples[:, 0].std() == pytest.approx(0.02 * d, rel=0.06)
    assert samples[:, 1].std() == pytest.approx(0.01 * d, rel=0.06)  # heading drifts on straight runs
    turning = np.array([odo.update(0.0, 0.01) for _ in range(4000)])
    assert turning[:, 0].std() == 0.0 and turning[:, 1].std() == pytest.approx(0.01 * 0.01, rel=0.06)


def test_odometry_drifts_away_from_the_truth() -> None:
    frames = paper_frames()
    err = [np.hypot(*(f.odom[:2] - f.true_pose[:2])) for f in frames]
    assert err[0] == 0.0 and 0.001 < err[-1] < 0.5


def test_static_shapes_of_walls_and_boxes() -> None:
    sc = load_scenario("[world]\nwalls = [[0, 0, 1, 0]]\nboxes = [[2, 3, 2, 1, 90]]\n")
    s = static_shapes(sc.world)
    assert s.segments.shape == (5, 4) and np.all(s.segment_owner == 0)
    box = s.segments[1:]
    xs, ys = box[:, [0, 2]], box[:, [1, 3]]
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == pytest.approx((1.5, 2.5, 2.0, 4.0))  # w turned to y


def test_targets_slow_down_for_u_turns_and_corners() -> None:
    """No instant reversals: at a U-turn the speed comes to rest with bounded deceleration; a 90° corner
    is taken at half speed; a non-looping path ends at rest."""
    from services.sim.world import TURN_ACCEL_MPS2, SpeedProfile

    dt = 0.01
    t = np.arange(0.0, 30.0, dt)
    back_forth = SpeedProfile(WaypointPath(((0.0, 0.0), (5.0, 0.0)), loop=True), 1.0)
    s = np.array([back_forth.arc_at(ti) for ti in t])
    v = np.diff(s) / dt
    a = np.diff(v) / dt
    assert v.max() == pytest.approx(1.0) and v.min() >= 0.0
    assert np.abs(a).max() <= TURN_ACCEL_MPS2 + 1e-6
    near_turn = np.abs(s[:-1] - 5.0) < 0.01  # at the far waypoint
    assert near_turn.any() and v[near_turn].max() < 0.15
    assert back_forth.arc_at(2.0) == pytest.approx(2.0)  # appears moving at full speed
    corner = SpeedProfile(WaypointPath(((0.0, 0.0), (4.0, 0.0), (4.0, 4.0)), loop=False), 1.0)
    at_corner = t[np.argmin(np.abs(np.array([corner.arc_at(ti) for ti in t]) - 4.0))]
    assert corner.speed_at(float(at_corner)) == pytest.approx(0.5, abs=0.02)  # 90° at half speed
    assert corner.arc_at(100.0) == 8.0 and corner.speed_at(100.0) == 0.0
