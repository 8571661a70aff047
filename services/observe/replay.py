"""`artrack replay run.mcap [--speed F | --fast]`: publish a recording again on its keys, with its timing.

Each message's payload goes out unchanged on its channel topic (the full key expression), in log-time
order, spaced as recorded (divided by ``--speed``; ``--fast`` does not wait). ``--topics`` keeps only
keys matching a Zenoh key expression, e.g. ``'**/driver/scan'`` to feed a live pipeline with recorded
scans; ``--exclude`` drops some (by default the recorded ``alive``/``stats`` of the original run are kept
out, so the replay does not pose as services that are not running; ``--with-stats`` puts them back).
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import zenoh

from common.runtime import add_common_arguments, settings_from_args, setup_logging
from common.zconfig import open_session
from services.observe.record import iter_mcap

log = logging.getLogger("artrack.replay")


def read_messages(path: Path) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log_time ns, payload) of every message of an MCAP file, in log-time order."""
    for _schema, channel, message in iter_mcap(path):
        yield channel.topic, message.log_time, message.data


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("file", type=Path, help="an MCAP file written by `artrack record`")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--speed", type=float, default=1.0, help="playback speed factor (default 1.0)")
    g.add_argument("--fast", action="store_true", help="publish as fast as possible (reliable, blocking)")
    p.add_argument("--topics", default=None, metavar="KEYEXPR", help="only keys intersecting this")
    p.add_argument("--with-stats", action="store_true", help="also replay the recorded …/stats")
    p.add_argument("--wait-subscribers", type=float, default=0.0, metavar="S",
                   help="wait up to S seconds until something subscribes to the first key")
    p.add_argument("--loop", action="store_true", help="start again at the end")


def _wanted(topic: str, only: zenoh.KeyExpr | None, with_stats: bool) -> bool:
    if not with_stats and topic.rsplit("/", 1)[-1] in ("stats", "alive"):
        return False
    return only is None or only.intersects(zenoh.KeyExpr(topic))


def run(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    if args.speed <= 0:
        raise SystemExit("--speed must be > 0")
    next(iter(read_messages(args.file)), None)  # a bad file: one line (McapError) before the bus is opened
    session = open_session(settings_from_args(args))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    only = zenoh.KeyExpr(args.topics) if args.topics else None
    publishers: dict[str, zenoh.Publisher] = {}
    sent = 0
    try:
        while True:
            t0_log: int | None = None
            t0_wall = 0.0
            for topic, log_time, payload in read_messages(args.file):
                if stop.is_set():
                    break
                if not _wanted(topic, only, args.with_stats):
                    continue
                pub = publishers.get(topic)
                if pub is None:
                    pub = publishers[topic] = session.declare_publisher(
                        topic, congestion_control=zenoh.CongestionControl.BLOCK,
                        reliability=zenoh.Reliability.RELIABLE)
                    if not publishers.keys() - {topic} and args.wait_subscribers > 0:
                        _wait_matching(pub, args.wait_subscribers, stop)
                if t0_log is None:
                    t0_log, t0_wall = log_time, time.monotonic()
                elif not args.fast:
                    due = t0_wall + (log_time - t0_log) / 1e9 / args.speed
                    delay = due - time.monotonic()
                    if delay > 0 and stop.wait(delay):
                        break
                pub.put(payload)
                sent += 1
            if not args.loop or stop.is_set():
                break
        stop.wait(0.5)  # let the last reliable samples leave before the session closes
    finally:
        for pub in publishers.values():
            pub.undeclare()
        session.close()
    log.info("replayed", extra={"fields": {"file": str(args.file), "messages": sent,
                                           "topics": len(publishers)}})
    return 0


def _wait_matching(pub: zenoh.Publisher, timeout: float, stop: threading.Event) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not stop.is_set():
        if pub.matching_status.matching:  # type: ignore[attr-defined]  # the stub says bool; it is MatchingStatus
            return
        time.sleep(0.02)
    log.warning("no subscriber matched before replay started", extra={"fields": {"key": str(pub.key_expr)}})
