"""`artrack ros2`: a ROS 2 node without ROS — it speaks rmw_zenoh (conventions.py) on the same Zenoh.

Out (always): `…/driver/scan` → sensor_msgs/LaserScan, `…/background/moving` → sensor_msgs/PointCloud2,
`…/tracker/tracks` → visualization_msgs/MarkerArray and geometry_msgs/PoseArray. In (with ``--input``):
sensor_msgs/LaserScan and nav_msgs/Odometry → artrack `Scan` on `…/driver/scan` and `Odom` on `…/base/odom`,
so a ROS 2 robot with any laser driver feeds artrack instead of the S300 driver (run one or the other).

The node and each publisher and subscription declare their `@ros2_lv` liveliness tokens, so `ros2 node
list` / `ros2 topic list -t` see them. A ROS sample of the wrong type or hash, with a missing or short
attachment, or CDR that does not parse, is dropped, counted (`invalid`, and by reason in stats `extra`:
wrong_type, wrong_hash, bad_attachment, bad_cdr, bad_content) and logged (rate limited); our own samples
(same GID, when an out topic is also an in topic) are skipped. An inbound scan newer than the latest
odometry waits for the odometry at its stamp (``--odom-wait-ms``), which goes out first, so that the
background can pair them. With ``--tf``, `world → laser` goes out on /tf from `Moving.pose`.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh
import zenoh.ext

from common import keys, schema
from common.runtime import Service, add_common_arguments, service_from_args
from services.ros2.conventions import (
    Attachment,
    BridgeConfig,
    ConventionError,
    Durability,
    Endpoint,
    EntityKind,
    History,
    Node,
    Qos,
    Reliability,
    Topics,
    dds_type_name,
    split_topic_key,
    topic_selector,
)
from services.ros2.messages import (
    DISTROS,
    LASER_SCAN,
    MARKER_ARRAY,
    ODOMETRY,
    POINT_CLOUD2,
    POSE_ARRAY,
    TF_MESSAGE,
    OdometryGate,
    RosMessageError,
    RosTypes,
    laserscan_to_scan,
    moving_to_pointcloud2,
    odometry_to_odom,
    pose_to_tf,
    scan_to_laserscan,
    tracks_to_markers,
    tracks_to_pose_array,
)

DROP_REASONS = ("wrong_type", "wrong_hash", "bad_attachment", "bad_cdr", "bad_content")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    d, t = BridgeConfig(), Topics()
    g = p.add_argument_group("ROS 2 graph")
    g.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default $ROS_DOMAIN_ID or 0)")
    g.add_argument("--namespace", default=d.namespace, help="node namespace (default /)")
    g.add_argument("--node-name", default=d.node_name, help="ROS node name (default artrack)")
    g.add_argument("--distro", choices=DISTROS, default=d.distro,
                   help="ROS 2 distribution of the peers (humble: no type hashes; default jazzy)")
    o = p.add_argument_group("topics (relative names resolve under --namespace; '' disables one)")
    o.add_argument("--scan-out", default=t.scan_out, help=f"LaserScan of artrack's scan ({t.scan_out})")
    o.add_argument("--moving-out", default=t.moving_out, help=f"PointCloud2 of moving pts ({t.moving_out})")
    o.add_argument("--markers-out", default=t.markers_out, help=f"MarkerArray of tracks ({t.markers_out})")
    o.add_argument("--poses-out", default=t.poses_out, help=f"PoseArray of tracks ({t.poses_out})")
    o.add_argument("--input", action="store_true",
                   help="also feed artrack from ROS 2: LaserScan and Odometry → …/driver/scan, …/base/odom")
    o.add_argument("--scan-in", default=t.scan_in, help=f"LaserScan topic read with --input ({t.scan_in})")
    o.add_argument("--odom-in", default=t.odom_in, help=f"Odometry topic read with --input ({t.odom_in})")
    o.add_argument("--odom-wait-ms", type=float, default=d.odom_wait_s * 1e3,
                   help="hold an inbound scan until odometry at its stamp has arrived, at most this long "
                        f"(default {d.odom_wait_s * 1e3:.0f}; 0: never)")
    o.add_argument("--tf", action="store_true",
                   help="publish world → laser on /tf from artrack's pose (robots without a ROS TF tree)")
    o.add_argument("--tf-topic", default=t.tf_out, help=f"topic of --tf (default {t.tf_out})")
    f = p.add_argument_group("frames")
    f.add_argument("--laser-frame", default=d.laser_frame, help="frame_id of the LaserScan (default laser)")
    f.add_argument("--world-frame", default=d.world_frame,
                   help="frame_id of points, markers and poses: artrack's absolute frame (default odom)")
    f.add_argument("--laser-x", type=float, default=0.0, help="laser x in the base frame (--input odometry)")
    f.add_argument("--laser-y", type=float, default=0.0, help="laser y in the base frame")
    f.add_argument("--laser-yaw-deg", type=float, default=0.0, help="laser heading in the base frame")
    f.add_argument("--all-poses", action="store_true", help="PoseArray of every track, not only confirmed")
    q = p.add_argument_group("QoS (of artrack's publishers and subscriptions)")
    q.add_argument("--reliability", choices=("reliable", "best_effort"), default="reliable")
    q.add_argument("--durability", choices=("volatile", "transient_local"), default="volatile")
    q.add_argument("--history", choices=("keep_last", "keep_all"), default="keep_last")
    q.add_argument("--depth", type=int, default=d.qos.depth, help="history depth (default 10)")


def config_from_args(args: argparse.Namespace) -> BridgeConfig:
    qos = Qos(Reliability[args.reliability.upper()], Durability[args.durability.upper()],
              History[args.history.upper()], args.depth)
    topics = Topics(scan_out=args.scan_out, moving_out=args.moving_out, markers_out=args.markers_out,
                    poses_out=args.poses_out, scan_in=args.scan_in, odom_in=args.odom_in,
                    tf_out=args.tf_topic)
    domain_id = args.domain_id if args.domain_id is not None else int(os.environ.get("ROS_DOMAIN_ID") or 0)
    return BridgeConfig(domain_id=domain_id, namespace=args.namespace, node_name=args.node_name,
                        distro=args.distro, topics=topics, laser_frame=args.laser_frame,
                        world_frame=args.world_frame, qos=qos, inbound=args.input, tf=args.tf,
                        laser_in_base=(args.laser_x, args.laser_y, math.radians(args.laser_yaw_deg)),
                        confirmed_only=not args.all_poses, odom_wait_s=args.odom_wait_ms / 1e3)


@dataclass
class RosPublisher:
    """One rmw_zenoh publisher: CDR payload, 33-byte attachment, sequence numbers from 1."""

    endpoint: Endpoint
    put: Callable[..., None]
    gid: bytes
    seq: int = 0

    def publish(self, cdr: bytes) -> None:
        self.seq += 1
        self.put(cdr, encoding=zenoh.Encoding.APPLICATION_CDR,
                 attachment=Attachment(self.seq, time.time_ns(), self.gid).encode())


@dataclass
class Ros2Bridge:
    """Wires artrack topics to ROS 2 topics on one Service (all handlers in its dispatch thread)."""

    service: Service
    config: BridgeConfig
    types: RosTypes = field(init=False)
    node: Node = field(init=False)
    publishers: dict[str, RosPublisher] = field(default_factory=dict)
    endpoints: list[Endpoint] = field(default_factory=list)
    gate: OdometryGate = field(init=False, default_factory=lambda: OdometryGate(0.0))
    _next_entity: int = 1
    _publish_scan: Callable[[schema.Message], None] = field(init=False)
    _publish_odom: Callable[[schema.Message], None] = field(init=False)

    def __post_init__(self) -> None:
        s, c = self.service, self.config
        self.types = RosTypes(c.distro)
        self.node = Node(c.domain_id, str(s.session.info.zid()), 0, c.node_name, c.namespace)
        s.declare(s.session.liveliness().declare_token(self.node.token()))
        for reason in DROP_REASONS:
            s.counters.extra[reason] = 0
        s.counters.extra.update(ros_in=0, ros_out=0, own_samples=0)
        t = c.topics
        if t.scan_out:
            self._advertise("scan", t.scan_out, LASER_SCAN)
            s.subscribe(s.key(keys.SCAN), schema.Scan, self.on_scan)
        if t.moving_out:
            self._advertise("moving", t.moving_out, POINT_CLOUD2)
        if c.tf and t.tf_out:
            self._advertise("tf", t.tf_out, TF_MESSAGE)
        if "moving" in self.publishers or "tf" in self.publishers:
            s.subscribe(s.key(keys.MOVING), schema.Moving, self.on_moving)
        if t.markers_out:
            self._advertise("markers", t.markers_out, MARKER_ARRAY)
        if t.poses_out:
            self._advertise("poses", t.poses_out, POSE_ARRAY)
        if t.markers_out or t.poses_out:
            s.subscribe(s.key(keys.TRACKS), schema.Tracks, self.on_tracks)
        if c.inbound:
            self._publish_scan, self._publish_odom = s.publisher(keys.SCAN), s.publisher(keys.ODOM)
            self.gate = OdometryGate(c.odom_wait_s if t.odom_in else 0.0)
            s.counters.extra["odom_wait_timeouts"] = 0
            if t.scan_in:
                self._listen(t.scan_in, LASER_SCAN, self.on_ros_scan)
            if t.odom_in:
                self._listen(t.odom_in, ODOMETRY, self.on_ros_odometry)
            s.every(0.01, lambda: self._release(self.gate.release(time.monotonic())))
        s.log.info("ros2 graph", extra={"fields": {"node": self.node.token(),
                                                   "topics": [e.key() for e in self.endpoints]}})

    # ---- declarations

    def _endpoint(self, kind: EntityKind, topic: str, ros_type: str) -> Endpoint:
        ep = Endpoint(self.node, self._next_entity, kind, self.config.fqn(topic), ros_type,
                      self.types.type_hash(ros_type), self.config.qos)
        self._next_entity += 1
        self.service.declare(self.service.session.liveliness().declare_token(ep.token()))
        self.endpoints.append(ep)
        return ep

    def _advertise(self, name: str, topic: str, ros_type: str) -> None:
        ep = self._endpoint(EntityKind.PUBLISHER, topic, ros_type)
        qos, session = self.config.qos, self.service.session
        # rmw_zenoh: reliable + keep-all blocks under congestion, anything else drops.
        block = qos.reliability == Reliability.RELIABLE and qos.history == History.KEEP_ALL
        options: dict[str, Any] = dict(
            congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            reliability=(zenoh.Reliability.RELIABLE if qos.reliability == Reliability.RELIABLE
                         else zenoh.Reliability.BEST_EFFORT))
        if qos.durability == Durability.TRANSIENT_LOCAL:
            # rmw_zenoh: an advanced publisher with a cache of `depth` samples for late joiners (needs
            # `timestamping: {enabled: true}` in the Zenoh configuration, as rmw_zenoh's default has).
            pub: Any = zenoh.ext.declare_advanced_publisher(
                session, ep.key(), cache=zenoh.ext.CacheConfig(max(1, qos.depth)), publisher_detection=True,
                **options)
        else:
            pub = session.declare_publisher(ep.key(), **options)
        self.service.declare(pub)
        self.publishers[name] = RosPublisher(ep, pub.put, ep.gid())

    def _listen(self, topic: str, ros_type: str, handle: Callable[[Any, int], None]) -> None:
        ep = self._endpoint(EntityKind.SUBSCRIPTION, topic, ros_type)
        seq = [0]

        def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread: copy out, hand to the dispatch thread
            key, payload = str(sample.key_expr), sample.payload.to_bytes()
            att = sample.attachment.to_bytes() if sample.attachment is not None else None
            self.service.call_soon(lambda: self._receive(ep, key, payload, att, handle, seq))

        self.service.declare(self.service.session.declare_subscriber(
            topic_selector(self.config.domain_id, ep.fqn), on_sample))

    # ---- in: ROS 2 → artrack

    def _drop(self, reason: str, key: str, error: str) -> None:
        s = self.service
        s.counters.invalid += 1
        s.counters.extra[reason] += 1
        s.rlog.warning(f"ros2_{reason}", "ROS 2 sample dropped", reason=reason, key=key, error=error)

    def _receive(self, ep: Endpoint, key: str, payload: bytes, attachment: bytes | None,
                 handle: Callable[[Any, int], None], seq: list[int]) -> None:
        try:
            type_name, type_hash = split_topic_key(key, self.config.domain_id, ep.fqn)
        except ConventionError as exc:
            return self._drop("wrong_type", key, str(exc))
        if type_name != dds_type_name(ep.ros_type):
            return self._drop("wrong_type", key, f"type {type_name}, expected {dds_type_name(ep.ros_type)}")
        if type_hash != ep.type_hash:
            return self._drop("wrong_hash", key, f"type hash {type_hash}, expected {ep.type_hash}")
        try:
            att = Attachment.decode(attachment)
        except ConventionError as exc:
            return self._drop("bad_attachment", key, str(exc))
        if any(att.gid == p.gid for p in self.publishers.values()):
            self.service.counters.extra["own_samples"] += 1
            return None
        try:
            msg = self.types.from_cdr(payload, ep.ros_type)
        except RosMessageError as exc:
            return self._drop("bad_cdr", key, str(exc))
        try:
            handle(msg, seq[0])
        except (RosMessageError, schema.SchemaError) as exc:
            return self._drop("bad_content", key, str(exc))
        seq[0] += 1
        self.service.counters.frames_in += 1
        self.service.counters.extra["ros_in"] += 1
        return None

    def on_ros_scan(self, msg: Any, seq: int) -> None:
        source = f"ros2:{self.config.fqn(self.config.topics.scan_in)}"
        scan = laserscan_to_scan(msg, robot=self.service.robot, seq=seq, source=source)
        self._release(self.gate.on_scan(scan, time.monotonic()))

    def on_ros_odometry(self, msg: Any, seq: int) -> None:
        odom = odometry_to_odom(msg, robot=self.service.robot, seq=seq,
                                laser_in_base=self.config.laser_in_base)
        self._publish_odom(odom)  # before the scans it releases: the background pairs them by stamp
        self._release(self.gate.on_odom(odom.stamp, time.monotonic()))

    def _release(self, scans: list[schema.Scan]) -> None:
        for scan in scans:
            self._publish_scan(scan)
        self.service.counters.extra["odom_wait_timeouts"] = self.gate.timeouts

    # ---- out: artrack → ROS 2

    def _publish(self, name: str, msg: Any) -> None:
        self.publishers[name].publish(self.types.to_cdr(msg))
        self.service.counters.frames_out += 1
        self.service.counters.extra["ros_out"] += 1

    def on_scan(self, scan: schema.Scan) -> None:
        self._publish("scan", scan_to_laserscan(scan, self.config.laser_frame, self.config.range_min))

    def on_moving(self, moving: schema.Moving) -> None:
        c = self.config
        if "tf" in self.publishers:
            self._publish("tf", pose_to_tf(moving.pose, moving.stamp, c.world_frame, c.laser_frame))
        if "moving" in self.publishers:
            self._publish("moving", moving_to_pointcloud2(moving, c.world_frame))

    def on_tracks(self, tracks: schema.Tracks) -> None:
        if "markers" in self.publishers:
            self._publish("markers", tracks_to_markers(tracks, self.config.world_frame))
        if "poses" in self.publishers:
            self._publish("poses", tracks_to_pose_array(tracks, self.config.world_frame,
                                                        self.config.confirmed_only))


def run(args: argparse.Namespace) -> int:
    try:
        config = config_from_args(args)
    except (ConventionError, ValueError) as exc:
        print(f"artrack ros2: {exc}")
        return 2
    with service_from_args("ros2", args) as service:
        try:
            Ros2Bridge(service, config)
        except zenoh.ZError as exc:  # e.g. transient_local without timestamping in the Zenoh config
            service.log.error("cannot declare the ROS 2 entities", extra={"fields": {"error": str(exc)}})
            print(f"artrack ros2: {exc}")
            return 2
        service.run()
    return 0
