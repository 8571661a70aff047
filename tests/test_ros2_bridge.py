"""`artrack ros2` as a real process on a real router, against zenoh-ros2-sdk, an independent
implementation of the rmw_zenoh conventions: its subscribers decode what artrack publishes, its
publishers feed artrack, its graph query sees artrack's node and topics; bad samples are dropped and
counted while the bridge keeps working."""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from zenoh_ros2_sdk import ROS2Publisher, ROS2Subscriber, get_topic_info, get_topic_names_and_types
from zenoh_ros2_sdk import message_registry as sdk_registry
from zenoh_ros2_sdk import qos as sdk_qos
from zenoh_ros2_sdk.session import ZenohSession

from common import schema
from common.zconfig import ZenohSettings, open_session
from services.ros2.conventions import Attachment, make_gid, topic_key
from services.ros2.messages import LASER_SCAN, RosTypes, scan_to_laserscan
from tests.conftest import ROOT, Router, artrack_cmd, wait_for

MSG_DIR = ROOT / "services" / "ros2" / "msg"
TYPES = RosTypes("jazzy")
TIMEOUT_S = 15.0


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def rt(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Router]:
    with Router(tmp_path_factory.mktemp("ros2-bridge")) as r:
        yield r


@pytest.fixture(scope="module")
def bus(rt: Router) -> Iterator[zenoh.Session]:
    s = open_session(ZenohSettings(mode="client", connect=[rt.endpoint]))
    try:
        yield s
    finally:
        s.close()


@pytest.fixture(scope="module")
def sdk(rt: Router) -> Iterator[ZenohSession]:
    """zenoh-ros2-sdk's (singleton) session on our router, reading message definitions from our .msg folder."""
    ZenohSession._instance = None
    session = ZenohSession.get_instance("127.0.0.1", rt.port)
    saved = sdk_registry._registry
    sdk_registry._registry = sdk_registry.MessageRegistry(str(MSG_DIR))
    try:
        yield session
    finally:
        session.close()
        sdk_registry._registry = saved


@pytest.fixture
def bridge(rt: Router) -> Iterator[Callable[..., subprocess.Popen[bytes]]]:
    names: list[str] = []

    def start(*args: str) -> subprocess.Popen[bytes]:
        names.append(f"ros2-{len(rt.children)}")
        return rt.start(names[-1], "ros2", *args)

    try:
        yield start
    finally:
        for n in names:
            rt.stop(n)


def graph(rt: Router, domain: int) -> dict[str, list[str]]:
    return dict(get_topic_names_and_types(domain_id=domain, router_port=rt.port, timeout=0.5))


class Collector:
    def __init__(self) -> None:
        self.items: list[Any] = []
        self.lock = threading.Lock()

    def __call__(self, item: Any) -> None:
        with self.lock:
            self.items.append(item)

    def __len__(self) -> int:
        with self.lock:
            return len(self.items)


def artrack_subscriber(bus: zenoh.Session, key: str, cls: type[schema.Message]) -> tuple[Collector, Any]:
    got = Collector()
    sub = bus.declare_subscriber(key, lambda s: got(schema.decode(s.payload.to_bytes(), cls)))
    return got, sub


def stats_subscriber(bus: zenoh.Session, robot: str) -> tuple[Collector, Any]:
    return artrack_subscriber(bus, f"artrack/{robot}/ros2/stats", schema.Stats)


def make_scan(seq: int, n: int = 181) -> schema.Scan:
    rng = np.random.default_rng(seq)
    ranges = rng.uniform(0.5, 8.0, n).astype(np.float32)
    ranges[::7] = np.nan
    return schema.Scan(robot="x", seq=seq, stamp=100.0 + seq * 0.08, ranges=ranges, angle_min=-np.pi / 2,
                       angle_increment=np.pi / (n - 1), range_max=9.6, scan_number=seq)


