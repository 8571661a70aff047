"""SICK S300 continuous data output: the telegram codec (pure: bytes in, telegrams out).

Layout of one telegram (byte offsets; see the S300 / S3000 "telegram listing"):

====== ======= ===============================================================================
offset size    content
====== ======= ===============================================================================
0      4       ``00 00 00 00`` (start of telegram)
4      2       data block number (``00 00`` for the continuous output), big-endian
6      2       telegram size in 16-bit words, **big-endian**
8      1       coordination flag ``FF``
9      1       device address (``07`` by default)
10     2       protocol version, little-endian: ``02 01`` = 1.02, ``03 01`` = 1.03
12     2       status (u16 LE)
14     4       scan number (u32 LE)
18     2       telegram number (u16 LE)
20     2       block id ``BB BB``
22     2       field id ``11 11`` (measurement data)
24     2·n     readings, u16 LE: bits 0–12 distance in cm, bit 13 reflector, bits 14–15 field flags
24+2n  2       CRC-16/CCITT-FALSE over bytes 4 … 23+2n, low byte first
====== ======= ===============================================================================

The total length follows from the size word and the protocol: 1.02 is ``2·size + 4``; 1.03 is
``2·size + 14`` (field set configured) or ``2·size + 8``. The decoder tries the candidates of the
announced version and lets the CRC decide; the number of readings n comes from the length (S300: 541,
S3000: 381 or 761), nothing is hard-coded.

Resynchronisation: the decoder searches for the start pattern and steps one byte past any candidate that
fails (bad flag, bad version, implausible size, CRC mismatch), so every intact telegram after garbage, a
truncated telegram or a corrupted one is recovered. A candidate whose announced length has not arrived yet
(a bit error in its size word can announce up to 4 kB: 80 ms of the line, the next telegrams) is fake as
soon as a later start pattern inside it begins a complete telegram with a valid CRC: it is dropped then and
counted as a CRC error (its CRC could not hold either), and the telegram found is decoded at once, not
after the fake length has arrived. (Only a valid telegram embedded in the readings of a genuine one, a
one-in-2^16 CRC match on a crafted header, could be taken for it.) The counters and telegrams are the same
however the bytes are cut into feeds. The CRC is ``binascii.crc_hqx`` (the same polynomial
0x1021, non-reflected, computed in C) started at 0xFFFF, which is exactly CRC-16/CCITT-FALSE.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

#: Start of every telegram (4 zero bytes) and the coordination flag at offset 8.
SYNC = b"\x00\x00\x00\x00"
COORDINATION_FLAG = 0xFF
HEADER_BYTES = 24  # bytes 0..23: up to and including the field id
CRC_BYTES = 2
PROTOCOLS = {b"\x02\x01": "1.02", b"\x03\x01": "1.03"}
VERSION_BYTES = {v: k for k, v in PROTOCOLS.items()}
BLOCK_ID = b"\xbb\xbb"
FIELD_ID = b"\x11\x11"
#: Upper bound on readings in one telegram (S3000 at 0.25° sends 1081); larger sizes are fake headers.
MAX_READINGS = 2048
#: The standby telegram: every reading is 0x4004.
STANDBY_WORD = 0x4004
DISTANCE_MASK = 0x1FFF

_HEADER = struct.Struct(">HHBB2sHIH2s2s")  # block, size (BE) ... then LE fields unpacked separately
_LE_FIELDS = struct.Struct("<HIH")  # status, scan, telegram


def crc16_ccitt(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: polynomial 0x1021, init 0xFFFF, no reflection, no final xor.
    ``crc16_ccitt(b"123456789") == 0x29B1`` (the standard check value)."""
    return binascii.crc_hqx(data, 0xFFFF)


def telegram_lengths(protocol: str, size_words: int) -> tuple[int, ...]:
    """Candidate total lengths in bytes (including the 4 sync bytes and the CRC) for a size word."""
    if protocol == "1.02":
        return (2 * size_words + 4,)
    return (2 * size_words + 14, 2 * size_words + 8)


