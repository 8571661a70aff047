"""`artrack watch` non-interactive output against synthetic Tracks/Stats/Scans through a real router,
including the robot going away (router killed) and coming back (router restarted on the same port)."""

from __future__ import annotations

import json
import subprocess
import threading
import time

import numpy as np
import zenoh

from common import schema
from services.observe.watch import NodeHealth, plain_lines, track_rows
from tests.conftest import Router, wait_for

ROBOT = "watchbot"
STATE = np.array([[1.0, 0.6, 2.0, 0.8, 0.0], [-3.0, 0.0, 0.5, -1.5, 0.1]])


def tracks_msg(seq: int) -> schema.Tracks:
    return schema.Tracks(robot=ROBOT, seq=seq, stamp=seq / 12.5, scan_seq=seq, pose=np.zeros(3),
                         ids=np.array([7, 3], "<i4"), state=STATE, cov=np.tile(np.eye(5), (2, 1, 1)),
                         mu=np.array([[0.9, 0.1], [0.25, 0.75]]), category=np.array([2, -1], "<i4"),
                         confirmed=np.array([True, False]), rms=0.05, nis=1.9)


def scan_msg(seq: int) -> schema.Scan:
    return schema.Scan(robot=ROBOT, seq=seq, stamp=seq / 12.5, ranges=np.full(361, 3.0, "<f4"),
                       angle_min=-np.pi / 2, angle_increment=np.pi / 360, range_max=9.6)


class FakeRobot:
    """Publishes what a robot's pipeline would: tokens, 1 Hz stats, 12.5 Hz scans and tracks."""

    def __init__(self, session: zenoh.Session) -> None:
        self.s = session
        self.tokens = [session.liveliness().declare_token(f"artrack/{ROBOT}/{n}/alive")
                       for n in ("driver", "tracker")]
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)

    def _loop(self) -> None:
        k = 0
        while not self.stop.wait(0.08):
            self.s.put(f"artrack/{ROBOT}/driver/scan", schema.encode(scan_msg(k)))
            self.s.put(f"artrack/{ROBOT}/tracker/tracks", schema.encode(tracks_msg(k)))
            if k % 12 == 0:
                for n in ("driver", "tracker"):
                    self.s.put(f"artrack/{ROBOT}/{n}/stats", schema.encode(schema.Stats(
                        robot=ROBOT, seq=k, stamp=time.time(), node=n, frames_in=k, frames_out=k + 1)))
            k += 1


def test_track_rows_speed_and_order() -> None:
    rows = track_rows(tracks_msg(0))
    assert [r["id"] for r in rows] == [3, 7]
    assert rows[1]["speed"] == 1.0 and rows[0]["speed"] == 1.5
    assert rows[1]["mu_cv"] == 0.9 and rows[0]["mu_ct"] == 0.75
    assert rows[1]["confirmed"] and not rows[0]["confirmed"]


def test_node_status_goes_stale_then_down() -> None:
    h = NodeHealth("r", "driver", alive=True, alive_since=100.0, last_stats=100.0,
                   stats=schema.Stats(robot="r", seq=0, stamp=0.0, node="driver"))
    assert h.status(101.0) == "up"
    assert h.status(103.0) == "stale"
    h.alive = False
    assert h.status(103.0) == "down"
    assert h.status(100.5) == "no-token"
    router = NodeHealth("r", "router", alive=True, alive_since=100.0)  # publishes no stats
    assert router.status(200.0) == "up"


def test_watch_plain_lines_name_each_service_and_track() -> None:
    from services.observe.watch import Snapshot
    snap = Snapshot(connected=False, age_s=3.0, scan_hz=12.5, scans=10, tracks_msgs=10, robot=ROBOT,
                    tracks=track_rows(tracks_msg(0)), categories=1, nodes=[], nis=1.0, rms=0.1)
    lines = plain_lines(snap, 1.0)
    assert lines[0].startswith("t=1.0s disconnected scan_hz=12.50") and "confirmed=1" in lines[0]
    assert lines[1].startswith("  track 3 x=-3.00 y=0.50 v=1.50 cat=-1 tentative")


def test_watch_json_is_strict_json_with_nan_as_null_at_any_depth() -> None:
    from services.observe.watch import Snapshot, snapshot_json

    def strict(text: str) -> dict:  # type: ignore[type-arg]
        def refuse(name: str) -> None:
            raise ValueError(f"not JSON: {name}")
        return json.loads(text, parse_constant=refuse)  # type: ignore[no-any-return]

    node = {"robot": ROBOT, "node": "tracker", "status": "up", "latency_ms": float("nan"), "cpu": np.float32(0.25)}
    snap = Snapshot(connected=True, age_s=0.1, scan_hz=12.5, scans=10, tracks_msgs=10, robot=ROBOT,
                    tracks=track_rows(tracks_msg(0)), categories=1, nodes=[node], nis=float("nan"),
                    rms=float("inf"))
    d = strict(snapshot_json(snap, 1.0))
    assert d["nis"] is None and d["rms"] is None and d["t"] == 1.0 and d["status"] == "connected"
    assert d["nodes"][0]["latency_ms"] is None and d["nodes"][0]["cpu"] == 0.25
    assert [t["id"] for t in d["tracks"]] == [3, 7]


def test_watch_live_robot_goes_away_and_comes_back(router: Router, zenoh_client: zenoh.Session) -> None:
    robot = FakeRobot(zenoh_client)
    robot.thread.start()
    watch = router.start("watch", "watch", "--json", "--period", "0.5", "--duration", "30", stdout=subprocess.PIPE)
    lines: list[dict] = []
    reader = threading.Thread(target=lambda: [lines.append(json.loads(ln)) for ln in watch.stdout  # type: ignore
                                              if ln.startswith(b"{")], daemon=True)
    reader.start()

    def snapshot(pred, timeout: float) -> dict:  # type: ignore[no-untyped-def]
        """The first snapshot printed from now on for which ``pred`` holds."""
        seen = len(lines)
        return wait_for(lambda: next((snap for snap in lines[seen:] if pred(snap)), None), timeout,
                        "a watch snapshot as expected", period=0.1)

    try:
        up = snapshot(lambda s: s["connected"] and len(s["tracks"]) == 2 and
                      {n["node"] for n in s["nodes"] if n["status"] == "up"} >= {"driver", "tracker"}, 15)
        assert [t["id"] for t in up["tracks"]] == [3, 7]
        assert up["tracks"][1]["speed"] == 1.0 and up["tracks"][1]["category"] == 2
        assert up["scan_hz"] > 0 and up["nis"] == 1.9 and up["categories"] == 1
        # the router's own token (robot = this host) is listed too
        assert {(n["node"], n["status"]) for n in up["nodes"] if n["robot"] != ROBOT} == {("router", "up")}

        router.stop("router")  # the robot goes away
        gone = snapshot(lambda s: not s["connected"], 10)
        assert gone["tracks"] == [] and all(n["status"] == "down" for n in gone["nodes"])

        router.start_router("router-again", router.port)  # and comes back on the same address
        back = snapshot(lambda s: s["connected"] and len(s["tracks"]) == 2 and
                        all(n["status"] == "up" for n in s["nodes"]), 20)
        assert back["scans"] > up["scans"]
    finally:
        robot.stop.set()
        code = router.stop("watch")
    assert code == 0, router.tail("watch")