def make_tracks(seq: int) -> schema.Tracks:
    state = np.array([[1.0, 0.5, 2.0, -0.25, 0.0], [-3.0, 0.0, 1.0, 1.0, 0.1]])
    return schema.Tracks(robot="x", seq=seq, stamp=100.0 + seq * 0.08, scan_seq=seq, pose=np.zeros(3),
                         ids=np.array([7, 9], np.int32), state=state, cov=np.tile(np.eye(5), (2, 1, 1)),
                         mu=np.full((2, 2), 0.5), category=np.array([2, -1], np.int32),
                         confirmed=np.array([True, False]))


# --------------------------------------------------------------------------- graph


def test_sdk_graph_lists_artrack_topics_with_their_types(rt: Router, sdk: ZenohSession, bridge: Any) -> None:
    bridge("--robot", "g1", "--domain-id", "11", "--namespace", "/robot1", "--input")
    want = {"/robot1/artrack/scan": ["sensor_msgs/msg/LaserScan"],
            "/robot1/artrack/moving": ["sensor_msgs/msg/PointCloud2"],
            "/robot1/artrack/tracks": ["visualization_msgs/msg/MarkerArray"],
            "/robot1/artrack/track_poses": ["geometry_msgs/msg/PoseArray"],
            "/robot1/scan": ["sensor_msgs/msg/LaserScan"],
            "/robot1/odom": ["nav_msgs/msg/Odometry"]}

    def complete() -> dict[str, list[str]] | None:
        g = graph(rt, 11)
        return g if all(k in g for k in want) else None

    got = wait_for(complete, TIMEOUT_S, "artrack in the graph")
    assert {k: got[k] for k in want} == want
    assert graph(rt, 12) == {}  # another domain sees nothing
    info = get_topic_info("/robot1/artrack/tracks", domain_id=11, router_port=rt.port, verbose=True)
    assert info is not None and info.publisher_count == 1 and info.subscriber_count == 0
    pub = info.publishers[0]
    assert (pub.node_name, pub.node_namespace) == ("artrack", "/robot1")
    assert pub.type_hash == TYPES.type_hash("visualization_msgs/msg/MarkerArray")
    assert pub.qos == "::,10:,:,:,,"
    scan_in = get_topic_info("/robot1/scan", domain_id=11, router_port=rt.port, verbose=True)
    assert scan_in is not None and scan_in.subscriber_count == 1 and scan_in.publisher_count == 0


# --------------------------------------------------------------------------- out: artrack → ROS 2