@dataclass
class S300Telegram:
    """One decoded measurement telegram. ``words`` are the raw readings in the order sent."""

    protocol: str
    block: int
    size_words: int
    address: int
    status: int
    scan: int
    telegram: int
    words: NDArray[np.uint16] = field(repr=False)
    #: Length on the wire in bytes (sync to CRC), used to correct arrival stamps for transmission time.
    length: int = 0
    #: Where it starts in the decoder's input: bytes fed before its first byte (the reader stamps it by the
    #: arrival of its own last byte, ``TelegramDecoder.fed`` - ``offset`` - ``length`` bytes before the end).
    offset: int = 0

    @property
    def n(self) -> int:
        return int(self.words.shape[0])

    @property
    def ranges_m(self) -> NDArray[np.float64]:
        """Distances in metres (bits 0–12 are centimetres), every beam in the order sent."""
        return (self.words & DISTANCE_MASK).astype(np.float64) / 100.0

    @property
    def flags(self) -> NDArray[np.uint8]:
        """Per-beam bits 13–15: bit 0 reflector, bits 1–2 the field flags."""
        return ((self.words >> 13) & 0x7).astype(np.uint8)

    @property
    def standby(self) -> bool:
        """The scanner is in standby: every reading is 0x4004."""
        return bool(self.words.size) and bool(np.all(self.words == STANDBY_WORD))


def encode_telegram(words: NDArray[np.uint16] | list[int], *, protocol: str = "1.03", scan: int = 0,
                    telegram: int = 0, status: int = 0, address: int = 7, block: int = 0) -> bytes:
    """Encode readings as one S300 telegram. For 1.03 the size follows the ``2·size + 14`` convention
    (field set configured), the form the scanner sends by default."""
    if protocol not in VERSION_BYTES:
        raise ValueError(f"protocol must be '1.02' or '1.03', got {protocol!r}")
    w = np.asarray(words)
    if w.ndim != 1 or (w.size and (int(w.min()) < 0 or int(w.max()) > 0xFFFF)):
        raise ValueError("words must be a 1-D sequence of u16 values")
    n = int(w.shape[0])
    total = HEADER_BYTES + 2 * n + CRC_BYTES
    size = (total - 4) // 2 if protocol == "1.02" else (total - 14) // 2
    body = (struct.pack(">HH", block, size) + bytes((COORDINATION_FLAG, address)) + VERSION_BYTES[protocol]
            + _LE_FIELDS.pack(status, scan, telegram) + BLOCK_ID + FIELD_ID + w.astype("<u2").tobytes())
    return SYNC + body + struct.pack("<H", crc16_ccitt(body))


