"""artrack ↔ ROS 2 message conversions and their CDR round trips (services/ros2/messages.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import schema
from services.ros2.messages import (
    LASER_SCAN,
    MARKER_ARRAY,
    ODOMETRY,
    POINT_CLOUD2,
    POSE_ARRAY,
    ROS_TYPES,
    TF_MESSAGE,
    Header,
    LaserScan,
    Marker,
    OdometryGate,
    RosMessageError,
    RosTypes,
    category_colours,
    laserscan_to_scan,
    moving_to_pointcloud2,
    odom_to_odometry,
    odometry_to_odom,
    pointcloud2_xy,
    pose_to_tf,
    quaternion_to_yaw,
    scan_to_laserscan,
    stamp_to_time,
    time_to_stamp,
    tracks_to_markers,
    tracks_to_pose_array,
    yaw_to_quaternion,
)

TYPES = RosTypes("jazzy")


def make_scan(seed: int = 1, n: int = 361) -> schema.Scan:
    rng = np.random.default_rng(seed)
    ranges = rng.uniform(0.2, 9.0, n).astype(np.float32)
    ranges[rng.random(n) < 0.2] = np.nan
    return schema.Scan(robot="r1", seq=4, stamp=12.34, ranges=ranges, angle_min=-math.pi / 2,
                       angle_increment=math.pi / (n - 1), range_max=9.6, scan_number=4)


def make_tracks(seed: int = 2, t: int = 5) -> schema.Tracks:
    rng = np.random.default_rng(seed)
    state = rng.normal(size=(t, 5))
    return schema.Tracks(robot="r1", seq=7, stamp=3.25, scan_seq=7, pose=np.zeros(3), ids=np.arange(10, 10 + t,
                         dtype=np.int32), state=state, cov=np.tile(np.eye(5), (t, 1, 1)), mu=np.full((t, 2), 0.5),
                         category=np.array([-1, 0, 1, 2, 11][:t], dtype=np.int32),
                         confirmed=np.array([True, False, True, True, False][:t]))


def roundtrip(msg: object, ros_type: str) -> object:
    data = TYPES.to_cdr(msg)
    assert data[:4] == b"\x00\x01\x00\x00"  # little-endian CDR encapsulation
    return TYPES.from_cdr(data, ros_type)


def test_scan_laserscan_cdr_roundtrip_keeps_every_beam() -> None:
    scan = make_scan()
    ls = roundtrip(scan_to_laserscan(scan, "laser"), LASER_SCAN)
    assert isinstance(ls, LaserScan)
    assert ls.header.frame_id == "laser" and time_to_stamp(ls.header.stamp) == pytest.approx(12.34, abs=1e-9)
    assert np.all(np.isposinf(ls.ranges[np.isnan(scan.ranges)]))  # REP 117: no return is +Inf
    assert ls.angle_max == pytest.approx(math.pi / 2, abs=1e-6)
    back = laserscan_to_scan(ls, robot="r1", seq=4, source="ros2:/scan")
    assert np.array_equal(np.isnan(back.ranges), np.isnan(scan.ranges))
    assert np.array_equal(back.ranges[~np.isnan(back.ranges)], scan.ranges[~np.isnan(scan.ranges)])
    assert back.angle_min == pytest.approx(scan.angle_min, abs=1e-7)
    assert back.angle_increment == pytest.approx(scan.angle_increment, abs=1e-7)
    assert back.range_max == pytest.approx(9.6, abs=1e-6) and back.stamp == pytest.approx(12.34, abs=1e-9)
    schema.decode(schema.encode(back), schema.Scan)  # a valid artrack message


def test_inbound_laserscan_marks_out_of_range_and_non_finite_beams_as_no_return() -> None:
    ls = scan_to_laserscan(make_scan(n=6), "laser")
    ls.range_min, ls.range_max = 0.5, 5.0
    ls.ranges = np.array([0.1, 0.5, 4.0, 5.0, 7.0, np.inf], dtype=np.float32)
    scan = laserscan_to_scan(roundtrip(ls, LASER_SCAN), robot="r", seq=0, source="s")  # type: ignore[arg-type]
    assert np.array_equal(np.isnan(scan.ranges), [True, False, False, False, True, True])


@pytest.mark.parametrize("field,value", [("ranges", np.zeros(0, np.float32)), ("angle_increment", 0.0),
                                         ("angle_min", math.nan), ("range_max", math.inf)])
def test_unusable_laserscans_are_refused(field: str, value: object) -> None:
    ls = scan_to_laserscan(make_scan(n=10), "laser")
    setattr(ls, field, value)
    with pytest.raises(RosMessageError):
        laserscan_to_scan(ls, robot="r", seq=0, source="s")


def test_moving_pointcloud2_cdr_roundtrip() -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-5, 5, (17, 2))
    moving = schema.Moving(robot="r1", seq=1, stamp=2.0, scan_seq=1, ranges=np.ones(4, np.float32),
                           angle_min=0.0, angle_increment=0.1, moving=np.zeros(4, bool), points=pts,
                           beams=np.arange(17, dtype=np.int32), pose=np.zeros(3))
    cloud = roundtrip(moving_to_pointcloud2(moving, "odom"), POINT_CLOUD2)
    assert cloud.width == 17 and cloud.height == 1 and cloud.point_step == 12  # type: ignore[attr-defined]
    assert [f.name for f in cloud.fields] == ["x", "y", "z"]  # type: ignore[attr-defined]
    np.testing.assert_allclose(pointcloud2_xy(cloud), pts, atol=1e-6)  # type: ignore[arg-type]


def test_tracks_markers_cdr_roundtrip_carry_ids_velocities_and_categories() -> None:
    tracks = make_tracks()
    ma = roundtrip(tracks_to_markers(tracks, "odom"), MARKER_ARRAY)
    markers = ma.markers  # type: ignore[attr-defined]
    assert markers[0].action == Marker.DELETEALL
    assert len(markers) == 1 + 3 * 5
    by_ns: dict[str, list[Marker]] = {}
    for m in markers[1:]:
        by_ns.setdefault(m.ns, []).append(m)
    assert sorted(by_ns) == ["artrack/labels", "artrack/tracks", "artrack/velocity"]
    for ns in by_ns:
        assert [m.id for m in by_ns[ns]] == [10, 11, 12, 13, 14]
    x, vx, y, vy = (tracks.state[:, i] for i in range(4))
    for i, m in enumerate(by_ns["artrack/velocity"]):
        assert m.type == Marker.ARROW
        (p0, p1) = m.points
        assert (p0.x, p0.y) == pytest.approx((x[i], y[i]))
        assert (p1.x - p0.x, p1.y - p0.y) == pytest.approx((vx[i], vy[i]))
    labels = [m.text for m in by_ns["artrack/labels"]]
    assert labels[0].startswith("10 cat ?") and labels[1].startswith("11 cat 0") and "(tentative)" in labels[1]
    assert labels[2].startswith(f"12 cat 1 {math.hypot(vx[2], vy[2]):.1f} m/s")
    rgb = category_colours(tracks.category)
    for i, m in enumerate(by_ns["artrack/tracks"]):
        assert (m.pose.position.x, m.pose.position.y) == pytest.approx((x[i], y[i]))
        assert (m.color.r, m.color.g, m.color.b) == pytest.approx(tuple(rgb[i]), abs=1e-6)
        assert m.color.a == pytest.approx(0.9 if tracks.confirmed[i] else 0.3)
    assert not np.allclose(rgb[1], rgb[2]) and np.allclose(rgb[0], [0.6, 0.6, 0.6])


def test_tracks_pose_array_cdr_roundtrip() -> None:
    tracks = make_tracks()
    pa = roundtrip(tracks_to_pose_array(tracks, "odom"), POSE_ARRAY)
    idx = np.flatnonzero(tracks.confirmed)
    assert len(pa.poses) == len(idx) == 3  # type: ignore[attr-defined]
    for k, p in zip(idx, pa.poses, strict=True):  # type: ignore[attr-defined]
        s = tracks.state[k]
        assert (p.position.x, p.position.y) == pytest.approx((s[0], s[2]))
        assert quaternion_to_yaw(p.orientation) == pytest.approx(math.atan2(s[3], s[1]))
    assert len(tracks_to_pose_array(tracks, "odom", confirmed_only=False).poses) == 5


def test_empty_tracks_give_only_the_clearing_marker() -> None:
    tracks = make_tracks(t=0)
    assert len(roundtrip(tracks_to_markers(tracks, "odom"), MARKER_ARRAY).markers) == 1  # type: ignore[attr-defined]
    assert roundtrip(tracks_to_pose_array(tracks, "odom"), POSE_ARRAY).poses == []  # type: ignore[attr-defined]


def test_odometry_cdr_roundtrip_and_laser_mounting() -> None:
    odom = schema.Odom(robot="r1", seq=3, stamp=8.5, x=1.0, y=-2.0, theta=2.5, speed=0.4, turn_rate=-0.1)
    msg = roundtrip(odom_to_odometry(odom, "odom", "base_link"), ODOMETRY)
    back = odometry_to_odom(msg, robot="r1", seq=3)  # type: ignore[arg-type]
    assert (back.x, back.y, back.theta, back.speed, back.turn_rate, back.stamp) == pytest.approx(
        (1.0, -2.0, 2.5, 0.4, -0.1, 8.5))
    # a laser 0.3 m ahead of the base, turned by 90°: the laser pose is base ⊕ mounting
    mounted = odometry_to_odom(msg, robot="r1", seq=3, laser_in_base=(0.3, 0.0, math.pi / 2))  # type: ignore[arg-type]
    assert mounted.x == pytest.approx(1.0 + 0.3 * math.cos(2.5))
    assert mounted.y == pytest.approx(-2.0 + 0.3 * math.sin(2.5))
    assert mounted.theta == pytest.approx(2.5 + math.pi / 2 - 2 * math.pi)


def test_pose_tf_cdr_roundtrip() -> None:
    tf = roundtrip(pose_to_tf(np.array([1.5, -0.5, -2.0]), 4.5, "odom", "laser"), TF_MESSAGE)
    (t,) = tf.transforms  # type: ignore[attr-defined]
    assert (t.header.frame_id, t.child_frame_id, time_to_stamp(t.header.stamp)) == ("odom", "laser", 4.5)
    assert (t.transform.translation.x, t.transform.translation.y, t.transform.translation.z) == (1.5, -0.5, 0.0)
    assert quaternion_to_yaw(t.transform.rotation) == pytest.approx(-2.0)


def test_time_and_quaternion_helpers() -> None:
    for stamp in (0.0, 1.5, 1797273452.123456789, 12.999999999):
        t = stamp_to_time(stamp)
        assert 0 <= t.nanosec < 1_000_000_000 and time_to_stamp(t) == pytest.approx(stamp, abs=1e-6)
    for yaw in np.linspace(-3.1, 3.1, 13):
        assert quaternion_to_yaw(yaw_to_quaternion(float(yaw))) == pytest.approx(yaw)


@pytest.mark.parametrize("ros_type", ROS_TYPES)
@settings(max_examples=150, deadline=None)
@given(data=st.binary(max_size=300))
def test_garbage_cdr_raises_only_ros_message_error(ros_type: str, data: bytes) -> None:
    try:
        TYPES.from_cdr(data, ros_type)
    except RosMessageError:
        pass


@pytest.mark.parametrize("ros_type", ROS_TYPES)
def test_truncated_and_wrong_type_cdr_is_refused(ros_type: str) -> None:
    full = {LASER_SCAN: scan_to_laserscan(make_scan(), "laser"),
            MARKER_ARRAY: tracks_to_markers(make_tracks(), "odom"),
            POSE_ARRAY: tracks_to_pose_array(make_tracks(), "odom"),
            POINT_CLOUD2: moving_to_pointcloud2(schema.Moving(
                robot="r", seq=0, stamp=0.0, scan_seq=0, ranges=np.ones(1, np.float32), angle_min=0.0,
                angle_increment=0.1, moving=np.zeros(1, bool), points=np.ones((3, 2)),
                beams=np.zeros(3, np.int32), pose=np.zeros(3)), "odom"),
            ODOMETRY: odom_to_odometry(schema.Odom(robot="r", seq=0, stamp=0.0, x=0.0, y=0.0, theta=0.0),
                                       "odom", "base_link"),
            TF_MESSAGE: pose_to_tf(np.array([1.0, 2.0, 0.5]), 3.0, "odom", "laser")}[ros_type]
    data = TYPES.to_cdr(full)
    with pytest.raises(RosMessageError):
        TYPES.from_cdr(data[: len(data) // 2], ros_type)
    with pytest.raises(RosMessageError):
        TYPES.from_cdr(b"\x07\x07" + data[2:], ros_type)  # not a CDR encapsulation
    header_only = TYPES.to_cdr(Header(stamp=stamp_to_time(1.0), frame_id="x"))
    with pytest.raises(RosMessageError):
        TYPES.from_cdr(header_only, ros_type)


def _scan_at(stamp: float) -> schema.Scan:
    s = make_scan(n=4)
    s.stamp = stamp
    return s


def test_odometry_gate_holds_scans_until_odometry_at_their_stamp() -> None:
    gate = OdometryGate(wait_s=0.1)
    assert [s.stamp for s in gate.on_scan(_scan_at(1.0), now=0.0)] == [1.0]  # no odometry yet: straight on
    assert gate.on_odom(1.05, now=0.01) == []
    assert [s.stamp for s in gate.on_scan(_scan_at(1.04), now=0.02)] == [1.04]  # odometry already past it
    assert gate.on_scan(_scan_at(1.08), now=0.03) == [] and gate.held == 1
    assert gate.on_scan(_scan_at(1.16), now=0.04) == [] and gate.held == 2
    assert [s.stamp for s in gate.on_odom(1.10, now=0.05)] == [1.08] and gate.held == 1
    assert gate.release(now=0.139) == []
    assert [s.stamp for s in gate.release(now=0.141)] == [1.16]  # waited 0.1 s: let go, counted
    assert gate.timeouts == 1 and gate.held == 0


def test_odometry_gate_keeps_order_and_zero_wait_never_holds() -> None:
    gate = OdometryGate(wait_s=0.1)
    gate.on_odom(0.5, now=0.0)
    assert gate.on_scan(_scan_at(1.0), now=0.0) == []
    # a scan that is ready waits behind the one before it: order on the bus is the order of arrival
    assert gate.on_scan(_scan_at(0.4), now=0.01) == []
    assert [s.stamp for s in gate.on_odom(1.0, now=0.02)] == [1.0, 0.4]
    free = OdometryGate(wait_s=0.0)
    free.on_odom(0.0, now=0.0)
    assert [s.stamp for s in free.on_scan(_scan_at(5.0), now=0.0)] == [5.0] and free.timeouts == 0