def test_sdk_subscribers_decode_artrack_scan_markers_poses_and_points(
        rt: Router, bus: zenoh.Session, sdk: ZenohSession, bridge: Any) -> None:
    bridge("--robot", "o1", "--domain-id", "21", "--reliability", "best_effort", "--depth", "5", "--tf")
    scans, markers, poses, clouds, tfs = Collector(), Collector(), Collector(), Collector(), Collector()
    subs = [ROS2Subscriber("/artrack/scan", LASER_SCAN, scans, domain_id=21, router_port=rt.port),
            ROS2Subscriber("/artrack/tracks", "visualization_msgs/msg/MarkerArray", markers, domain_id=21,
                           router_port=rt.port),
            ROS2Subscriber("/artrack/track_poses", "geometry_msgs/msg/PoseArray", poses, domain_id=21,
                           router_port=rt.port),
            ROS2Subscriber("/artrack/moving", "sensor_msgs/msg/PointCloud2", clouds, domain_id=21,
                           router_port=rt.port),
            ROS2Subscriber("/tf", "tf2_msgs/msg/TFMessage", tfs, domain_id=21, router_port=rt.port)]
    # the SDK computed its own type hashes from the .msg folder; they must equal ours for data to flow
    assert [s.type_hash for s in subs] == [TYPES.type_hash(t) for t in (
        LASER_SCAN, "visualization_msgs/msg/MarkerArray", "geometry_msgs/msg/PoseArray",
        "sensor_msgs/msg/PointCloud2", "tf2_msgs/msg/TFMessage")]
    points = np.array([[1.0, 2.0], [3.0, -4.0], [0.5, 0.25]])
    seq = [0]

    def publish() -> None:
        k = seq[0]
        seq[0] += 1
        bus.put("artrack/o1/driver/scan", schema.encode(make_scan(k)))
        bus.put("artrack/o1/tracker/tracks", schema.encode(make_tracks(k)))
        bus.put("artrack/o1/background/moving", schema.encode(schema.Moving(
            robot="o1", seq=k, stamp=1.0, scan_seq=k, ranges=np.ones(3, np.float32), angle_min=0.0,
            angle_increment=0.1, moving=np.ones(3, bool), points=points, beams=np.arange(3, dtype=np.int32),
            pose=np.array([0.5, -1.0, 0.25]))))

    wait_for(lambda: min(len(scans), len(markers), len(poses), len(clouds), len(tfs)) > 0, TIMEOUT_S,
             "ROS 2 samples", poll=publish, period=0.2)
    ls = scans.items[0]
    src = make_scan(int(round((ls.header.stamp.sec + ls.header.stamp.nanosec * 1e-9 - 100.0) / 0.08)))
    assert ls.header.frame_id == "laser" and len(ls.ranges) == 181
    assert np.array_equal(np.isposinf(ls.ranges), np.isnan(src.ranges))
    assert np.allclose(ls.ranges[~np.isnan(src.ranges)], src.ranges[~np.isnan(src.ranges)])
    assert ls.angle_increment == pytest.approx(np.pi / 180, rel=1e-6)
    ma = markers.items[0].markers
    assert ma[0].action == 3 and len(ma) == 7  # DELETEALL, then cylinder, arrow, label per track
    labels = sorted(m.text for m in ma if m.ns == "artrack/labels")
    assert labels == ["7 cat 2 0.6 m/s", "9 cat ? 1.0 m/s (tentative)"]
    arrow = next(m for m in ma if m.ns == "artrack/velocity" and m.id == 7)
    assert (arrow.points[1].x - arrow.points[0].x, arrow.points[1].y - arrow.points[0].y) == pytest.approx(
        (0.5, -0.25))
    assert all(m.header.frame_id == "odom" for m in ma)
    pa = poses.items[0]
    assert len(pa.poses) == 1 and (pa.poses[0].position.x, pa.poses[0].position.y) == pytest.approx((1.0, 2.0))
    cloud = clouds.items[0]
    xyz = np.frombuffer(np.asarray(cloud.data, np.uint8).tobytes(), "<f4").reshape(-1, 3)
    assert np.allclose(xyz[:, :2], points) and np.all(xyz[:, 2] == 0)
    (tf,) = tfs.items[0].transforms
    assert (tf.header.frame_id, tf.child_frame_id) == ("odom", "laser")
    assert (tf.transform.translation.x, tf.transform.translation.y) == (0.5, -1.0)
    assert tf.transform.rotation.z == pytest.approx(np.sin(0.125))
    for s in subs:
        s.close()


# --------------------------------------------------------------------------- in: ROS 2 → artrack


def _header(sdk: ZenohSession, stamp: float, frame: str) -> Any:
    T = sdk.store.types
    sec = int(stamp)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(
        round((stamp - sec) * 1e9))), frame_id=frame)


def publish_laserscan(sdk: ZenohSession, pub: ROS2Publisher, stamp: float, ranges: np.ndarray,
                      angle_min: float, angle_increment: float, range_max: float = 10.0) -> None:
    pub.publish(header=_header(sdk, stamp, "laser"), angle_min=angle_min,
                angle_max=angle_min + (len(ranges) - 1) * angle_increment, angle_increment=angle_increment,
                time_increment=0.0, scan_time=0.08, range_min=0.05, range_max=range_max,
                ranges=np.asarray(ranges, np.float32), intensities=np.zeros(0, np.float32))


