"""Serial faults through a real pseudo-terminal (issue 11): bursts of random bytes, flipped bits, telegrams
cut in half and the port vanishing and coming back, read by the real SerialReader and by the real
`artrack driver --serial` process on a real router.

The oracle for the counters is the pure decoder fed the same bytes, session by session (a session ends
when the port vanishes: the reader flushes what it holds). Independently of it: every intact telegram
is delivered, in order, with its readings unchanged, nothing corrupted is ever delivered, every data
corruption is at least one CRC error and every byte of noise is a skipped byte.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common import schema
from services.driver import s300
from services.driver.serial_reader import SerialReader
from tests.conftest import Router
from tests.fault import Collector, Pty, wait_for

N_READINGS = 541  # an S300 telegram at 0.5°
KINDS = ("clean", "burst", "zeros", "flip", "flip_data", "cut")


@dataclass
class Session:
    """The bytes written while the port exists, in writes; which telegrams in it are intact."""

    chunks: list[bytes] = field(default_factory=list)
    intact: list[int] = field(default_factory=list)


@dataclass
class FaultStream:
    sessions: list[Session]
    words: dict[int, np.ndarray]  # scan number -> readings, for every telegram written intact
    noise_bytes: int = 0  # bytes of bursts that belong to no telegram
    data_flips: int = 0  # telegrams with one bit flipped among their readings
    kinds: dict[str, int] = field(default_factory=dict)

    @property
    def intact(self) -> list[int]:
        return [k for s in self.sessions for k in s.intact]


def _words(rng: np.random.Generator) -> np.ndarray:
    return rng.integers(0, 0x2000, N_READINGS).astype(np.uint16)


def fault_stream(seed: int, n: int, vanish_after: tuple[int, ...] = ()) -> FaultStream:
    """``n`` telegrams, each with one fault drawn at random (or none); the port vanishes after the
    telegram numbers in ``vanish_after``, the last write before it being half a telegram."""
    rng = np.random.default_rng(seed)
    fs = FaultStream(sessions=[Session()], words={}, kinds=dict.fromkeys(KINDS, 0))
    for k in range(n):
        s = fs.sessions[-1]
        words = _words(rng)
        protocol = ("1.02", "1.03")[int(rng.integers(2))]
        tel = s300.encode_telegram(words, protocol=protocol, scan=k, telegram=k & 0xFFFF, status=k & 0xFF)
        kind = KINDS[int(rng.integers(len(KINDS)))]
        fs.kinds[kind] += 1
        if kind == "burst":  # line noise before an intact telegram
            noise = rng.integers(0, 256, int(rng.integers(1, 400)), dtype=np.uint8).tobytes()
            s.chunks.append(noise)
            fs.noise_bytes += len(noise)
        elif kind == "zeros":  # a run of zeros looks like the start of many telegrams
            s.chunks.append(bytes(int(rng.integers(1, 40))))
            fs.noise_bytes += len(s.chunks[-1])
        if kind in ("clean", "burst", "zeros"):
            s.chunks.append(tel)
            s.intact.append(k)
            fs.words[k] = words
        elif kind == "flip":  # one bit anywhere in the telegram, header and CRC included
            bad = bytearray(tel)
            pos = int(rng.integers(len(bad)))
            bad[pos] ^= 1 << int(rng.integers(8))
            s.chunks.append(bytes(bad))
        elif kind == "flip_data":  # one bit in the readings: the header is right, only the CRC can tell
            bad = bytearray(tel)
            pos = int(rng.integers(s300.HEADER_BYTES, len(bad) - s300.CRC_BYTES))
            bad[pos] ^= 1 << int(rng.integers(8))
            s.chunks.append(bytes(bad))
            fs.data_flips += 1
        else:  # cut in half: the rest never comes
            s.chunks.append(tel[: len(tel) // 2])
        if k in vanish_after:
            s.chunks.append(s300.encode_telegram(_words(rng), scan=10_000 + k)[:500])  # cut by the vanishing
            fs.sessions.append(Session())
    # end with intact telegrams, so that nothing of the last session waits for bytes that never come
    s = fs.sessions[-1]
    for k in range(n, n + 3):
        words = _words(rng)
        s.chunks.append(s300.encode_telegram(words, scan=k, telegram=k))
        s.intact.append(k)
        fs.words[k] = words
    return fs


@dataclass
class Expected:
    """What the pure decoder makes of the stream: per session the telegrams before and at the flush."""

    fed: list[list[int]]
    flushed: list[list[int]]
    pending: list[int]
    counters: dict[str, int]


def decode_offline(fs: FaultStream) -> Expected:
    dec = s300.TelegramDecoder()
    fed, flushed, pending = [], [], []
    for i, s in enumerate(fs.sessions):
        got = []
        for c in s.chunks:
            got += [t.scan for t in dec.feed(c)]
        fed.append(got)
        pending.append(dec.pending)
        last = i == len(fs.sessions) - 1
        flushed.append([t.scan for t in dec.flush()] if not last else [])
    return Expected(fed, flushed, pending, dec.counters())


def test_the_stream_exercises_every_fault() -> None:
    """The generator itself: every kind of fault occurs, and it is not a stream that decodes cleanly."""
    fs = fault_stream(11, 240, vanish_after=(80, 160))
    assert min(fs.kinds.values()) >= 20 and len(fs.sessions) == 3
    exp = decode_offline(fs)
    assert [k for a, b in zip(exp.fed, exp.flushed, strict=True) for k in a + b] == fs.intact
    assert exp.counters["crc_errors"] >= fs.data_flips + fs.kinds["cut"] // 2
    assert exp.counters["skipped_bytes"] >= fs.noise_bytes


# --------------------------------------------------------------------------- the reader on a real pty


def test_serial_reader_recovers_every_intact_telegram_through_faults(tmp_path: Path) -> None:
    fs = fault_stream(3, 240, vanish_after=(80, 160))
    exp = decode_offline(fs)
    link = tmp_path / "ttyS300"
    port = Pty(link)
    got: list[s300.S300Telegram] = []
    lock = threading.Lock()

    def on_telegram(tel: s300.S300Telegram, _stamp: float) -> None:
        with lock:
            got.append(tel)

    reader = SerialReader(str(link), on_telegram, min_backoff_s=0.02, max_backoff_s=0.2).start()
    try:
        wait_for(lambda: reader.connected, 10, "the first connection")
        delivered = 0
        for i, s in enumerate(fs.sessions):
            for c in s.chunks:
                port.write(c)
            delivered += len(exp.fed[i])
            # everything written is read: the same telegrams as offline and the same bytes held back
            wait_for(lambda d=delivered, p=exp.pending[i]: len(got) == d and reader.decoder.pending == p,
                     10, f"session {i} to be read")
            if i < len(fs.sessions) - 1:
                port.close()  # the port vanishes with half a telegram in the reader
                wait_for(lambda: not reader.connected, 10, "the reader to notice the lost port")
                delivered += len(exp.flushed[i])
                port = Pty(link)
                wait_for(lambda n=i + 1: reader.connected and reader.reconnects == n, 10, "reconnection")
    finally:
        reader.stop()
        port.close()
    assert [t.scan for t in got] == fs.intact  # every intact telegram, in order, and nothing else
    for t in got:
        np.testing.assert_array_equal(t.words, fs.words[t.scan])
    c = reader.counters()
    assert c["reconnects"] == 2 and c["telegrams"] == len(fs.intact)
    assert {k: c[k] for k in exp.counters} == exp.counters
    assert c["crc_errors"] >= fs.data_flips and c["skipped_bytes"] >= fs.noise_bytes


def test_serial_reader_on_a_pty_does_not_hold_telegrams_back_behind_a_fake_size_word(tmp_path: Path) -> None:
    """A bit error in the size word of scan 2 (it announces 4,106 bytes): through a real pty and pyserial,
    scan 3 is delivered as soon as it is written, before anything more comes (before: held until the fake
    length had arrived, i.e. with scan 5, 160 ms late at 12.5 Hz, and stamped +116 ms with the host clock),
    and stamped after scan 1 by at least the 160 ms that passed between the two writes."""
    rng = np.random.default_rng(5)
    tels = [s300.encode_telegram(_words(rng), scan=k, telegram=k) for k in range(6)]
    bad = bytearray(tels[2])
    bad[6:8] = (2046).to_bytes(2, "big")
    tels[2] = bytes(bad)
    link = tmp_path / "ttyS300"
    port = Pty(link)
    got: list[tuple[int, float, float]] = []  # scan, stamp, when delivered

    def on_telegram(tel: s300.S300Telegram, stamp: float) -> None:
        got.append((tel.scan, stamp, time.time()))

    reader = SerialReader(str(link), on_telegram, min_backoff_s=0.02, max_backoff_s=0.2).start()
    try:
        wait_for(lambda: reader.connected, 10, "the connection")
        written = {}
        for k in range(4):  # scans 0 .. 3, 80 ms apart, then nothing
            written[k] = time.time()
            port.write(tels[k])
            if k == 1:
                wait_for(lambda: len(got) == 2, 10, "scans 0 and 1")
                time.sleep(0.16)  # scan 2 (the bad one) and 3 follow 160 ms after scan 1
        wait_for(lambda: [k for k, _, _ in got] == [0, 1, 3], 5, "scan 3 without more bytes behind it")
        assert reader.decoder.crc_errors == 1 and reader.decoder.pending == 0
        for k in (4, 5):
            port.write(tels[k])
        wait_for(lambda: [k for k, _, _ in got] == [0, 1, 3, 4, 5], 10, "scans 4 and 5")
    finally:
        reader.stop()
        port.close()
    stamps = {k: stamp for k, stamp, _ in got}
    assert stamps[3] - stamps[1] >= 0.16 - 0.005  # each stamped by its own bytes, not chained back
    assert written[3] - 0.03 < stamps[3] < written[3] + 1.0
    c = reader.counters()
    assert c["telegrams"] == 5 and c["crc_errors"] == 1
    assert c["skipped_bytes"] == len(tels[2])


# --------------------------------------------------------------------------- the driver process


ROBOT = "faultserial"


@pytest.fixture
def bus(router: Router, zenoh_client: zenoh.Session):  # type: ignore[no-untyped-def]
    c = Collector(zenoh_client, f"artrack/{ROBOT}/**", {"scan": schema.Scan, "stats": schema.Stats})
    yield c
    c.close()


def _driver_stats(bus: Collector) -> dict[str, object]:
    st = bus.last_stats("driver")
    return dict(st.extra) if st is not None else {}


def test_driver_process_recovers_reconnects_and_counts_every_error(router: Router, bus: Collector,
                                                                  tmp_path: Path) -> None:
    fs = fault_stream(7, 150, vanish_after=(75,))
    exp = decode_offline(fs)
    link = tmp_path / "ttyS300"
    port = Pty(link)
    proc = router.start("driver", "driver", "--robot", ROBOT, "--serial", str(link), "--clock", "scan")
    try:
        bus.wait(lambda: _driver_stats(bus).get("connected") is True, 20, "the driver to open the port")
        for i, s in enumerate(fs.sessions):
            for c in s.chunks:
                port.write(c)
            want = sum(map(len, exp.fed[: i + 1])) + sum(map(len, exp.flushed[:i]))
            bus.wait(lambda w=want: len(bus.of("driver/scan")) == w, 20, f"the scans of session {i}")
            if i < len(fs.sessions) - 1:
                bus.wait(lambda w=want: _driver_stats(bus).get("telegrams") == w, 10, "the stats to catch up")
                port.close()  # the port vanishes with half a telegram in the driver
                bus.wait(lambda: _driver_stats(bus).get("connected") is False, 15, "the driver to notice")
                port = Pty(link)
                bus.wait(lambda n=i + 1: _driver_stats(bus).get("reconnects") == n
                         and _driver_stats(bus).get("connected") is True, 15, "the driver to reconnect")
        total = len(fs.intact)
        bus.wait(lambda: _driver_stats(bus).get("telegrams") == total, 10, "the final stats")
        assert proc.poll() is None, "the driver died"
        extra = _driver_stats(bus)  # while it runs: its last stats, at shutdown, say the port is closed
    finally:
        router.stop("driver")
        port.close()
    scans = bus.of("driver/scan")
    assert [m.scan_number for m in scans] == fs.intact  # type: ignore[attr-defined]
    assert [m.seq for m in scans] == list(range(len(scans)))
    k = fs.intact[len(fs.intact) // 2]
    scan = next(m for m in scans if m.scan_number == k)  # type: ignore[attr-defined]
    assert scan.status == k & 0xFF  # type: ignore[attr-defined]
    assert extra["reconnects"] == 1 and extra["connected"] is True
    assert {name: extra[name] for name in exp.counters} == exp.counters
    assert extra["crc_errors"] >= fs.data_flips  # type: ignore[operator]
    assert extra["skipped_bytes"] >= fs.noise_bytes  # type: ignore[operator]
