"""The driver on real ports and the real bus (issue 3): pyserial on a pseudo-terminal that closes and
reopens, `artrack driver` publishing over a real router, replay of recordings and captures, lockstep."""

from __future__ import annotations

import queue
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common import keys, schema
from services.driver import s300
from services.driver.serial_reader import SerialReader
from tests.conftest import Router, need_data
from tests.fault import Collector, Pty

ROBOT = "drvtest"
RATE_HZ = 12.5


@pytest.fixture
def bus(router: Router, zenoh_client: zenoh.Session) -> Iterator[Collector]:
    c = Collector(zenoh_client, f"artrack/{ROBOT}/**",
                  {"scan": schema.Scan, "odom": schema.Odom, "stats": schema.Stats})
    yield c
    c.sub.undeclare()


def driver(router: Router, *args: str) -> subprocess.Popen[bytes]:
    return router.start("driver", "driver", "--robot", ROBOT, *args)


def _words(rng: np.random.Generator, n: int = 541) -> np.ndarray:
    return rng.integers(0, 0x2000, n).astype(np.uint16)


def _send_at_scanner_rate(port: Pty, rng: np.random.Generator, scans: range) -> list[int]:
    """Intact telegrams at 12.5 Hz with line noise between them; returns the intact scan numbers."""
    sent = []
    for k in scans:
        tel = s300.encode_telegram(_words(rng), scan=k, telegram=k & 0xFFFF)
        if k % 4 == 1:
            port.write(rng.integers(0, 256, 97, dtype=np.uint8).tobytes())  # noise on the line
        if k % 4 == 2:
            bad = bytearray(tel)
            bad[300] ^= 0x10
            port.write(bytes(bad))  # a corrupted telegram: must not be published
        port.write(tel)
        sent.append(k)
        time.sleep(1.0 / RATE_HZ)
    return sent


# --------------------------------------------------------------------------- the reader on its own


def test_serial_reader_on_a_pty_survives_close_and_reopen(tmp_path: Path) -> None:
    link = tmp_path / "ttyS300"
    port = Pty(link)
    got: list[tuple[int, float]] = []
    lock = threading.Lock()

    def on_telegram(tel: s300.S300Telegram, stamp: float) -> None:
        with lock:
            got.append((tel.scan, stamp))

    rng = np.random.default_rng(1)
    reader = SerialReader(str(link), on_telegram, min_backoff_s=0.02, max_backoff_s=0.2).start()
    try:
        _wait(lambda: reader.connected, 10, "first connection")
        t_before = time.time()
        sent = _send_at_scanner_rate(port, rng, range(0, 12))
        _wait(lambda: len(got) == 12, 10, "first batch")
        port.write(s300.encode_telegram(_words(rng), scan=999)[:400])  # cut off mid-telegram by the close
        time.sleep(0.2)
        port.close()
        _wait(lambda: not reader.connected, 10, "the reader to notice the closed port")
        time.sleep(0.3)  # the port is gone for a while: open attempts fail and back off
        port = Pty(link)
        _wait(lambda: reader.connected and reader.reconnects == 1, 10, "reconnection")
        sent += _send_at_scanner_rate(port, rng, range(12, 24))
        _wait(lambda: len(got) == 24, 10, "second batch")
    finally:
        reader.stop()
        port.close()
    assert [k for k, _ in got] == sent  # every intact telegram, in order, nothing else
    c = reader.counters()
    assert c["reconnects"] == 1 and c["telegrams"] == 24 and c["crc_errors"] == 6
    assert reader.open_failures >= 1
    # stamps: host arrival corrected for 1108 bytes at 500 kBd (≈ 22 ms), so never later than now
    stamps = np.array([s for _, s in got])
    assert stamps[0] >= t_before - 1.0 and np.all(stamps <= time.time())
    assert np.all(np.diff(stamps) > 0)


