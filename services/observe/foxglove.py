"""`artrack foxglove [--port 8765]`: the robot's view live in Foxglove, through the foxglove-sdk WebSocket server.

Subscribes over Zenoh and publishes on these Foxglove channels (open Foxglove, "Open connection",
``ws://HOST:8765``):

| channel | Foxglove schema | from |
|---|---|---|
| ``/scan`` | foxglove.LaserScan, frame ``laser`` | ``…/driver/scan`` |
| ``/tf`` | foxglove.FrameTransform ``world`` → ``laser`` | robot pose of ``…/background/moving`` |
| ``/moving`` | foxglove.PointCloud (x, y, z), frame ``world`` | moving points of ``…/background/moving`` |
| ``/clusters/points`` | foxglove.PointCloud (x, y, z, cluster, category) | ``…/classifier/clusters`` |
| ``/clusters`` | foxglove.SceneUpdate: a sphere and label per centre of gravity | ``…/classifier/clusters`` |
| ``/tracks`` | foxglove.SceneUpdate: sphere, velocity arrow, text (id, category, speed) | ``…/tracker/tracks`` |
| ``/truth`` | foxglove.SceneUpdate: true targets (simulator) | ``…/sim/truth`` |
| ``/stats`` | JSON: the stats of every service | ``…/<node>/stats`` |

Scan, moving points, clusters and tracks are drawn in the absolute frame ``world`` of the background
stage (eq. 5), the scan in ``laser`` placed by ``/tf``. One bridge shows one robot (``--robot``,
default: any robot, fine while only one is on the bus).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import threading
import time
from typing import Any

import numpy as np
import zenoh
from foxglove import Channel, start_server
from foxglove.channels import FrameTransformChannel, LaserScanChannel, PointCloudChannel, SceneUpdateChannel
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    Duration,
    FrameTransform,
    LaserScan,
    PackedElementField,
    PackedElementFieldNumericType,
    PointCloud,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from common import keys, schema
from common.runtime import RateLimitedLog, add_common_arguments, settings_from_args, setup_logging
from common.zconfig import open_session

WORLD, LASER = "world", "laser"
TOPICS = ("/scan", "/tf", "/moving", "/clusters/points", "/clusters", "/tracks", "/truth", "/stats")
#: Category colours (tab10); -1 (no category) is grey.
PALETTE = np.array([[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
                    [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]]) / 255.0


def stamp_of(msg: schema.Message) -> Timestamp:
    """The message stamp when it is a wall-clock time; simulated stamps (seconds since the start of the
    run) are replaced by now, so a live view lines up with Foxglove's clock."""
    return Timestamp.from_epoch_secs(msg.stamp if msg.stamp > 1e9 else time.time())


def color(category: int, alpha: float = 1.0) -> Color:
    r, g, b = PALETTE[category % len(PALETTE)] if category >= 0 else (0.6, 0.6, 0.6)
    return Color(r=float(r), g=float(g), b=float(b), a=alpha)


def yaw_quaternion(theta: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2.0), w=math.cos(theta / 2.0))


def pose_at(x: float, y: float, theta: float = 0.0, z: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=float(x), y=float(y), z=z), orientation=yaw_quaternion(float(theta)))


def laser_scan(msg: schema.Scan) -> LaserScan:
    n = len(msg.ranges)
    ranges = np.where(np.isfinite(msg.ranges), msg.ranges, np.inf).astype(float)
    return LaserScan(timestamp=stamp_of(msg), frame_id=LASER, pose=pose_at(0.0, 0.0),
                     start_angle=float(msg.angle_min),
                     end_angle=float(msg.angle_min + (n - 1) * msg.angle_increment), ranges=ranges.tolist())


def laser_transform(msg: schema.Moving | schema.Tracks) -> FrameTransform:
    x, y, theta = (float(v) for v in msg.pose)
    return FrameTransform(timestamp=stamp_of(msg), parent_frame_id=WORLD, child_frame_id=LASER,
                          translation=Vector3(x=x, y=y, z=0.0), rotation=yaw_quaternion(theta))


_F32 = PackedElementFieldNumericType.Float32