def publish_odometry(sdk: ZenohSession, pub: ROS2Publisher, stamp: float, x: float, y: float, yaw: float,
                     v: float = 0.0, w: float = 0.0) -> None:
    T = sdk.store.types
    vec = T["geometry_msgs/msg/Vector3"]
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                                       orientation=T["geometry_msgs/msg/Quaternion"](
                                           x=0.0, y=0.0, z=float(np.sin(yaw / 2)), w=float(np.cos(yaw / 2))))
    pub.publish(header=_header(sdk, stamp, "odom"), child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=vec(x=v, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=w)),
                    covariance=np.zeros(36)))


def test_sdk_publishers_feed_artrack_scan_and_odom(rt: Router, bus: zenoh.Session, sdk: ZenohSession,
                                                   bridge: Any) -> None:
    bridge("--robot", "i1", "--domain-id", "31", "--input", "--scan-in", "/front/scan",
           "--laser-x", "0.2", "--laser-yaw-deg", "90", "--odom-wait-ms", "20000")
    scans, s_sub = artrack_subscriber(bus, "artrack/i1/driver/scan", schema.Scan)
    odoms, o_sub = artrack_subscriber(bus, "artrack/i1/base/odom", schema.Odom)
    stats, st_sub = stats_subscriber(bus, "i1")
    order = Collector()  # (topic, stamp) in arrival order: one subscriber, as callbacks of two may interleave

    def on_either(sample: zenoh.Sample) -> None:
        topic = str(sample.key_expr).rsplit("/", 1)[-1]
        if topic in ("scan", "odom"):
            cls = schema.Scan if topic == "scan" else schema.Odom
            order((topic, schema.decode(sample.payload.to_bytes(), cls).stamp))

    a_sub = bus.declare_subscriber("artrack/i1/**", on_either)
    scan_pub = ROS2Publisher("/front/scan", LASER_SCAN, domain_id=31, router_port=rt.port)
    odom_pub = ROS2Publisher("/odom", "nav_msgs/msg/Odometry", domain_id=31, router_port=rt.port)
    ranges = np.array([1.0, 2.5, np.inf, 0.01, 12.0, np.nan, 3.0], np.float32)

    def publish() -> None:
        publish_laserscan(sdk, scan_pub, 50.25, ranges, -0.3, 0.1)
        publish_odometry(sdk, odom_pub, 50.25, 1.0, 2.0, 0.5, v=0.3, w=0.05)

    wait_for(lambda: len(scans) and len(odoms), TIMEOUT_S, "artrack Scan and Odom", poll=publish, period=0.2)
    scan: schema.Scan = scans.items[0]
    assert scan.robot == "i1" and scan.source == "ros2:/front/scan" and scan.stamp == pytest.approx(50.25)
    assert np.array_equal(np.isnan(scan.ranges), [False, False, True, True, True, True, False])
    assert scan.ranges[[0, 1, 6]] == pytest.approx([1.0, 2.5, 3.0])
    assert (scan.angle_min, scan.angle_increment, scan.range_max) == pytest.approx((-0.3, 0.1, 10.0))
    odom: schema.Odom = odoms.items[0]
    assert odom.stamp == pytest.approx(50.25) and (odom.speed, odom.turn_rate) == pytest.approx((0.3, 0.05))
    # laser pose = base pose ⊕ (0.2, 0, 90°)
    assert (odom.x, odom.y, odom.theta) == pytest.approx((1.0 + 0.2 * np.cos(0.5), 2.0 + 0.2 * np.sin(0.5),
                                                          0.5 + np.pi / 2))
    # a scan newer than the latest odometry waits for the odometry at its stamp, which goes out first
    publish_laserscan(sdk, scan_pub, 60.0, ranges, -0.3, 0.1)
    time.sleep(0.3)
    assert not any(t == 60.0 for _, t in order.items)
    publish_odometry(sdk, odom_pub, 60.0, 1.0, 2.0, 0.5)
    wait_for(lambda: ("scan", 60.0) in order.items, TIMEOUT_S, "the held scan")  # well before its 20 s timeout
    assert order.items.index(("odom", 60.0)) < order.items.index(("scan", 60.0))
    extra = wait_for(lambda: len(stats) and stats.items[-1].extra, TIMEOUT_S, "stats")
    assert extra["odom_wait_timeouts"] == 0  # released by the odometry, not by the wait running out
    for e in (scan_pub, odom_pub, s_sub, o_sub, a_sub, st_sub):
        e.close() if hasattr(e, "close") else e.undeclare()