def _wait(pred: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        time.sleep(0.01)


def test_telegrams_written_before_the_port_is_opened_are_not_discarded(tmp_path: Path) -> None:
    """The simulator may write frame 0 before the driver has opened the pty (pyserial would flush it)."""
    link = tmp_path / "tty"
    port = Pty(link)
    rng = np.random.default_rng(5)
    for k in range(3):
        port.write(s300.encode_telegram(_words(rng), scan=k))
    got: list[int] = []
    reader = SerialReader(str(link), lambda t, _s: got.append(t.scan)).start()
    try:
        _wait(lambda: len(got) == 3, 10, "the telegrams written before opening")
    finally:
        reader.stop()
        port.close()
    # they waited in the queue: stale, but delivered (2 when one read took all three, 1 when a loaded
    # machine split them over two reads)
    assert got == [0, 1, 2] and 1 <= reader.stale <= 2


def test_stale_telegrams_are_counted_and_still_delivered() -> None:
    got: list[tuple[int, float]] = []
    reader = SerialReader("/nonexistent", lambda t, s: got.append((t.scan, s)), baud=500_000)
    rng = np.random.default_rng(2)
    tels = [s300.encode_telegram(_words(rng), scan=k) for k in range(3)]
    # the host fell behind: three telegrams (and half of a fourth) are waiting when it reads at t = 100 s
    reader.process(b"".join(tels) + tels[0][:500], 100.0)
    assert [k for k, _ in got] == [0, 1, 2] and reader.stale == 2
    # stamps: the start of each telegram on the line, 10 bits per byte at 500 kBd, counted back from 100 s
    tau = 10 / 500_000
    ends = 100.0 - 500 * tau - np.array([2, 1, 0]) * len(tels[0]) * tau
    np.testing.assert_allclose([s for _, s in got], ends - len(tels[0]) * tau)
    reader.process(tels[0][500:], 101.0)  # completes the fourth: one telegram, not stale
    assert len(got) == 4 and reader.stale == 2
    assert got[3][1] == pytest.approx(101.0 - len(tels[0]) * tau)


# --------------------------------------------------------------------------- `artrack driver --serial`


def _last_stats(bus: Collector) -> schema.Stats | None:
    stats = bus.of("stats")
    return stats[-1] if stats else None  # type: ignore[return-value]


def test_driver_process_reconnects_and_loses_no_intact_telegram(router: Router, bus: Collector,
                                                                 zenoh_client: zenoh.Session,
                                                                 tmp_path: Path) -> None:
    link = tmp_path / "ttyS300"
    port = Pty(link)
    proc = driver(router, "--serial", str(link), "--clock", "scan", "--set", f"scanner.rate_hz={RATE_HZ}")
    rng = np.random.default_rng(3)
    try:
        def stats_say(**want: object) -> Callable[[], bool]:
            def ok() -> bool:
                s = _last_stats(bus)
                return s is not None and all(s.extra.get(k) == v for k, v in want.items())
            return ok

        bus.wait(stats_say(connected=True, reconnects=0), 20, "the driver to open the port")
        sent = _send_at_scanner_rate(port, rng, range(100, 115))
        bus.wait(lambda: len(bus.of("scan")) == 15, 10, "the first 15 scans")
        port.close()  # the cable is pulled
        bus.wait(stats_say(connected=False), 10, "stats to report the lost port")
        alive = list(zenoh_client.liveliness().get(keys.alive_key("artrack", ROBOT, "driver"), timeout=2.0))
        assert alive, "the driver must stay alive while the port is gone"
        time.sleep(0.5)
        port = Pty(link)  # plugged back in
        bus.wait(stats_say(connected=True, reconnects=1), 10, "the driver to reconnect")
        sent += _send_at_scanner_rate(port, rng, range(115, 130))
        bus.wait(lambda: len(bus.of("scan")) == 30, 10, "the second 15 scans")
        bus.wait(stats_say(telegrams=30), 5, "stats to count 30 telegrams")
        assert proc.poll() is None
    finally:
        router.stop("driver")
        port.close()
    scans: list[schema.Scan] = bus.of("scan")  # type: ignore[assignment]
    assert [s.scan_number for s in scans] == sent
    assert [s.seq for s in scans] == list(range(30))
    assert [s.stamp for s in scans] == pytest.approx([k / RATE_HZ for k in sent])
    assert all(s.ranges.shape == (361,) and s.flags is not None for s in scans)
    final = _last_stats(bus)
    assert final is not None and final.extra["crc_errors"] == 7 and final.extra["reconnects"] == 1


# --------------------------------------------------------------------------- file sources


def test_replay_of_mit_csail_publishes_odometry_then_scan_in_order(router: Router, bus: Collector) -> None:
    path = need_data("mit-csail.clf.gz")
    proc = driver(router, "--recording", str(path), "--speed", "fast")
    try:
        assert proc.wait(timeout=90) == 0, router.tail("driver")
        bus.wait(lambda: len(bus.of("scan")) == 1988, 20, "1988 scans")
    finally:
        router.stop("driver")
    with bus.cond:
        data = [(k.rsplit("/", 1)[-1], m) for k, m in bus.items if not k.endswith("/stats")]
    assert len(data) == 2 * 1988
    # odometry of each scan arrives right before the scan of the same stamp
    assert [t for t, _ in data] == ["odom", "scan"] * 1988
    odoms = [m for t, m in data if t == "odom"]
    scans = [m for t, m in data if t == "scan"]
    assert [m.seq for m in scans] == list(range(1988)) and [m.seq for m in odoms] == list(range(1988))
    assert all(o.stamp == s.stamp for o, s in zip(odoms, scans, strict=True))
    stamps = np.array([s.stamp for s in scans])
    assert np.all(np.diff(stamps) > 0)
    s0, o0 = scans[0], odoms[0]
    assert isinstance(s0, schema.Scan) and isinstance(o0, schema.Odom)
    assert s0.ranges.shape == (361,) and s0.odom is not None
    assert (o0.x, o0.y, o0.theta) == pytest.approx((576.536523, 0.106594, -2.255213))
    np.testing.assert_allclose(s0.odom, [o0.x, o0.y, o0.theta])


def test_capture_replay_with_scan_clock(router: Router, bus: Collector, tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    stream = bytearray()
    for k in range(20):
        stream += rng.integers(0, 256, 30, dtype=np.uint8).tobytes()
        stream += s300.encode_telegram(_words(rng), protocol=("1.02", "1.03")[k % 2], scan=40 + 2 * k)
    cap = tmp_path / "cap.bin"
    cap.write_bytes(bytes(stream))
    proc = driver(router, "--capture", str(cap), "--speed", "fast", "--clock", "scan",
                  "--set", "scanner.rate_hz=25", "--set", "scanner.fov_deg=270", "--set", "scanner.max_range_m=81.91")
    try:
        assert proc.wait(timeout=60) == 0
        bus.wait(lambda: len(bus.of("scan")) == 20, 10, "20 scans")
    finally:
        router.stop("driver")
    scans: list[schema.Scan] = bus.of("scan")  # type: ignore[assignment]
    assert [s.scan_number for s in scans] == [40 + 2 * k for k in range(20)]
    assert [s.stamp for s in scans] == pytest.approx([(40 + 2 * k) / 25 for k in range(20)])
    assert scans[0].ranges.shape == (541,)


def test_lockstep_waits_for_the_tracker_and_for_tracks_of_each_scan(router: Router, bus: Collector,
                                                                    zenoh_client: zenoh.Session) -> None:
    path = need_data("tamu_example3.npz")  # 71 scans
    proc = driver(router, "--recording", str(path), "--speed", "fast", "--lockstep")
    arrived: dict[int, float] = {}
    answered: dict[int, float] = {}
    todo: queue.Queue[schema.Scan | None] = queue.Queue()
    publisher = zenoh_client.declare_publisher(keys.key("artrack", ROBOT, *keys.TRACKS))

    def on_scan(sample: zenoh.Sample) -> None:
        scan = schema.decode(sample.payload.to_bytes(), schema.Scan)
        arrived[scan.seq] = time.monotonic()
        todo.put(scan)

    def tracker() -> None:  # a stand-in tracker that takes 20 ms per scan
        while (scan := todo.get()) is not None:
            time.sleep(0.02)
            answered[scan.seq] = time.monotonic()
            publisher.put(schema.encode(schema.Tracks(
                robot=ROBOT, seq=scan.seq, stamp=scan.stamp, scan_seq=scan.seq, pose=np.zeros(3),
                ids=np.zeros(0, np.int32), state=np.zeros((0, 5)), cov=np.zeros((0, 5, 5)), mu=np.zeros((0, 2)),
                category=np.zeros(0, np.int32), confirmed=np.zeros(0, bool))))

    worker = threading.Thread(target=tracker, daemon=True)
    worker.start()
    sub = zenoh_client.declare_subscriber(keys.key("artrack", ROBOT, *keys.SCAN), on_scan)
    try:
        bus.wait(lambda: bool(bus.of("stats")), 20, "the driver to run")
        time.sleep(0.5)
        assert bus.of("scan") == [], "no scan before the tracker is alive"
        token = zenoh_client.liveliness().declare_token(keys.alive_key("artrack", ROBOT, "tracker"))
        assert proc.wait(timeout=60) == 0
        token.undeclare()
        bus.wait(lambda: len(bus.of("scan")) == 71, 10, "71 scans")
    finally:
        router.stop("driver")
        todo.put(None)
        worker.join(5)
        sub.undeclare()
    assert [m.seq for m in bus.of("scan")] == list(range(71))
    # scan k+1 was published only after the Tracks of scan k
    assert all(arrived[k + 1] > answered[k] for k in range(70))
    stats = _last_stats(bus)
    assert stats is not None and stats.extra["lockstep_timeouts"] == 0