class TelegramDecoder:
    """Incremental decoder: :meth:`feed` bytes as they arrive, get the complete telegrams back.

    Bytes that could still be the start of a telegram are kept across calls. Counters:
    ``telegrams`` (decoded), ``crc_errors`` (plausible headers whose every candidate length failed the
    CRC) and ``skipped_bytes`` (bytes discarded as not belonging to any intact telegram)."""

    def __init__(self, *, max_readings: int = MAX_READINGS) -> None:
        self.max_readings = max_readings
        self._buf = bytearray()
        self._need = 0  # bytes the buffer must hold before a pending candidate can be checked
        self._pending_total = 0
        self._consumed = 0  # stream offset of buf[0]: bytes decoded or skipped so far
        # the look-ahead inside the candidate waiting for its length (stream offsets; _telegram_inside)
        self._inside_of = -1  # the candidate's offset
        self._inside_from = 0  # later start patterns from here on are still to be looked at
        self._inside_waiting: list[int] = []  # start patterns inside it that wait for bytes themselves
        self._inside_found = False
        self.telegrams = 0
        self.crc_errors = 0
        self.skipped_bytes = 0

    @property
    def pending(self) -> int:
        """Bytes held back waiting for more input."""
        return len(self._buf)

    @property
    def fed(self) -> int:
        """Bytes fed so far (the stream offset just past the last byte fed)."""
        return self._consumed + len(self._buf)

    def counters(self) -> dict[str, int]:
        return {"telegrams": self.telegrams, "crc_errors": self.crc_errors,
                "skipped_bytes": self.skipped_bytes}

    def reset(self) -> None:
        """Forget the held-back bytes (e.g. after the port was reopened); they count as skipped."""
        self.skipped_bytes += len(self._buf)
        self._consumed += len(self._buf)
        self._buf.clear()
        self._need = 0
        self._inside_of = -1

    def flush(self) -> list[S300Telegram]:
        """End of input: decode what the held-back bytes still contain, with no more bytes to come (a
        header announcing more bytes than are left is then a fake), and drop the rest as skipped."""
        out = self._scan(final=True)
        self.reset()
        return out

    def feed(self, data: bytes | bytearray | memoryview) -> list[S300Telegram]:
        self._buf += data
        if len(self._buf) < self._need and not self._telegram_inside(self._buf, 0, len(self._buf)):
            return []  # a telegram is under way: nothing to decide before it is complete, or shown fake
        return self._scan(final=False)

    def _scan(self, final: bool) -> list[S300Telegram]:
        buf = self._buf
        self._need = 0
        out: list[S300Telegram] = []
        pos = 0  # everything before pos is consumed (decoded or skipped)
        end = len(buf)
        while True:
            start = buf.find(SYNC, pos)
            if start < 0:
                # keep up to 3 trailing bytes: they may be the first bytes of the next sync pattern
                keep = max(pos, end - (len(SYNC) - 1))
                self.skipped_bytes += keep - pos
                pos = keep
                break
            self.skipped_bytes += start - pos
            pos = start
            if end - start < HEADER_BYTES:
                if final:
                    self.skipped_bytes += end - start
                    pos = end
                break  # wait for the rest of the header
            result = self._try_decode(buf, start, end)
            if result is None and self._telegram_inside(buf, start, end):
                self.crc_errors += 1  # a fake length (module docstring): its CRC could not hold
                result = False
            elif result is None and not final:  # need more bytes for a plausible candidate
                self._need = self._pending_total  # the shortest candidate; buf will start at `start`
                break
            if isinstance(result, S300Telegram):  # None here only when final: treated as no telegram
                out.append(result)
                self.telegrams += 1
                pos = start + result.length
            else:  # not a telegram here: step one byte and search again
                self.skipped_bytes += 1
                pos = start + 1
        if pos:
            del buf[:pos]
            self._consumed += pos
        return out

    def _telegram_inside(self, buf: bytearray, start: int, end: int) -> bool:
        """Whether a later start pattern inside the candidate at ``start`` (waiting for its length) begins a
        complete telegram with a valid CRC in ``buf[:end]``. Incremental: while the same candidate waits,
        each call looks only at the bytes that came since, and again at the start patterns that were
        waiting for bytes themselves."""
        base = self._consumed
        if self._inside_of != base + start:
            self._inside_of, self._inside_from = base + start, base + start + 1
            self._inside_waiting, self._inside_found = [], False
        if self._inside_found:
            return True
        still = []
        for q in self._inside_waiting:
            r = self._try_decode(buf, q - base, end, count=False)
            if isinstance(r, S300Telegram):
                self._inside_found = True
                return True
            if r is None:
                still.append(q)
        self._inside_waiting = still
        p = buf.find(SYNC, self._inside_from - base, end)
        while p >= 0 and p + HEADER_BYTES <= end:
            r = self._try_decode(buf, p, end, count=False)
            if isinstance(r, S300Telegram):
                self._inside_found = True
                return True
            if r is None:
                self._inside_waiting.append(base + p)
            p = buf.find(SYNC, p + 1, end)
        # from a start pattern whose header is not complete yet, else from the last 3 bytes (a pattern's start)
        self._inside_from = base + (p if p >= 0 else max(self._inside_from - base, end - (len(SYNC) - 1)))
        return False

    def _try_decode(self, buf: bytearray, start: int, end: int, count: bool = True) -> S300Telegram | bool | None:
        """A telegram at ``start``; False when there is none; None when more bytes are needed. ``count``
        False: a look only (no counter or pending length changes)."""
        block, size, flag, address, version, _, _, _, block_id, field_id = _HEADER.unpack_from(buf, start + 4)
        if flag != COORDINATION_FLAG or block_id != BLOCK_ID or field_id != FIELD_ID:
            return False
        protocol = PROTOCOLS.get(version)
        if protocol is None:
            return False
        waiting = False
        crc_failed = False
        for total in telegram_lengths(protocol, size):
            n2 = total - HEADER_BYTES - CRC_BYTES
            if n2 < 0 or n2 % 2 or n2 // 2 > self.max_readings:
                continue
            if start + total > end:
                if count:
                    self._pending_total = total if not waiting else min(total, self._pending_total)
                waiting = True
                continue
            crc_end = start + total - CRC_BYTES
            sent = buf[crc_end] | (buf[crc_end + 1] << 8)
            if binascii.crc_hqx(memoryview(buf)[start + 4:crc_end], 0xFFFF) != sent:
                crc_failed = True
                continue
            status, scan, tele = _LE_FIELDS.unpack_from(buf, start + 12)
            words = np.frombuffer(buf, dtype="<u2", count=n2 // 2, offset=start + HEADER_BYTES)
            return S300Telegram(protocol=protocol, block=block, size_words=size, address=address,
                                status=status, scan=scan, telegram=tele,
                                words=words.astype(np.uint16), length=total, offset=self._consumed + start)
        if waiting:
            return None
        if crc_failed and count:
            self.crc_errors += 1
        return False


def decode_bytes(data: bytes | bytearray | memoryview) -> tuple[list[S300Telegram], dict[str, int]]:
    """Decode a complete byte stream: the telegrams and the counters (held-back tail counted skipped)."""
    dec = TelegramDecoder()
    out = dec.feed(data)
    out += dec.flush()
    return out, dec.counters()