# --------------------------------------------------------------------------- bad input


def test_bad_samples_are_dropped_counted_and_the_bridge_keeps_working(
        rt: Router, bus: zenoh.Session, bridge: Any) -> None:
    proc = bridge("--robot", "b1", "--domain-id", "41", "--input", "--scan-out", "")
    scans, s_sub = artrack_subscriber(bus, "artrack/b1/driver/scan", schema.Scan)
    stats, st_sub = stats_subscriber(bus, "b1")
    h = TYPES.type_hash(LASER_SCAN)
    key = topic_key(41, "/scan", LASER_SCAN, h)
    gid = make_gid("test publisher")
    seq = [0]

    def attachment() -> bytes:
        seq[0] += 1
        return Attachment(seq[0], time.time_ns(), gid).encode()

    def good(stamp: float) -> bytes:
        scan = make_scan(1, n=11)
        scan.stamp = stamp
        return TYPES.to_cdr(scan_to_laserscan(scan, "laser"))

    wait_for(lambda: len(scans), TIMEOUT_S, "first good scan",
             poll=lambda: bus.put(key, good(1.0), attachment=attachment()))
    empty = scan_to_laserscan(make_scan(1, n=11), "laser")
    empty.ranges = np.zeros(0, np.float32)
    bad = [
        (topic_key(41, "/scan", LASER_SCAN, "RIHS01_" + "0" * 64), good(2.0), attachment()),       # wrong hash
        (topic_key(41, "/scan", LASER_SCAN, "TypeHashNotSupported"), good(2.0), attachment()),     # humble peer
        (topic_key(41, "/scan", "std_msgs/msg/String", h), good(2.0), attachment()),               # wrong type
        (key, good(2.0), None),                                                                    # no attachment
        (key, good(2.0), attachment()[:20]),                                                       # short
        (key, b"\x00\x01\x00\x00" + bytes(range(40)), attachment()),                               # garbage CDR
        (key, b"\xff" * 3, attachment()),                                                          # not CDR
        (key, TYPES.to_cdr(empty), attachment()),                                                  # no beams
    ]
    for k, payload, att in bad:
        if att is None:
            bus.put(k, payload)
        else:
            bus.put(k, payload, attachment=att)
    bus.put(key, good(3.0), attachment=attachment())
    wait_for(lambda: any(s.stamp == pytest.approx(3.0) for s in scans.items), TIMEOUT_S,
             "the good scan after the bad ones")
    assert proc.poll() is None
    stamps = [s.stamp for s in scans.items]
    assert [t for t in stamps if t != pytest.approx(1.0)] == [pytest.approx(3.0)]  # no bad one reached the bus
    total = len(stamps)

    def counted() -> dict[str, Any] | None:
        last = stats.items[-1] if len(stats) else None
        return last.extra if last is not None and last.extra.get("ros_in", 0) >= total else None

    extra = wait_for(counted, TIMEOUT_S, "stats after the good scan")
    assert {k: extra[k] for k in ("wrong_hash", "wrong_type", "bad_attachment", "bad_cdr", "bad_content")} == {
        "wrong_hash": 2, "wrong_type": 1, "bad_attachment": 2, "bad_cdr": 2, "bad_content": 1}
    assert stats.items[-1].invalid == 8
    s_sub.undeclare()
    st_sub.undeclare()