def point_cloud(msg: schema.Message, points: np.ndarray, extra: dict[str, np.ndarray] | None = None) -> PointCloud:
    """Points (m, 2) in the world frame as x, y, z=0 plus optional per-point float fields."""
    extra = extra or {}
    cols = [points[:, 0], points[:, 1], np.zeros(len(points)), *extra.values()]
    data = np.stack(cols, axis=1).astype("<f4") if len(points) else np.zeros((0, len(cols)), "<f4")
    names = ["x", "y", "z", *extra]
    fields = [PackedElementField(name=nm, offset=4 * i, type=_F32) for i, nm in enumerate(names)]
    return PointCloud(timestamp=stamp_of(msg), frame_id=WORLD, pose=pose_at(0.0, 0.0), point_stride=4 * len(names),
                      fields=fields, data=data.tobytes())


def cluster_points(msg: schema.Clusters) -> PointCloud:
    sizes = np.diff(msg.offsets) if len(msg.offsets) > 1 else np.zeros(0, int)
    index = np.repeat(np.arange(len(sizes)), sizes).astype(float)
    category = np.repeat(msg.category, sizes).astype(float)
    return point_cloud(msg, msg.points[: len(index)], {"cluster": index, "category": category})


def _all_deleted(ts: Timestamp) -> SceneEntityDeletion:
    return SceneEntityDeletion(timestamp=ts, type=SceneEntityDeletionType.All)


def cluster_scene(msg: schema.Clusters) -> SceneUpdate:
    ts = stamp_of(msg)
    entities = []
    for i, ((x, y), cat, dom) in enumerate(zip(msg.cog, msg.category, msg.dominant, strict=True)):
        entities.append(SceneEntity(
            timestamp=ts, frame_id=WORLD, id=f"cluster-{i}", lifetime=Duration(sec=1, nsec=0),
            spheres=[SpherePrimitive(pose=pose_at(x, y), size=Vector3(x=0.15, y=0.15, z=0.15),
                                     color=color(int(cat), 0.8))],
            texts=[TextPrimitive(pose=pose_at(x, y, z=0.3), billboard=True, font_size=12.0, scale_invariant=True,
                                 color=color(int(cat)), text=f"cat {int(cat)}{' *' if dom else ''}")]))
    return SceneUpdate(deletions=[_all_deleted(ts)], entities=entities)


def track_scene(msg: schema.Tracks) -> SceneUpdate:
    """One entity per track: a sphere (solid when confirmed), an arrow along the velocity whose length is
    the speed in m/s, and a label with id, category and speed. State is [x, vx, y, vy, ω]."""
    ts = stamp_of(msg)
    s = np.asarray(msg.state, float)
    entities = []
    for i, tid in enumerate(msg.ids):
        x, vx, y, vy = s[i, 0], s[i, 1], s[i, 2], s[i, 3]
        speed, heading = float(math.hypot(vx, vy)), float(math.atan2(vy, vx))
        cat, ok = int(msg.category[i]), bool(msg.confirmed[i])
        arrows = [ArrowPrimitive(pose=pose_at(x, y, heading, z=0.05), shaft_length=max(speed, 1e-3),
                                 shaft_diameter=0.04, head_length=0.15, head_diameter=0.12,
                                 color=color(cat))] if speed > 0.05 else []
        entities.append(SceneEntity(
            timestamp=ts, frame_id=WORLD, id=f"track-{int(tid)}", lifetime=Duration(sec=1, nsec=0),
            metadata=[], arrows=arrows,
            spheres=[SpherePrimitive(pose=pose_at(x, y), size=Vector3(x=0.4, y=0.4, z=0.05),
                                     color=color(cat, 0.7 if ok else 0.25))],
            texts=[TextPrimitive(pose=pose_at(x, y, z=0.5), billboard=True, font_size=14.0, scale_invariant=True,
                                 color=color(cat), text=f"#{int(tid)} cat {cat} {speed:.2f} m/s"
                                 + ("" if ok else " (tentative)"))]))
    return SceneUpdate(deletions=[_all_deleted(ts)], entities=entities)


def truth_scene(msg: schema.Truth) -> SceneUpdate:
    ts = stamp_of(msg)
    entities = [SceneEntity(
        timestamp=ts, frame_id=WORLD, id=f"truth-{int(tid)}", lifetime=Duration(sec=1, nsec=0),
        spheres=[SpherePrimitive(pose=pose_at(p[0], p[1], p[2]),
                                 size=Vector3(x=max(float(sz[0]), 0.1), y=max(float(sz[1]), 0.1), z=0.02),
                                 color=Color(r=1.0, g=1.0, b=1.0, a=0.35))],
        texts=[TextPrimitive(pose=pose_at(p[0], p[1], z=0.8), billboard=True, font_size=11.0,
                             scale_invariant=True, color=Color(r=1.0, g=1.0, b=1.0, a=0.8),
                             text=f"true {kind} {int(tid)}")])
        for tid, kind, p, sz in zip(msg.ids, msg.kinds, msg.poses, msg.sizes, strict=True)]
    return SceneUpdate(deletions=[_all_deleted(ts)], entities=entities)


