"""`artrack record -o run.mcap`: every artrack topic of the fleet into one MCAP file.

Layout (what `artrack eval` and `artrack replay` read): one channel per key expression (the channel
topic is the full key, e.g. ``artrack/robot1/tracker/tracks``), message encoding ``msgpack``, schema name
``artrack.<type>`` from the payload's ``type`` key (``artrack.unknown`` when it does not decode; such
payloads are still recorded), schema encoding ``""``; the data are the exact payload bytes; ``log_time``
is the receive time (ns) and ``publish_time`` the message ``stamp`` (ns) when it decodes. The recorder
is itself a service (``…/recorder/alive``, ``…/recorder/stats``). On SIGTERM/SIGINT it finishes the file
(summary, index) before exiting, so the MCAP is valid.
"""

from __future__ import annotations

import argparse
import math
import queue
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

import msgpack
import zenoh
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from common import schema
from common.errors import InputError
from common.runtime import add_common_arguments, service_from_args

MESSAGE_ENCODING = "msgpack"
UNKNOWN_SCHEMA = "artrack.unknown"


def peek(payload: bytes) -> tuple[str, int | None]:
    """(schema name, stamp in ns or None) of a payload, without full validation."""
    try:
        obj: Any = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception:  # msgpack raises many types
        return UNKNOWN_SCHEMA, None
    if not isinstance(obj, dict) or not isinstance(obj.get("type"), str) or not obj["type"]:
        return UNKNOWN_SCHEMA, None
    stamp = obj.get("stamp")
    if isinstance(stamp, int | float) and not isinstance(stamp, bool) and math.isfinite(stamp) and stamp >= 0:
        return f"artrack.{obj['type']}", int(round(float(stamp) * 1e9))
    return f"artrack.{obj['type']}", None


class McapRecorder:
    """Writes samples to MCAP with the layout above; one channel per (key, schema). Not thread-safe."""

    def __init__(self, stream: BinaryIO, *, metadata: dict[str, str] | None = None,
                 compression: CompressionType = CompressionType.ZSTD) -> None:
        self.stream = stream
        self.writer = Writer(stream, compression=compression)
        self.writer.start(profile="", library="artrack")
        if metadata:
            self.writer.add_metadata("artrack", metadata)
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._seq: dict[int, int] = {}
        self.messages = 0
        self.unknown = 0
        self.bytes = 0
        self.finished = False

    def _channel(self, topic: str, schema_name: str) -> int:
        cid = self._channels.get((topic, schema_name))
        if cid is None:
            sid = self._schemas.get(schema_name)
            if sid is None:
                sid = self._schemas[schema_name] = self.writer.register_schema(schema_name, "", b"")
            cid = self._channels[(topic, schema_name)] = self.writer.register_channel(
                topic, MESSAGE_ENCODING, sid, {})
        return cid

    def write(self, topic: str, payload: bytes, log_time_ns: int) -> None:
        schema_name, stamp_ns = peek(payload)
        cid = self._channel(topic, schema_name)
        seq = self._seq.get(cid, -1) + 1
        self._seq[cid] = seq
        self.writer.add_message(cid, log_time=log_time_ns, data=payload,
                                publish_time=stamp_ns if stamp_ns is not None else log_time_ns, sequence=seq)
        self.messages += 1
        self.unknown += schema_name == UNKNOWN_SCHEMA
        self.bytes += len(payload)

    def finish(self) -> None:
        if not self.finished:
            self.finished = True
            self.writer.finish()
            self.stream.flush()


class McapError(InputError):
    """An MCAP file that cannot be read (one line: the file and why)."""


def iter_mcap(path: str | Path) -> Iterator[tuple[Any, Any, Any]]:
    """(schema, channel, message) of every message of an MCAP file in log-time order (what `artrack eval`
    and `artrack replay` read); :class:`McapError` for a folder, a missing, empty, truncated or garbage file."""
    p = Path(path)
    if p.is_dir():
        raise McapError(f"{p}: is a folder, not an MCAP file")
    if not p.is_file():
        raise McapError(f"{p}: no such file")
    try:
        with p.open("rb") as fh:
            yield from make_reader(fh).iter_messages(log_time_order=True)
    except Exception as exc:  # the mcap readers raise many types (InvalidMagic, EndOfFile, struct.error, …)
        raise McapError(f"{p}: not a readable MCAP file: {' '.join(str(exc).split()) or type(exc).__name__}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("-o", "--output", required=True, type=Path, help="the MCAP file to write")
    p.add_argument("--key", default=None,
                   help="key expression to record (default: <fleet>/**, every robot of the fleet)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--no-compression", action="store_true", help="write uncompressed chunks")


def run(args: argparse.Namespace) -> int:
    if args.output.is_dir():
        raise InputError(f"-o {args.output}: is a folder; give the MCAP file to write")
    service = service_from_args("recorder", args)
    service.install_signal_handlers()  # from here on SIGTERM/SIGINT end the loop and the file is finished
    key_expr = args.key or f"{args.fleet}/**"
    args.output.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.output.with_name(args.output.name + ".part")
    stream = open(tmp, "wb")  # noqa: SIM115 (closed in finally, after the writer has finished)
    recorder = McapRecorder(stream, metadata={"robot": service.robot, "fleet": service.fleet, "key": key_expr,
                                              "schema_version": schema.SCHEMA_VERSION,
                                              "started": f"{time.time():.6f}"},
                            compression=CompressionType.NONE if args.no_compression else CompressionType.ZSTD)

    pending: queue.SimpleQueue[tuple[str, bytes, int]] = queue.SimpleQueue()

    def on_sample(sample: zenoh.Sample) -> None:  # Zenoh's thread: stamp and hand over, nothing else
        pending.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    def drain() -> None:
        while True:
            try:
                item = pending.get_nowait()
            except queue.Empty:
                return
            recorder.write(*item)

    subscriber = service.session.declare_subscriber(key_expr, on_sample)
    service.every(0.02, drain)
    service.counters.extra["file"] = str(args.output)
    started = time.monotonic()

    def update_stats() -> None:
        service.counters.frames_in = recorder.messages
        service.counters.extra.update(messages=recorder.messages, unknown=recorder.unknown,
                                      mbytes=round(recorder.bytes / 2**20, 3))

    service.every(0.5, update_stats)
    try:
        with service:
            service.run(until=(lambda: time.monotonic() - started > args.duration) if args.duration else None)
            subscriber.undeclare()
            drain()  # what arrived before the stop is written before the file is finished
    finally:
        try:
            recorder.finish()
            stream.close()
            tmp.replace(args.output)
        finally:
            tmp.unlink(missing_ok=True)  # never a half-written .part left behind
    service.log.info("recorded", extra={"fields": {"file": str(args.output), "messages": recorder.messages,
                                                   "channels": len(recorder._channels)}})
    return 0
