"""`artrack foxglove` against a real WebSocket client (Foxglove WebSocket protocol) and a real router."""

from __future__ import annotations

import json
import struct
import threading
import time

import numpy as np
import zenoh
from websockets.sync.client import connect

from common import schema
from common.net import accepts, free_port
from services.observe.foxglove import (
    TOPICS,
    cluster_points,
    cluster_scene,
    laser_scan,
    laser_transform,
    point_cloud,
    track_scene,
)
from tests.conftest import Router

ROBOT = "foxbot"
T0 = 1.8e9  # wall-clock stamps, so the bridge keeps them and the bytes are predictable


def scan(k: int) -> schema.Scan:
    ranges = np.linspace(0.5, 9.0, 361).astype("<f4")
    ranges[::50] = np.nan  # no return
    return schema.Scan(robot=ROBOT, seq=k, stamp=T0 + k / 12.5, ranges=ranges, angle_min=-np.pi / 2,
                       angle_increment=np.pi / 360, range_max=9.6)


def tracks(k: int) -> schema.Tracks:
    return schema.Tracks(robot=ROBOT, seq=k, stamp=T0 + k / 12.5, scan_seq=k, pose=np.zeros(3),
                         ids=np.array([4, 9], "<i4"), state=np.array([[1.0, 1.0, 2.0, 0.0, 0.0],
                                                                      [3.0, 0.0, -1.0, 0.5, 0.2]]),
                         cov=np.tile(np.eye(5), (2, 1, 1)), mu=np.array([[0.7, 0.3], [0.2, 0.8]]),
                         category=np.array([1, 0], "<i4"), confirmed=np.array([True, True]))


def moving(k: int) -> schema.Moving:
    n = 361
    mask = np.zeros(n, bool)
    mask[100:106] = True
    pts = np.column_stack([np.linspace(1, 2, 6), np.full(6, 0.5 + k * 0.01)])
    return schema.Moving(robot=ROBOT, seq=k, stamp=T0 + k / 12.5, scan_seq=k, ranges=np.full(n, 3.0, "<f4"),
                         angle_min=-np.pi / 2, angle_increment=np.pi / 360, moving=mask, points=pts,
                         beams=np.arange(100, 106, dtype="<i4"), pose=np.array([0.1 * k, 0.0, 0.2]))


def clusters(k: int) -> schema.Clusters:
    pts = np.array([[1.0, 0.5], [1.1, 0.5], [3.0, -1.0], [3.1, -1.1], [3.2, -1.0]])
    return schema.Clusters(robot=ROBOT, seq=k, stamp=T0 + k / 12.5, scan_seq=k, pose=np.zeros(3), points=pts,
                           offsets=np.array([0, 2, 5], "<i4"), cog=np.array([[1.05, 0.5], [3.1, -1.03]]),
                           features=np.zeros((2, 14)), category=np.array([0, 3], "<i4"),
                           dominant=np.array([True, False]), beam_span=np.array([[1, 2], [5, 7]], "<i4"),
                           votes=np.zeros(4))


def test_cluster_points_carry_cluster_index_and_category() -> None:
    pc = cluster_points(clusters(0))
    data = np.frombuffer(pc.encode()[-5 * 20:], "<f4").reshape(5, 5)  # x, y, z, cluster, category
    assert data[:, 3].tolist() == [0, 0, 1, 1, 1] and data[:, 4].tolist() == [0, 0, 3, 3, 3]
    assert np.allclose(data[:, :2], clusters(0).points)


def test_scene_of_tracks_has_one_entity_per_track_with_its_velocity() -> None:
    enc = track_scene(tracks(0)).encode()
    assert b"track-4" in enc and b"track-9" in enc and b"#4 cat 1 1.00 m/s" in enc and b"0.50 m/s" in enc
    assert laser_scan(scan(0)).encode() != laser_scan(scan(1)).encode()


