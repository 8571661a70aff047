"""The S300 telegram codec (issue 3): layout, CRC, both protocols, resynchronisation, properties, CLI."""

from __future__ import annotations

import importlib.util
import json
import random
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.driver import s300
from services.driver.serial_reader import SerialReader
from tests.conftest import ROOT, artrack_cmd

VEC_PATH = ROOT.parent / "shared" / "tools" / "s300vec.py"


def _s300vec():  # type: ignore[no-untyped-def]
    if not VEC_PATH.exists():
        pytest.skip(f"{VEC_PATH} not found: the shared tools folder is missing")
    spec = importlib.util.spec_from_file_location("s300vec", VEC_PATH)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _words(rng: np.random.Generator, n: int) -> np.ndarray:
    dist = rng.integers(0, 0x2000, n)
    flags = rng.choice([0, 0, 0, 1, 2, 4, 7], n)
    return (dist | (flags << 13)).astype(np.uint16)


# --------------------------------------------------------------------------- CRC and layout


def test_crc_is_ccitt_false_with_the_standard_check_value() -> None:
    assert s300.crc16_ccitt(b"123456789") == 0x29B1
    assert s300.crc16_ccitt(b"") == 0xFFFF


def test_crc_matches_sicks_printed_example_telegram() -> None:
    example = _s300vec().SICK_EXAMPLE
    assert s300.crc16_ccitt(example[4:-2]) == struct.unpack("<H", example[-2:])[0]


@pytest.mark.parametrize("protocol", ["1.02", "1.03"])
@pytest.mark.parametrize("n", [381, 541, 761])
def test_encoder_is_byte_identical_to_the_independent_encoder(protocol: str, n: int) -> None:
    vec = _s300vec()
    words = _words(np.random.default_rng(n), n)
    ours = s300.encode_telegram(words, protocol=protocol, scan=123456, telegram=789, status=0x0102)
    assert ours == vec.telegram(protocol, 123456, 789, [int(w) for w in words], status=0x0102)


@pytest.mark.parametrize("protocol", ["1.02", "1.03"])
@pytest.mark.parametrize("n", [381, 541])
def test_round_trip_both_protocols_and_sizes(protocol: str, n: int) -> None:
    words = _words(np.random.default_rng(3), n)
    raw = s300.encode_telegram(words, protocol=protocol, scan=2**32 - 1, telegram=65535, status=0x8001,
                               address=9, block=0)
    assert len(raw) == 26 + 2 * n
    size = struct.unpack(">H", raw[6:8])[0]
    assert len(raw) == (2 * size + 4 if protocol == "1.02" else 2 * size + 14)
    tels, counters = s300.decode_bytes(raw)
    assert counters == {"telegrams": 1, "crc_errors": 0, "skipped_bytes": 0}
    (t,) = tels
    assert (t.protocol, t.scan, t.telegram, t.status, t.address, t.n, t.length) == (
        protocol, 2**32 - 1, 65535, 0x8001, 9, n, len(raw))
    np.testing.assert_array_equal(t.words, words)
    np.testing.assert_array_equal(t.ranges_m, (words & 0x1FFF) / 100.0)
    np.testing.assert_array_equal(t.flags, words >> 13)
    assert t.ranges_m.dtype == np.float64
    assert not t.standby