def test_own_samples_are_not_fed_back_when_an_out_topic_is_also_an_in_topic(
        rt: Router, bus: zenoh.Session, bridge: Any) -> None:
    bridge("--robot", "l1", "--domain-id", "51", "--input", "--scan-out", "scan", "--scan-in", "scan")
    scans, s_sub = artrack_subscriber(bus, "artrack/l1/driver/scan", schema.Scan)
    stats, st_sub = stats_subscriber(bus, "l1")
    wait_for(lambda: len(stats) and stats.items[-1].extra.get("own_samples", 0) >= 3, TIMEOUT_S,
             "own samples skipped",
             poll=lambda: bus.put("artrack/l1/driver/scan", schema.encode(make_scan(5))), period=0.2)
    time.sleep(0.3)
    assert all(s.source == "" for s in scans.items)  # only our own puts, never an echo from ROS
    s_sub.undeclare()
    st_sub.undeclare()


def test_transient_local_markers_reach_a_late_joining_subscriber(
        rt: Router, bus: zenoh.Session, sdk: ZenohSession, bridge: Any, tmp_path: Path) -> None:
    conf = tmp_path / "zenoh.json5"
    conf.write_text('{ mode: "client", timestamping: { enabled: true } }')  # as rmw_zenoh's default config
    # one-chunk topic: the SDK's late-publisher discovery does not mangle nested topic names
    bridge("--robot", "t1", "--domain-id", "71", "--zenoh-config", str(conf), "--durability", "transient_local",
           "--depth", "3", "--markers-out", "tracks")
    wait_for(lambda: "/tracks" in graph(rt, 71), TIMEOUT_S, "the transient_local publisher")
    for k in range(5):
        bus.put("artrack/t1/tracker/tracks", schema.encode(make_tracks(k)))
    time.sleep(0.5)  # let the bridge publish them all before anyone subscribes
    late = Collector()
    sub = ROS2Subscriber("/tracks", "visualization_msgs/msg/MarkerArray", late, domain_id=71, router_port=rt.port,
                         qos=sdk_qos.QosProfile(durability=sdk_qos.QosDurability.TRANSIENT_LOCAL, history_depth=3))

    def last_stamp() -> tuple[int, int] | None:  # the cached samples arrive one by one
        st = late.items[-1].markers[1].header.stamp if len(late) else None
        return (st.sec, st.nanosec) if st is not None else None

    # the last one published (k = 4) reaches the late subscriber
    wait_for(lambda: last_stamp() == (100, 320_000_000), TIMEOUT_S, "the last cached MarkerArray")
    info = get_topic_info("/tracks", domain_id=71, router_port=rt.port, verbose=True)
    assert info is not None and info.publishers[0].qos == ":1:,3:,:,:,,"
    sub.close()


def test_transient_local_without_timestamping_exits_with_2(rt: Router) -> None:
    r = subprocess.run(artrack_cmd("ros2", "--robot", "c2", "--durability", "transient_local"), cwd=ROOT,
                       env=rt.env(), capture_output=True, timeout=30)
    assert r.returncode == 2 and b"timestamping" in r.stdout


def test_bad_configuration_exits_with_2(rt: Router) -> None:
    r = subprocess.run(artrack_cmd("ros2", "--robot", "c1", "--scan-in", "bad topic", "--input"), cwd=ROOT,
                       env=rt.env(), capture_output=True, timeout=30)
    assert r.returncode == 2 and b"bad topic" in r.stdout


def test_msg_folder_is_complete_for_offline_use() -> None:
    names = sorted(str(p.relative_to(MSG_DIR)) for p in Path(MSG_DIR).rglob("*.msg"))
    assert "visualization_msgs/msg/Marker.msg" in names and "nav_msgs/msg/Odometry.msg" in names
    assert len(names) == 24
