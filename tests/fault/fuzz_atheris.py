"""Coverage-guided fuzzing of the S300 telegram decoder and the message decoder with atheris (issue 11).

    make fuzz            # pip install atheris, then 200,000 runs
    .venv/bin/python tests/fault/fuzz_atheris.py -atheris_runs=200000 [CORPUS_DIR]

Not collected by pytest (no ``test_`` prefix). Each input is routed by its first byte to one target:

0. ``TelegramDecoder.feed`` on raw bytes, cut into chunks at fuzzer-chosen points;
1. the same on a stream built from valid telegrams (either protocol) with fuzzer-chosen damage, so that
   the fuzzer starts from inputs that reach the CRC and length logic;
2. ``common.schema.decode`` of the raw bytes as every message type;
3. ``decode`` of a valid message of a fuzzer-chosen type with fuzzer-chosen bytes overwritten.

A finding is any exception other than ``SchemaError`` from ``decode``, any exception at all from the
telegram decoder, or a broken invariant (bytes not accounted for, a result that depends on chunking, a
decoded message that does not encode again).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import atheris  # noqa: E402

with atheris.instrument_imports():
    import msgpack  # noqa: F401
    import numpy as np

    from common import schema
    from services.driver import s300

TYPES = list(schema.MESSAGE_TYPES.values())


def _examples() -> list[bytes]:
    z = np.zeros
    return [
        schema.encode(schema.Scan(robot="r", seq=1, stamp=0.1, ranges=z(7, "<f4"), angle_min=-1.0,
                                  angle_increment=0.1, range_max=9.6, flags=z(7, "|u1"), odom=z(3))),
        schema.encode(schema.Odom(robot="r", seq=1, stamp=0.1, x=1.0, y=2.0, theta=0.3)),
        schema.encode(schema.Clusters(robot="r", seq=1, stamp=0.1, scan_seq=1, pose=z(3), points=z((3, 2)),
                                      offsets=np.array([0, 3], "<i4"), cog=z((1, 2)), features=z((1, 14)),
                                      category=z(1, "<i4"), dominant=z(1, bool), beam_span=z((1, 2), "<i4"),
                                      votes=z(1))),
        schema.encode(schema.Tracks(robot="r", seq=1, stamp=0.1, scan_seq=1, pose=z(3), ids=z(1, "<i4"),
                                    state=z((1, 5)), cov=z((1, 5, 5)), mu=z((1, 2)), category=z(1, "<i4"),
                                    confirmed=z(1, bool))),
        schema.encode(schema.Model(robot="r", seq=1, stamp=0.1, origin="r", version=1, weights=z((1, 28)),
                                   votes=z(1), origins=["r"])),
    ]


EXAMPLES = _examples()


def check_decoder(data: bytes, cuts: list[int]) -> None:
    dec = s300.TelegramDecoder()
    got: list[s300.S300Telegram] = []
    prev = 0
    for c in sorted(min(max(c, 0), len(data)) for c in cuts) + [len(data)]:
        got += dec.feed(data[prev:c])
        prev = max(prev, c)
    if sum(t.length for t in got) + dec.skipped_bytes + dec.pending != len(data):
        raise AssertionError("bytes not accounted for after feed")
    got += dec.flush()
    if sum(t.length for t in got) + dec.skipped_bytes != len(data) or dec.pending:
        raise AssertionError("bytes not accounted for after flush")
    whole, counters = s300.decode_bytes(data)
    if [(t.scan, t.length) for t in whole] != [(t.scan, t.length) for t in got] or counters != dec.counters():
        raise AssertionError("the result depends on how the bytes were chunked")


def telegram_stream(fdp: atheris.FuzzedDataProvider) -> bytes:
    parts = []
    for _ in range(fdp.ConsumeIntInRange(1, 4)):
        n = fdp.ConsumeIntInRange(0, 50)
        words = np.frombuffer(fdp.ConsumeBytes(2 * n).ljust(2 * n, b"\0"), "<u2")
        tel = bytearray(s300.encode_telegram(words, protocol=("1.02", "1.03")[fdp.ConsumeIntInRange(0, 1)],
                                             scan=fdp.ConsumeIntInRange(0, 2**32 - 1)))
        for _ in range(fdp.ConsumeIntInRange(0, 3)):
            tel[fdp.ConsumeIntInRange(0, len(tel) - 1)] = fdp.ConsumeIntInRange(0, 255)
        cut = fdp.ConsumeIntInRange(0, len(tel))
        parts.append(bytes(tel[:cut]) + fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 40)))
    return b"".join(parts)


def check_message(payload: bytes) -> None:
    for cls in TYPES:
        try:
            msg = schema.decode(payload, cls)
        except schema.SchemaError:
            continue
        schema.encode(msg)  # anything accepted must be a valid message


def TestOneInput(data: bytes) -> None:  # noqa: N802 (atheris' name)
    fdp = atheris.FuzzedDataProvider(data)
    target = fdp.ConsumeIntInRange(0, 3)
    if target == 0:
        cuts = [fdp.ConsumeIntInRange(0, 4096) for _ in range(fdp.ConsumeIntInRange(0, 4))]
        check_decoder(fdp.ConsumeBytes(fdp.remaining_bytes()), cuts)
    elif target == 1:
        cuts = [fdp.ConsumeIntInRange(0, 4096) for _ in range(fdp.ConsumeIntInRange(0, 4))]
        check_decoder(telegram_stream(fdp), cuts)
    elif target == 2:
        check_message(fdp.ConsumeBytes(fdp.remaining_bytes()))
    else:
        b = bytearray(EXAMPLES[fdp.ConsumeIntInRange(0, len(EXAMPLES) - 1)])
        for _ in range(fdp.ConsumeIntInRange(1, 4)):
            at = fdp.ConsumeIntInRange(0, len(b) - 1)
            junk = fdp.ConsumeBytes(fdp.ConsumeIntInRange(1, 8))
            b[at:at + len(junk)] = junk
        check_message(bytes(b))


def main() -> None:
    atheris.Setup(sys.argv, TestOneInput)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