def test_protocol_103_with_the_short_size_convention_is_decoded() -> None:
    """1.03 without a configured field set: total = 2·size + 8; the CRC picks the right candidate."""
    words = _words(np.random.default_rng(5), 541)
    raw = bytearray(s300.encode_telegram(words, protocol="1.03", scan=7))
    total = len(raw)
    raw[6:8] = struct.pack(">H", (total - 8) // 2)
    raw[-2:] = struct.pack("<H", s300.crc16_ccitt(bytes(raw[4:-2])))
    (t,), counters = s300.decode_bytes(bytes(raw))
    assert (t.protocol, t.scan, t.n, counters["crc_errors"]) == ("1.03", 7, 541, 0)


def test_readings_layout_distance_reflector_and_field_bits() -> None:
    words = np.array([0x1FFF, 0x2000 | 123, 0x4000 | 5, 0x8000 | 960, 0xE000], np.uint16)
    (t,), _ = s300.decode_bytes(s300.encode_telegram(words))
    assert t.ranges_m.tolist() == [81.91, 1.23, 0.05, 9.6, 0.0]
    assert t.flags.tolist() == [0, 1, 2, 4, 7]


def test_standby_telegram_is_detected() -> None:
    (t,), _ = s300.decode_bytes(s300.encode_telegram(np.full(541, 0x4004, np.uint16)))
    assert t.standby
    almost = np.full(541, 0x4004, np.uint16)
    almost[100] = 0x0100
    (u,), _ = s300.decode_bytes(s300.encode_telegram(almost))
    assert not u.standby


# --------------------------------------------------------------------------- resynchronisation


def _mixed_stream(seed: int) -> tuple[bytes, list[tuple[int, np.ndarray]], int]:
    """Garbage, fake headers, truncated and corrupted telegrams around intact ones.
    Returns the stream, the intact telegrams (scan, words) in order, and how many broken copies."""
    rng = np.random.default_rng(seed)
    stream = bytearray()
    intact: list[tuple[int, np.ndarray]] = []
    broken = 0
    for k in range(40):
        protocol = ("1.02", "1.03")[k % 2]
        n = (381, 541)[(k // 2) % 2]
        words = _words(rng, n)
        tel = s300.encode_telegram(words, protocol=protocol, scan=k, telegram=k)
        kind = k % 5
        if kind == 1:  # random garbage with embedded zero runs
            g = bytearray(rng.integers(0, 256, int(rng.integers(1, 400)), dtype=np.uint8).tobytes())
            g[len(g) // 2:len(g) // 2] = b"\x00" * 6
            stream += g
        elif kind == 2:  # a fake header: right start, flag and version, nonsense after it
            fake = bytearray(tel[:24])
            fake[6:8] = struct.pack(">H", 900)
            stream += fake + rng.integers(0, 256, 50, dtype=np.uint8).tobytes()
            broken += 1
        elif kind == 3:  # a truncated telegram (the line dropped out)
            stream += tel[: int(rng.integers(10, len(tel) - 3))]
            broken += 1
        elif kind == 4:  # a corrupted copy: one byte flipped anywhere after the sync
            bad = bytearray(tel)
            bad[int(rng.integers(4, len(bad)))] ^= 1 << int(rng.integers(0, 8))
            stream += bad
            broken += 1
        stream += tel
        intact.append((k, words))
    stream += s300.encode_telegram(_words(rng, 541), scan=999)[:-5]  # truncated at the very end
    return bytes(stream), intact, broken


def test_mixed_stream_recovers_every_intact_telegram_and_nothing_else() -> None:
    stream, intact, _ = _mixed_stream(11)
    tels, counters = s300.decode_bytes(stream)
    assert [t.scan for t in tels] == [k for k, _ in intact]
    for t, (_, words) in zip(tels, intact, strict=True):
        np.testing.assert_array_equal(t.words, words)
    assert counters["telegrams"] == 40
    decoded_bytes = sum(t.length for t in tels)
    assert counters["skipped_bytes"] == len(stream) - decoded_bytes  # every byte accounted for
    assert counters["crc_errors"] >= 8  # the corrupted copies at least (truncated ones may also count)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_incremental_feed_in_random_chunks_equals_one_shot_decode(seed: int) -> None:
    stream, intact, _ = _mixed_stream(20 + seed)
    rng = random.Random(seed)
    dec = s300.TelegramDecoder()
    got: list[s300.S300Telegram] = []
    i = 0
    while i < len(stream):
        k = rng.choice([1, 2, 3, 7, 64, 500, 1500, 5000])
        got += dec.feed(stream[i:i + k])
        i += k
    got += dec.flush()
    one_shot, counters = s300.decode_bytes(stream)
    assert [t.scan for t in got] == [t.scan for t in one_shot] == [k for k, _ in intact]
    assert dec.counters() == counters


def test_fake_header_announcing_more_than_is_left_does_not_swallow_the_telegram_after_it() -> None:
    tel = s300.encode_telegram(_words(np.random.default_rng(1), 381), scan=42)
    fake = bytearray(tel[:24])
    fake[6:8] = struct.pack(">H", 2000)  # claims ~4 kB, only ~800 bytes follow
    tels, _ = s300.decode_bytes(bytes(fake) + tel)
    assert [t.scan for t in tels] == [42]


def test_oversized_size_word_is_not_waited_for() -> None:
    """A header claiming more than MAX_READINGS cannot hold the stream back."""
    tel = s300.encode_telegram(_words(np.random.default_rng(2), 541), scan=5)
    fake = bytearray(tel[:24])
    fake[6:8] = b"\xff\xff"
    dec = s300.TelegramDecoder()
    assert [t.scan for t in dec.feed(bytes(fake) + tel)] == [5]  # without flush: nothing waited on
    assert dec.pending < 4


def _size_word_hit(seed: int) -> list[bytes]:
    """Eight S300 telegrams of 541 readings made by the independent encoder (s300vec, the published layout);
    a bit error in the size word of the third announces 4,106 bytes (2,040 readings) instead of 1,108."""
    vec = _s300vec()
    rng = random.Random(seed)
    tels = [vec.telegram("1.03", k, k, [rng.randrange(0, 0x2000) for _ in range(541)]) for k in range(8)]
    bad = bytearray(tels[2])
    struct.pack_into(">H", bad, 6, (24 + 2 * 2040 + 2 - 14) // 2)
    tels[2] = bytes(bad)
    return tels


def test_a_fake_size_word_holds_no_telegram_back() -> None:
    """Fed one telegram at a time, as a scanner sends them: the telegram after the one with the hit size word
    comes out of the very feed that completes it (before: scans 3 and 4 were held until the fake 4,106 bytes
    had arrived, with scan 5), and the counters are those of the whole stream decoded at once."""
    tels = _size_word_hit(0)
    dec = s300.TelegramDecoder()
    out = [[t.scan for t in dec.feed(t)] for t in tels]
    assert out == [[0], [1], [], [3], [4], [5], [6], [7]]
    _, whole = s300.decode_bytes(b"".join(tels))
    assert dec.counters() == whole == {"telegrams": 7, "crc_errors": 1, "skipped_bytes": len(tels[2])}
    # byte by byte too: each telegram with its own last byte
    dec = s300.TelegramDecoder()
    done = [(i, t.scan) for i, b in enumerate(b"".join(tels)) for t in dec.feed(bytes([b]))]
    ends = np.cumsum([len(t) for t in tels]) - 1
    assert done == [(int(ends[k]), k) for k in (0, 1, 3, 4, 5, 6, 7)]
    assert dec.counters() == whole


def test_serial_reader_stamps_the_telegrams_after_a_fake_size_word_by_their_own_arrival() -> None:
    """``--clock host``: each telegram is stamped when its first byte was sent, from the arrival of its last
    byte (SerialReader.process with the arrival times of a scanner sending every 80 ms at 500 kBd). Error
    0.00 ms on every scan (before: scans 3 and 4 +115.68 and +57.84 ms, both counted stale)."""
    tels = _size_word_hit(0)
    got: list[tuple[int, float]] = []
    reader = SerialReader("/dev/null-not-opened", lambda t, stamp: got.append((t.scan, stamp)))
    for k, t in enumerate(tels):
        reader.process(t, k * 0.080 + len(t) * 10 / 500_000)
    assert [k for k, _ in got] == [0, 1, 3, 4, 5, 6, 7]
    errors_ms = [abs(stamp - k * 0.080) * 1e3 for k, stamp in got]
    assert max(errors_ms) < 1e-6, errors_ms
    assert reader.stale == 0 and reader.decoder.crc_errors == 1
    # two telegrams in one read with 500 bytes of line noise between them: the first is stamped by its own
    # last byte, the noise counted after it (before: chained back from the second, 10 ms late)
    got.clear()
    t8, t9 = (s300.encode_telegram(np.zeros(541, np.uint16), scan=k) for k in (8, 9))
    reader.process(t8 + bytes(range(250)) * 2 + t9, 1.0)
    tau = 10 / 500_000
    assert [k for k, _ in got] == [8, 9]
    assert abs(got[0][1] - (1.0 - (len(t8) + 500 + len(t9)) * tau)) < 1e-9
    assert abs(got[1][1] - (1.0 - len(t9) * tau)) < 1e-9


# --------------------------------------------------------------------------- properties


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.binary(max_size=3000), st.lists(st.integers(1, 600), max_size=8))
def test_any_byte_stream_never_raises(data: bytes, cuts: list[int]) -> None:
    dec = s300.TelegramDecoder()
    found: list[s300.S300Telegram] = []
    i = 0
    for c in cuts:
        found += dec.feed(data[i:i + c])
        i += c
    found += dec.feed(data[i:])
    found += dec.flush()
    counts = dec.counters()
    # every byte is accounted for: part of a decoded telegram or skipped
    assert counts["skipped_bytes"] + sum(t.length for t in found) == len(data)
    assert counts["telegrams"] == len(found) and dec.pending == 0


_PIECE = st.one_of(
    st.binary(max_size=200),
    st.builds(lambda n, cut: s300.encode_telegram(np.arange(n, dtype=np.uint16), scan=10_000)[:cut],
              st.integers(0, 400), st.integers(0, 900)),  # truncated telegrams
    st.just(b"\x00\x00\x00\x00\x00\x00\x02\x28\xff\x07\x03\x01"),  # a header leading nowhere
)


@settings(max_examples=200, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(prefix=st.lists(_PIECE, max_size=4), suffix=st.lists(_PIECE, max_size=4),
       n=st.integers(0, 800), protocol=st.sampled_from(["1.02", "1.03"]), scan=st.integers(0, 2**32 - 1),
       seed=st.integers(0, 2**31), chunk=st.integers(1, 4000))
def test_a_valid_telegram_embedded_in_arbitrary_bytes_is_found(prefix: list[bytes], suffix: list[bytes], n: int,
                                                                protocol: str, scan: int, seed: int,
                                                                chunk: int) -> None:
    words = _words(np.random.default_rng(seed), n)
    tel = s300.encode_telegram(words, protocol=protocol, scan=scan, telegram=seed & 0xFFFF)
    stream = b"".join(prefix) + tel + b"".join(suffix)
    dec = s300.TelegramDecoder()
    found: list[s300.S300Telegram] = []
    for i in range(0, len(stream), chunk):
        found += dec.feed(stream[i:i + chunk])
    found += dec.flush()
    hits = [t for t in found if t.scan == scan and t.protocol == protocol and np.array_equal(t.words, words)]
    assert len(hits) == 1


# --------------------------------------------------------------------------- `artrack s300 decode`


def test_s300_decode_cli_matches_the_independent_vectors(tmp_path: Path) -> None:
    vec = _s300vec()
    vec.main(tmp_path / "vec", 3)
    res = subprocess.run(artrack_cmd("s300", "decode", str(tmp_path / "vec" / "stream.bin")), cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0
    expected = json.loads((tmp_path / "vec" / "expected.json").read_text())
    got = [json.loads(line) for line in res.stdout.splitlines() if line.strip()]
    assert len(got) == len(expected) == 60
    for g, e in zip(got, expected, strict=True):
        assert {"protocol", "scan", "telegram", "status", "ranges_m", "flags"} <= set(g)
        assert (g["protocol"], g["scan"], g["telegram"], g["ranges_m"], g["flags"]) == (
            e["protocol"], e["scan"], e["telegram"], e["ranges_m"], e["flags"])
    summary = json.loads(res.stderr.strip().splitlines()[-1])
    assert summary["telegrams"] == 60
    assert summary["crc_errors"] == 20  # 10 corrupted copies and 10 truncated ones run into the next header
    assert summary["skipped_bytes"] == len((tmp_path / "vec" / "stream.bin").read_bytes()) - sum(
        26 + 2 * len(e["ranges_m"]) for e in expected)


def test_s300_decode_cli_exits_zero_on_garbage(tmp_path: Path) -> None:
    f = tmp_path / "junk.bin"
    f.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    res = subprocess.run(artrack_cmd("s300", "decode", str(f)), cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0 and res.stdout == ""
    assert json.loads(res.stderr.strip().splitlines()[-1]) == {"telegrams": 0, "crc_errors": 0,
                                                                "skipped_bytes": 5000}
