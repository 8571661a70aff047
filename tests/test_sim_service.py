"""`artrack sim` as a real process on a real router: telegrams on the pseudo-terminal byte-identical to the
fast mode, Odom and Truth on the bus, and the lockstep handshake."""

from __future__ import annotations

import os
import select
import threading
import time
from pathlib import Path

import numpy as np

from common import schema
from services.sim.scenario import load_scenario
from services.sim.simulator import Simulator, odom_message, truth_message
from tests.conftest import Router

SCENARIO = """
name = "svc"
duration_s = 1.6
seed = 5
[world]
walls = [[-1, -2, 10, -2], [-1, 2, 10, 2]]
[observer]
waypoints = [[2, 0]]
[[targets]]
waypoints = [[3, 1], [6, -1]]
"""


def wait_link(router: Router, link: Path, timeout: float = 15.0) -> int:
    """The sim's pseudo-terminal, opened for reading once its link appears (ChildDied if the sim dies)."""
    router.wait_for(link.is_symlink, timeout, f"the pty link {link}", period=0.02)
    return os.open(link, os.O_RDONLY | os.O_NOCTTY)


def read_bytes(fd: int, n: int, timeout: float) -> bytes:
    """Read until n bytes arrived, the other side closed, or nothing came for ``timeout`` s."""
    out = bytearray()
    while len(out) < n:
        ready, _, _ = select.select([fd], [], [], timeout)
        if not ready:
            break
        try:
            chunk = os.read(fd, n - len(out))
        except OSError:  # EIO: the simulator closed the master
            break
        if not chunk:
            break
        out += chunk
    return bytes(out)


class Collector:
    def __init__(self, session, key: str, cls: type[schema.Message]) -> None:  # type: ignore[no-untyped-def]
        self.msgs: list[schema.Message] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)
        self.cls = cls

    def _on(self, sample) -> None:  # type: ignore[no-untyped-def]
        with self.lock:
            self.msgs.append(schema.decode(sample.payload.to_bytes(), self.cls))


def test_sim_streams_the_fast_mode_telegrams_and_publishes_odom_and_truth(router, zenoh_client,  # type: ignore[no-untyped-def]
                                                                          tmp_path) -> None:
    scenario = tmp_path / "svc.toml"
    scenario.write_text(SCENARIO)
    frames = list(Simulator(load_scenario(scenario)).frames())
    expected = b"".join(f.telegram for f in frames)
    odoms = Collector(zenoh_client, "artrack/simtest/base/odom", schema.Odom)
    truths = Collector(zenoh_client, "artrack/simtest/sim/truth", schema.Truth)
    stats = Collector(zenoh_client, "artrack/simtest/sim/stats", schema.Stats)
    time.sleep(0.3)
    link = tmp_path / "s300"
    proc = router.start("sim", "sim", str(scenario), "--pty-link", str(link), "--speed", "4", "--robot", "simtest")
    try:
        fd = wait_link(router, link)
        got = read_bytes(fd, len(expected), timeout=10.0)
        os.close(fd)
        assert proc.wait(20) == 0
    finally:
        router.stop("sim")
    assert len(frames) == 20 and got == expected  # byte-identical to the fast mode
    assert not link.exists()  # the link is removed at the end
    time.sleep(0.3)
    assert [m.seq for m in odoms.msgs] == list(range(20))
    assert [m.scan_seq for m in truths.msgs] == list(range(20))  # type: ignore[attr-defined]
    last = stats.msgs[-1]
    assert last.extra["frame"] == 19 and last.extra["frames_total"] == 20  # type: ignore[attr-defined]
    for f in frames:
        assert schema.messages_equal(odoms.msgs[f.index], odom_message(f, "simtest", f.index))
        assert schema.messages_equal(truths.msgs[f.index], truth_message(f, "simtest", f.index))


def empty_tracks(k: int) -> schema.Tracks:
    return schema.Tracks(robot="lock", seq=k, stamp=k / 12.5, scan_seq=k, pose=np.zeros(3),
                         ids=np.zeros(0, np.int32), state=np.zeros((0, 5)), cov=np.zeros((0, 5, 5)),
                         mu=np.zeros((0, 2)), category=np.zeros(0, np.int32), confirmed=np.zeros(0, bool))