def test_foxglove_advertises_channels_and_streams_messages(router: Router, zenoh_client: zenoh.Session) -> None:
    port = free_port()
    router.start("foxglove", "foxglove", "--port", str(port), "--duration", "60")
    stop = threading.Event()
    sent: dict[int, tuple[schema.Scan, schema.Tracks]] = {}

    def publish() -> None:
        k = 0
        while not stop.wait(0.05):
            s, t = scan(k), tracks(k)
            sent[k] = (s, t)
            zenoh_client.put(f"artrack/{ROBOT}/driver/scan", schema.encode(s))
            zenoh_client.put(f"artrack/{ROBOT}/tracker/tracks", schema.encode(t))
            zenoh_client.put(f"artrack/{ROBOT}/background/moving", schema.encode(moving(k)))
            zenoh_client.put(f"artrack/{ROBOT}/classifier/clusters", schema.encode(clusters(k)))
            zenoh_client.put(f"artrack/{ROBOT}/tracker/stats", schema.encode(schema.Stats(
                robot=ROBOT, seq=k, stamp=T0, node="tracker", frames_in=k, frames_out=2 * k)))
            zenoh_client.put(f"artrack/{ROBOT}/driver/scan", b"garbage")  # must be dropped, not crash it
            k += 1

    try:
        router.wait_for(lambda: accepts(port), 20, f"the Foxglove server on port {port}")
        # foxglove-sdk 0.30 speaks "foxglove.sdk.v1" (the successor of "foxglove.websocket.v1"); offer both.
        with connect(f"ws://127.0.0.1:{port}", open_timeout=10,
                     subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"]) as ws:  # type: ignore[list-item]
            channels: dict[str, dict] = {}
            server_info = None
            deadline = time.monotonic() + 10
            while len(channels) < len(TOPICS) and time.monotonic() < deadline:
                msg = json.loads(ws.recv(timeout=5))
                if msg["op"] == "serverInfo":
                    server_info = msg
                elif msg["op"] == "advertise":
                    channels.update({c["topic"]: c for c in msg["channels"]})
            assert server_info is not None and ws.subprotocol in ("foxglove.sdk.v1", "foxglove.websocket.v1")
            assert set(channels) == set(TOPICS)
            assert channels["/scan"]["schemaName"] == "foxglove.LaserScan"
            assert channels["/tracks"]["schemaName"] == "foxglove.SceneUpdate"
            assert channels["/moving"]["schemaName"] == "foxglove.PointCloud"
            assert channels["/tf"]["schemaName"] == "foxglove.FrameTransform"
            subs = {1: "/scan", 2: "/tracks", 3: "/stats", 4: "/moving", 5: "/clusters/points", 6: "/clusters",
                    7: "/tf"}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": sid, "channelId": channels[topic]["id"]} for sid, topic in subs.items()]}))
            threading.Thread(target=publish, daemon=True).start()

            got: dict[str, list[bytes]] = {t: [] for t in subs.values()}
            deadline = time.monotonic() + 20
            while min(len(v) for v in got.values()) < 3 and time.monotonic() < deadline:
                frame = ws.recv(timeout=5)
                if isinstance(frame, bytes) and frame[0] == 0x01:  # MessageData
                    sid, _log_time = struct.unpack_from("<IQ", frame, 1)
                    got[subs[sid]].append(frame[13:])
            assert min(len(v) for v in got.values()) >= 3, {k: len(v) for k, v in got.items()}
    finally:
        stop.set()
        code = router.stop("foxglove")
    # The bytes are exactly the Foxglove encoding of the messages published on the bus.
    expected_scans = {laser_scan(s).encode() for s, _ in sent.values()}
    expected_tracks = {track_scene(t).encode() for _, t in sent.values()}
    assert all(p in expected_scans for p in got["/scan"])
    assert all(p in expected_tracks for p in got["/tracks"])
    assert all(p in {point_cloud(moving(k), moving(k).points).encode() for k in sent} for p in got["/moving"])
    assert all(p in {laser_transform(moving(k)).encode() for k in sent} for p in got["/tf"])
    assert all(p in {cluster_points(clusters(k)).encode() for k in sent} for p in got["/clusters/points"])
    assert all(p in {cluster_scene(clusters(k)).encode() for k in sent} for p in got["/clusters"])
    stats = [json.loads(p) for p in got["/stats"]]
    assert all(s["node"] == "tracker" and s["frames_out"] == 2 * s["frames_in"] for s in stats)
    assert code == 0, router.tail("foxglove")
