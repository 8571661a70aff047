"""`artrack s300 decode FILE`: decode a raw byte capture of S300 telegrams (DESIGN §4).

stdout: one JSON object per valid telegram, in stream order, with ``protocol`` ("1.02"/"1.03"), ``scan``,
``telegram``, ``status``, ``ranges_m`` (every beam in metres, in the order sent), ``flags`` (per-beam bits
13–15 as ints), and also ``n``, ``standby``, ``address`` and ``block``. stderr, last line: a JSON summary
``{"telegrams", "crc_errors", "skipped_bytes"}``. The exit code is 0 even when errors were found (it is
1 only when the file cannot be read). ``FILE`` may be ``-`` for stdin.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterator
from typing import BinaryIO

import numpy as np

from services.driver.s300 import S300Telegram, TelegramDecoder, decode_bytes, encode_telegram

CHUNK_BYTES = 1 << 16


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="tool", required=True, metavar="TOOL")
    dec = sub.add_parser("decode", help="decode a raw byte capture; JSON lines on stdout, summary on stderr")
    dec.add_argument("file", metavar="FILE", help="raw bytes as read from the serial line ('-' for stdin)")


def telegram_json(tel: S300Telegram) -> dict[str, object]:
    return {"protocol": tel.protocol, "scan": tel.scan, "telegram": tel.telegram, "status": tel.status,
            "n": tel.n, "standby": tel.standby, "address": tel.address, "block": tel.block,
            "ranges_m": tel.ranges_m.tolist(), "flags": tel.flags.tolist()}


def iter_capture(f: BinaryIO, decoder: TelegramDecoder) -> Iterator[S300Telegram]:
    """Telegrams of a byte stream read in chunks (the decoder keeps the tail between chunks)."""
    while chunk := f.read(CHUNK_BYTES):
        yield from decoder.feed(chunk)
    yield from decoder.flush()


def run(args: argparse.Namespace) -> int:
    decoder = TelegramDecoder()
    try:
        f: BinaryIO = sys.stdin.buffer if args.file == "-" else open(args.file, "rb")  # noqa: SIM115
    except OSError as exc:
        print(json.dumps({"error": f"cannot open {args.file}: {exc.strerror}", **decoder.counters()}),
              file=sys.stderr)
        return 1
    out = sys.stdout
    try:
        with f:
            for tel in iter_capture(f, decoder):
                out.write(json.dumps(telegram_json(tel)) + "\n")
    except OSError as exc:
        print(json.dumps({"error": f"read failed: {exc}", **decoder.counters()}), file=sys.stderr)
        return 1
    out.flush()
    print(json.dumps(decoder.counters()), file=sys.stderr)
    return 0


def decode_rate(telegrams: int = 5000, readings: int = 541, seed: int = 0) -> float:
    """Decode speed in telegrams/s for ``readings``-reading telegrams (for `artrack bench`, stage `decode`):
    one contiguous stream, CRC check and reading extraction included."""
    rng = np.random.default_rng(seed)
    stream = b"".join(encode_telegram(rng.integers(0, 0x2000, readings).astype(np.uint16), scan=k, telegram=k)
                      for k in range(telegrams))
    t0 = time.perf_counter()
    tels, _ = decode_bytes(stream)
    dt = time.perf_counter() - t0
    if len(tels) != telegrams:
        raise RuntimeError(f"decoded {len(tels)} of {telegrams} telegrams")
    return telegrams / dt
