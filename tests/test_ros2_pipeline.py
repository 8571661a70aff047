"""A ROS 2 robot feeds artrack: zenoh-ros2-sdk publishes LaserScan and Odometry (a room and a disc walking
across it), `artrack ros2 --input` puts them on the bus, background, classifier and tracker run as
processes, and the tracks come back to ROS 2 as a MarkerArray and a PoseArray."""

from __future__ import annotations

import importlib.util
import math
import time
from pathlib import Path

import numpy as np
import pytest
from zenoh_ros2_sdk import ROS2Publisher, ROS2Subscriber
from zenoh_ros2_sdk import message_registry as sdk_registry
from zenoh_ros2_sdk.session import ZenohSession

from common import schema
from common.zconfig import ZenohSettings, open_session
from tests.conftest import Router, wait_for
from tests.test_ros2_bridge import MSG_DIR, TIMEOUT_S, Collector, publish_laserscan, publish_odometry

STAGES = ("background", "classifier", "tracker")
pytestmark = pytest.mark.skipif(
    any(importlib.util.find_spec(f"services.{s}.service") is None for s in STAGES),
    reason="the pipeline services are not all there yet")

RATE_HZ = 12.5
N_BEAMS = 361
ANGLE_MIN, ANGLE_INC = -math.pi / 2, math.radians(0.5)
FRAMES, DISC_FROM = 80, 15          # the disc walks in at frame 15
DISC_START, DISC_VEL, DISC_R = np.array([3.0, -2.0]), np.array([0.0, 1.0]), 0.2


def disc_at(k: int) -> np.ndarray:
    return DISC_START + DISC_VEL * (k - DISC_FROM) / RATE_HZ


def room_scan(k: int, rng: np.random.Generator) -> np.ndarray:
    """Ranges of a laser at the origin in a room (walls x = 6, y = ±4), with the disc after DISC_FROM."""
    a = ANGLE_MIN + ANGLE_INC * np.arange(N_BEAMS)
    c, s = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore"):
        front = np.where(c > 1e-9, 6.0 / c, np.inf)
        side = np.where(np.abs(s) > 1e-9, 4.0 / np.abs(s), np.inf)
    r = np.minimum(front, side)
    if k >= DISC_FROM:
        p = disc_at(k)
        b = c * p[0] + s * p[1]                   # ray-circle: |t·d − p|² = R²
        disc = b * b - (p @ p - DISC_R**2)
        hit = (disc >= 0) & (b > 0)
        r = np.where(hit, np.minimum(r, b - np.sqrt(np.where(hit, disc, 0.0))), r)
    r = r + rng.normal(0.0, 0.01, N_BEAMS)
    return np.where(r > 9.6, np.inf, r).astype(np.float32)


def test_ros2_scans_and_odometry_drive_the_pipeline_to_tracks_seen_in_ros2(router: Router, tmp_path: Path) -> None:
    robot, rt = "p1", router
    for cmd, extra in (("background", ()), ("classifier", ()), ("tracker", ()),
                       ("ros2", ("--input", "--domain-id", "61"))):
        rt.start(cmd, cmd, "--robot", robot, *extra, env={"ARTRACK_STATE_DIR": str(tmp_path)})  # a fresh model
    bus = open_session(ZenohSettings(mode="client", connect=[rt.endpoint]))
    ZenohSession._instance = None
    sdk = ZenohSession.get_instance("127.0.0.1", rt.port)
    saved = sdk_registry._registry
    sdk_registry._registry = sdk_registry.MessageRegistry(str(MSG_DIR))
    try:
        tracks = Collector()
        t_sub = bus.declare_subscriber(f"artrack/{robot}/tracker/tracks",
                                       lambda s: tracks(schema.decode(s.payload.to_bytes(), schema.Tracks)))
        markers, poses = Collector(), Collector()
        m_sub = ROS2Subscriber("/artrack/tracks", "visualization_msgs/msg/MarkerArray", markers, domain_id=61,
                               router_port=rt.port)
        p_sub = ROS2Subscriber("/artrack/track_poses", "geometry_msgs/msg/PoseArray", poses, domain_id=61,
                               router_port=rt.port)
        scan_pub = ROS2Publisher("/scan", "sensor_msgs/msg/LaserScan", domain_id=61, router_port=rt.port)
        odom_pub = ROS2Publisher("/odom", "nav_msgs/msg/Odometry", domain_id=61, router_port=rt.port)
        rt.wait_alive(bus, "artrack", robot, (*STAGES, "ros2"), TIMEOUT_S)
        # the routes to the bridge's subscriptions take a moment: prime with scans of the empty room (their
        # own noise, stamps before the run) until the tracker answers
        prime_rng, primed = np.random.default_rng(8), [0]

        def prime() -> None:
            stamp = 1.0 + primed[0] / RATE_HZ
            primed[0] += 1
            publish_odometry(sdk, odom_pub, stamp, 0.0, 0.0, 0.0)
            publish_laserscan(sdk, scan_pub, stamp, room_scan(0, prime_rng), ANGLE_MIN, ANGLE_INC, 9.6)

        wait_for(lambda: len(tracks), TIMEOUT_S, "a first Tracks", period=0.3, poll=prime)
        rng = np.random.default_rng(7)
        t0 = 10.0
        for k in range(FRAMES):
            stamp = t0 + k / RATE_HZ
            publish_odometry(sdk, odom_pub, stamp, 0.0, 0.0, 0.0)
            publish_laserscan(sdk, scan_pub, stamp, room_scan(k, rng), ANGLE_MIN, ANGLE_INC, 9.6)
            time.sleep(1.0 / RATE_HZ)
        last = t0 + (FRAMES - 1) / RATE_HZ
        wait_for(lambda: any(abs(t.stamp - last) < 1e-6 for t in tracks.items), TIMEOUT_S,
                 "tracks of the last scan")
        assert rt.dead() == []

        # the disc is tracked: a confirmed track within 0.5 m of it over the last 20 frames, moving at 1 m/s
        errors, speeds = [], []
        for t in tracks.items:
            k = int(round((t.stamp - t0) * RATE_HZ))
            if t.stamp < t0 or k < FRAMES - 20 or not np.any(t.confirmed):
                continue
            st = t.state[t.confirmed]
            d = np.hypot(st[:, 0] - disc_at(k)[0], st[:, 2] - disc_at(k)[1])
            errors.append(d.min())
            speeds.append(np.hypot(st[d.argmin(), 1], st[d.argmin(), 3]))
        assert len(errors) >= 15, f"confirmed tracks in only {len(errors)} of the last 20 frames"
        assert np.median(errors) < 0.35 and max(errors) < 0.5  # the centre of gravity of the lit side
        assert abs(np.median(speeds) - 1.0) < 0.3
        # and ROS 2 sees it: labelled markers and a pose near the disc
        wait_for(lambda: any(m.ns == "artrack/labels" and "cat" in m.text and "tentative" not in m.text
                             for ma in markers.items for m in ma.markers), TIMEOUT_S,
                 "a confirmed track marker in ROS 2")
        near = [pa for pa in poses.items if pa.poses and min(
            math.hypot(p.position.x - disc_at(FRAMES - 1)[0], p.position.y - disc_at(FRAMES - 1)[1])
            for p in pa.poses) < 0.5]
        assert near, "no PoseArray with a pose at the disc's final position"
        for e in (m_sub, p_sub, scan_pub, odom_pub):
            e.close()
        t_sub.undeclare()
    finally:
        sdk.close()
        sdk_registry._registry = saved
        bus.close()

