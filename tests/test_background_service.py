"""`artrack background` as a real process on a real Zenoh router: Scan + Odom in, Moving out; odometry
pairing by stamp and the wait for the tracker's Verified of the previous scan."""

from __future__ import annotations

import math
import queue
import subprocess
import time

import numpy as np
import pytest

from common import schema

FLEET, ROBOT = "bgtest", "r1"
N, AMIN, INC = 361, -math.pi / 2, math.pi / 360


def key(node: str, topic: str) -> str:
    return f"{FLEET}/{ROBOT}/{node}/{topic}"


def room_ranges(person: bool) -> np.ndarray:
    r = np.full(N, 6.0, dtype=np.float32)  # a round room of radius 6 m around a standing robot
    if person:
        r[175:186] = 2.0
    return r


def scan(seq: int, person: bool = False) -> schema.Scan:
    return schema.Scan(robot=ROBOT, seq=seq, stamp=seq * 0.08, ranges=room_ranges(person), angle_min=AMIN,
                       angle_increment=INC, range_max=9.6)


def odom(seq: int, stamp: float) -> schema.Odom:
    return schema.Odom(robot=ROBOT, seq=seq, stamp=stamp, x=1.0, y=2.0, theta=0.5)


@pytest.fixture
def background(router):
    def start(*extra: str) -> subprocess.Popen[bytes]:
        """``artrack background`` on the router (stopped with it at the end of the test)."""
        return router.start(f"background-{len(router.children)}", "background", "--robot", ROBOT, "--fleet", FLEET,
                            *extra)

    return start


def _subscribe(session, got: queue.Queue):
    return session.declare_subscriber(key("background", "moving"),
                                      lambda s: got.put(schema.decode(s.payload.to_bytes(), schema.Moving)))


def _wait_ready(session, timeout: float = 20.0) -> None:
    """Until the service publishes stats: its run loop has started, so its subscriptions are declared."""
    seen: queue.Queue[bool] = queue.Queue()
    sub = session.declare_subscriber(key("background", "stats"), lambda s: seen.put(True))
    try:
        seen.get(timeout=timeout)
    finally:
        sub.undeclare()
    time.sleep(0.3)  # and have reached the router


def test_scan_and_odom_in_moving_out(router, zenoh_client, background):
    background("--odom-wait-ms", "2000")
    got: queue.Queue[schema.Moving] = queue.Queue()
    sub = _subscribe(zenoh_client, got)
    _wait_ready(zenoh_client)
    pub_scan = zenoh_client.declare_publisher(key("driver", "scan"))
    pub_odom = zenoh_client.declare_publisher(key("base", "odom"))
    for k in range(4):
        pub_odom.put(schema.encode(odom(k, k * 0.08)))
        pub_scan.put(schema.encode(scan(k)))
    first = [got.get(timeout=10.0) for _ in range(4)]
    assert [m.scan_seq for m in first] == [0, 1, 2, 3]
    assert first[0].diagnostics["reset"] == "first_scan"
    assert all(m.diagnostics["odom_source"] == "odom" for m in first)
    assert not any(m.moving.any() for m in first)
    # odometry is flowing: the scan waits for the Odom of its stamp, which comes after it
    pub_scan.put(schema.encode(scan(4, person=True)))
    time.sleep(0.2)
    assert got.empty()
    pub_odom.put(schema.encode(odom(4, 4 * 0.08)))
    m = got.get(timeout=10.0)
    assert m.scan_seq == 4 and m.diagnostics["odom_source"] == "odom"
    assert m.beams.tolist() == list(range(175, 186))
    np.testing.assert_allclose(m.pose, [1.0, 2.0, 0.5], atol=0.02)
    # eq. 5: the person's points in the odometry frame, 2 m ahead of the laser (at bearing ~0)
    centre = m.points.mean(axis=0)
    assert np.hypot(*(centre - np.array([1.0 + 2.0 * math.cos(0.5), 2.0 + 2.0 * math.sin(0.5)]))) < 0.1
    sub.undeclare()


def test_waits_for_the_verified_of_the_previous_scan(router, zenoh_client, background):
    background("--feedback-wait-ms", "5000")
    got: queue.Queue[schema.Moving] = queue.Queue()
    sub = _subscribe(zenoh_client, got)
    token = zenoh_client.liveliness().declare_token(key("tracker", "alive"))  # a tracker is alive
    _wait_ready(zenoh_client)
    pub_scan = zenoh_client.declare_publisher(key("driver", "scan"))
    pub_ver = zenoh_client.declare_publisher(key("tracker", "verified"))

    def verified(seq: int) -> bytes:
        return schema.encode(schema.Verified(robot=ROBOT, seq=seq, stamp=seq * 0.08, scan_seq=seq,
                                             clusters=np.zeros(0, np.int32), track_ids=np.zeros(0, np.int32),
                                             occluded=np.zeros((0, 2), np.int32)))

    pub_scan.put(schema.encode(scan(0)))
    assert got.get(timeout=10.0).scan_seq == 0  # no Verified seen yet: no waiting
    pub_ver.put(verified(0))
    time.sleep(0.2)
    pub_scan.put(schema.encode(scan(1)))
    assert got.get(timeout=10.0).scan_seq == 1  # the Verified of scan 0 is in
    pub_scan.put(schema.encode(scan(2)))
    time.sleep(0.5)
    assert got.empty()  # held back: the tracker is alive and the Verified of scan 1 is missing
    pub_ver.put(verified(1))
    assert got.get(timeout=10.0).scan_seq == 2
    token.undeclare()
    sub.undeclare()


def test_bad_payload_does_not_stop_the_service(router, zenoh_client, background):
    proc = background()
    got: queue.Queue[schema.Moving] = queue.Queue()
    sub = _subscribe(zenoh_client, got)
    _wait_ready(zenoh_client)
    pub_scan = zenoh_client.declare_publisher(key("driver", "scan"))
    pub_scan.put(b"\x00not msgpack")
    bad = scan(0)
    bad.ranges = np.full(5, np.nan, np.float32)  # a tiny all-NaN scan is valid on the wire
    pub_scan.put(schema.encode(bad))
    pub_scan.put(schema.encode(scan(1)))
    msgs = [got.get(timeout=10.0) for _ in range(2)]
    assert msgs[1].diagnostics["reset"] == "geometry"
    assert proc.poll() is None
    sub.undeclare()