def test_lockstep_waits_for_the_pipeline(router, zenoh_client, tmp_path) -> None:  # type: ignore[no-untyped-def]
    scenario = tmp_path / "svc.toml"
    scenario.write_text(SCENARIO.replace("duration_s = 1.6", "duration_s = 0.48"))  # 6 frames
    frames = list(Simulator(load_scenario(scenario)).frames())
    size = len(frames[0].telegram)
    link = tmp_path / "s300"
    tracks_pub = zenoh_client.declare_publisher("artrack/lock/tracker/tracks")
    # --speed 1000: without lockstep all six frames would come at once
    proc = router.start("sim", "sim", str(scenario), "--pty-link", str(link), "--speed", "1000", "--lockstep",
                        "--lockstep-timeout", "20", "--robot", "lock")
    tokens = []
    try:
        fd = wait_link(router, link)
        # no driver or tracker yet: nothing is written
        assert read_bytes(fd, 1, timeout=1.0) == b""
        tokens.append(zenoh_client.liveliness().declare_token("artrack/lock/driver/alive"))
        assert read_bytes(fd, 1, timeout=1.0) == b""  # the tracker is still missing
        tokens.append(zenoh_client.liveliness().declare_token("artrack/lock/tracker/alive"))
        got = []
        for k in range(len(frames)):
            tel = read_bytes(fd, size, timeout=10.0)
            assert tel == frames[k].telegram
            got.append(k)
            assert read_bytes(fd, 1, timeout=0.3) == b""  # frame k+1 waits for the Tracks of frame k
            tracks_pub.put(schema.encode(empty_tracks(k)))
        os.close(fd)
        assert proc.wait(20) == 0
    finally:
        router.stop("sim")
        for t in tokens:
            t.undeclare()
    assert got == list(range(6))


def test_a_late_reader_gets_fresh_telegrams_not_a_backlog(router, zenoh_client,  # type: ignore[no-untyped-def]
                                                         tmp_path) -> None:
    from services.driver.s300 import decode_bytes

    scenario = tmp_path / "svc.toml"
    scenario.write_text(SCENARIO.replace("duration_s = 1.6", "duration_s = 4.0"))  # 50 frames, 55 kB
    frames = list(Simulator(load_scenario(scenario)).frames())
    truths = Collector(zenoh_client, "artrack/late/sim/truth", schema.Truth)
    time.sleep(0.3)
    link = tmp_path / "s300"
    proc = router.start("sim", "sim", str(scenario), "--pty-link", str(link), "--speed", "25", "--robot", "late")
    try:
        fd = wait_link(router, link)
        deadline = time.monotonic() + 20
        while len(truths.msgs) < 50 and time.monotonic() < deadline:  # every frame written, none read
            time.sleep(0.02)
        got = read_bytes(fd, 1 << 20, timeout=0.5)
        os.close(fd)
        assert proc.wait(20) == 0
    finally:
        router.stop("sim")
    telegrams, _ = decode_bytes(got)
    assert len(truths.msgs) == 50
    assert 0 < len(got) <= 24 * 1024, len(got)  # at most the kernel's pty buffer, not the 55 kB backlog
    assert telegrams and telegrams[-1].scan == 49  # the newest telegram is there, intact
    assert np.array_equal(telegrams[-1].words, frames[-1].words)


def test_the_driver_reads_the_sim_pty_like_a_serial_port(router, zenoh_client, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """sim → pty → `artrack driver --serial` → Scan, in lockstep with the test playing the tracker."""
    scenario = tmp_path / "svc.toml"
    scenario.write_text(SCENARIO)
    frames = list(Simulator(load_scenario(scenario)).frames())
    link = tmp_path / "s300"
    tracks_pub = zenoh_client.declare_publisher("artrack/e2e/tracker/tracks")
    scans: list[schema.Scan] = []

    def on_scan(sample) -> None:  # type: ignore[no-untyped-def]
        scan = schema.decode(sample.payload.to_bytes(), schema.Scan)
        scans.append(scan)
        tracks_pub.put(schema.encode(empty_tracks(scan.scan_number)))

    sub = zenoh_client.declare_subscriber("artrack/e2e/driver/scan", on_scan)
    token = zenoh_client.liveliness().declare_token("artrack/e2e/tracker/alive")
    sim = router.start("sim", "sim", str(scenario), "--pty-link", str(link), "--speed", "4", "--lockstep",
                       "--robot", "e2e")
    try:
        os.close(wait_link(router, link))
        router.start("driver", "driver", "--serial", str(link), "--clock", "scan", "--robot", "e2e")
        assert sim.wait(60) == 0
        time.sleep(0.5)
    finally:
        router.stop_all()
        token.undeclare()
        sub.undeclare()
    fov = Simulator(load_scenario(scenario)).fov
    assert [s.scan_number for s in scans] == list(range(20))
    for scan, f in zip(scans, frames, strict=True):
        words = f.words[fov]
        expected = np.where(words == 0x1FFF, np.nan, words / 100.0).astype(np.float32)
        assert scan.stamp == f.stamp
        assert np.array_equal(scan.ranges, expected, equal_nan=True)
        assert scan.angle_min == -np.pi / 2 and len(scan.ranges) == 361