class Bridge:
    """Zenoh samples in, Foxglove channel messages out. Zenoh callbacks decode and log directly (the
    foxglove channels are thread-safe); a bad message is counted and dropped."""

    def __init__(self, session: zenoh.Session, fleet: str, robot: str, log: RateLimitedLog) -> None:
        self.log = log
        self.scan = LaserScanChannel("/scan")
        self.tf = FrameTransformChannel("/tf")
        self.moving = PointCloudChannel("/moving")
        self.cluster_points = PointCloudChannel("/clusters/points")
        self.clusters = SceneUpdateChannel("/clusters")
        self.tracks = SceneUpdateChannel("/tracks")
        self.truth = SceneUpdateChannel("/truth")
        self.stats = Channel("/stats", message_encoding="json")
        self.counts: dict[str, int] = {}
        self.invalid = 0
        base = f"{fleet}/{robot}"
        handlers: list[tuple[tuple[str, str] | str, type[schema.Message], Any]] = [
            (keys.SCAN, schema.Scan, lambda m: self.scan.log(laser_scan(m))),
            (keys.MOVING, schema.Moving, self._on_moving),
            (keys.CLUSTERS, schema.Clusters, self._on_clusters),
            (keys.TRACKS, schema.Tracks, lambda m: self.tracks.log(track_scene(m))),
            (keys.TRUTH, schema.Truth, lambda m: self.truth.log(truth_scene(m))),
            ("*/stats", schema.Stats, self._on_stats),
        ]
        self._subs = [session.declare_subscriber(f"{base}/{t if isinstance(t, str) else '/'.join(t)}",
                                                 self._wrap(cls, fn)) for t, cls, fn in handlers]

    def _wrap(self, cls: type[schema.Message], fn: Any) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = schema.decode(sample.payload.to_bytes(), cls)
                fn(msg)
                self.counts[cls.TYPE] = self.counts.get(cls.TYPE, 0) + 1
            except Exception as exc:  # a bad message never stops the bridge
                self.invalid += 1
                self.log.warning("invalid", "message dropped", key=str(sample.key_expr), error=repr(exc))
        return on_sample

    def _on_moving(self, m: schema.Moving) -> None:
        self.tf.log(laser_transform(m))
        self.moving.log(point_cloud(m, m.points))

    def _on_clusters(self, m: schema.Clusters) -> None:
        self.cluster_points.log(cluster_points(m))
        self.clusters.log(cluster_scene(m))

    def _on_stats(self, m: schema.Stats) -> None:
        self.stats.log({"robot": m.robot, "node": m.node, "frames_in": m.frames_in, "frames_out": m.frames_out,
                        "invalid": m.invalid, "dropped": m.dropped, "latency_ms": m.latency_ms, "cpu": m.cpu,
                        "rss_mb": m.rss_mb, "uptime_s": m.uptime_s})

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.set_defaults(robot=os.environ.get("ARTRACK_WATCH_ROBOT", "*"))
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765; 0 = any free)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (0.0.0.0 to serve the network)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")


def run(args: argparse.Namespace) -> int:
    import logging

    setup_logging(args.log_level)
    log = logging.getLogger("artrack.foxglove")
    session = open_session(settings_from_args(args))  # a laptop config file brings its own endpoints
    bridge = Bridge(session, args.fleet, args.robot, RateLimitedLog(log))
    server = start_server(name=f"artrack {args.robot}", host=args.host, port=args.port)
    log.info("foxglove server up", extra={"fields": {"url": f"ws://{args.host}:{server.port}",
                                                      "app": server.app_url(), "channels": list(TOPICS)}})
    print(f"foxglove: ws://{args.host}:{server.port}", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        stop.wait(args.duration)
    finally:
        bridge.close()
        server.stop()
        session.close()
        log.info("foxglove server down", extra={"fields": {"messages": bridge.counts, "invalid": bridge.invalid}})
    return 0
