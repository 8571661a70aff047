"""The service runtime that every artrack service stands on.

A :class:`Service` opens one Zenoh session, declares the liveliness token ``…/<node>/alive``, publishes
``…/<node>/stats`` about once a second, and shuts down cleanly on SIGTERM and SIGINT. Subscriptions
decode through :mod:`common.schema` within the parameter tree's ``limits``; a payload that fails to decode,
is over a bound or fails the subscription's own ``check`` is dropped, counted as ``invalid``
(``extra.over_limit`` for a bound) and logged (rate limited). All work runs in one dispatch thread, in
arrival order, so pure cores need no locks; every piece of it (a message handler, work deferred with
:meth:`Service.call_soon`, a periodic task, the stats) runs under one guard: an exception is counted in
``extra.errors`` and logged, and the service goes on.

Backlog: each subscription has its own bounded inbox (``limits.max_queued_messages`` and
``limits.max_queued_bytes``); when a subscription cannot be kept up with, its oldest waiting message is
dropped, counted in ``dropped`` and in ``extra.dropped_by`` per key, and stats say ``extra.overloaded``.
One topic's flood never pushes out another topic's messages (a scan burst does not drop odometry).

Alive: the token ``…/<node>/alive`` is held while the service is subscribed and its dispatch thread turns.
A watchdog withdraws it when one piece of work has run longer than ``limits.alive_stall_s`` (the service is
wedged) and the dispatch thread declares it again when that work returns.
"""

from __future__ import annotations

import argparse
import functools
import gc
import logging
import os
import signal
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import psutil
import zenoh

from common import jsonio, keys, schema
from common.config import Params, add_params_arguments, params_from_args
from common.scan_order import ScanOrder
from common.zconfig import LOWLATENCY_MAX_MESSAGE_BYTES, ZenohSettings, open_session

M = TypeVar("M", bound=schema.Message)
log = logging.getLogger("artrack")


# --------------------------------------------------------------------------- logging


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message and any ``extra={"fields": {...}}``."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "t": round(record.created, 3),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        out.update(getattr(record, "fields", {}) or {})
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return jsonio.dumps(out)


def setup_logging(level: str = "info") -> None:
    handler = logging.StreamHandler(sys.stderr)
    if os.environ.get("ARTRACK_LOG_FORMAT", "json") == "json":
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())


class RateLimitedLog:
    """At most ``burst`` lines per ``period`` seconds for one kind of event; the rest are counted."""

    def __init__(self, logger: logging.Logger, period: float = 5.0, burst: int = 5) -> None:
        self.logger, self.period, self.burst = logger, period, burst
        self._window: dict[str, tuple[float, int, int]] = {}

    def warning(self, kind: str, msg: str, **fields: Any) -> None:
        now = time.monotonic()
        start, shown, hidden = self._window.get(kind, (now, 0, 0))
        if now - start > self.period:
            if hidden:
                fields["suppressed"] = hidden
            start, shown, hidden = now, 0, 0
        if shown < self.burst:
            self.logger.warning(msg, extra={"fields": {"kind": kind, **fields}})
            shown += 1
        else:
            hidden += 1
        self._window[kind] = (start, shown, hidden)


# --------------------------------------------------------------------------- command-line options


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    """The options every service takes: identity on the bus, how to reach the router, and the parameter
    tree (``--preset``, ``--params``, ``--set``; common/config.py)."""
    g = p.add_argument_group("bus")
    g.add_argument("--robot", default=os.environ.get("ARTRACK_ROBOT") or keys.default_robot(),
                   help="robot name in key expressions (default: $ARTRACK_ROBOT or the host name)")
    g.add_argument("--fleet", default=os.environ.get("ARTRACK_FLEET", keys.DEFAULT_FLEET),
                   help="fleet name in key expressions (default: artrack)")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (default tcp/127.0.0.1:7447); repeatable")
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on; repeatable")
    g.add_argument("--zenoh-config", default=None, metavar="FILE", help="a Zenoh JSON5 config file")
    g.add_argument("--log-level", default=os.environ.get("ARTRACK_LOG_LEVEL", "info"))
    add_params_arguments(p)


def add_state_dir_argument(p: argparse.ArgumentParser, what: str) -> None:
    """``--state-dir``: the folder of per-robot state that outlives a process (``what`` the service keeps
    there, under ``<state-dir>/<robot>/``); default $ARTRACK_STATE_DIR, else ~/.local/state/artrack."""
    p.add_argument("--state-dir", default=os.environ.get("ARTRACK_STATE_DIR") or "~/.local/state/artrack",
                   help=f"folder of per-robot state; {what} (default: $ARTRACK_STATE_DIR or "
                        "~/.local/state/artrack)")


def robot_state_path(args: argparse.Namespace, name: str) -> Path:
    """``<state-dir>/<robot>/<name>``."""
    return Path(args.state_dir).expanduser() / args.robot / name


def settings_from_args(args: argparse.Namespace, mode: str = "client") -> ZenohSettings:
    """Embedded default < config file < environment < flags."""
    s = ZenohSettings.from_env(mode, getattr(args, "zenoh_config", None))
    if getattr(args, "connect", None):
        s.connect = list(args.connect)
    if getattr(args, "listen", None):
        s.listen = list(args.listen)
    return s


# --------------------------------------------------------------------------- the service


class Inbox:
    """The dispatch thread's waiting work: one bounded FIFO per subscription key (``None``: the service's
    own deferred work, unbounded), served together in arrival order. Putting into a full one drops that
    key's oldest entries (returned as a count). Thread-safe."""

    def __init__(self, max_messages: int, max_bytes: int) -> None:
        self.max_messages, self.max_bytes = max_messages, max_bytes
        self._cond = threading.Condition()
        self._queues: dict[str | None, deque[tuple[int, Callable[[Any], None], Any, int]]] = {}
        self._bytes: dict[str | None, int] = {}
        self._dropped: dict[str, int] = {}
        self._arrival = 0

    def put(self, key: str | None, fn: Callable[[Any], None], item: Any, nbytes: int) -> int:
        with self._cond:
            q = self._queues.setdefault(key, deque())
            self._arrival += 1
            q.append((self._arrival, fn, item, nbytes))
            self._bytes[key] = self._bytes.get(key, 0) + nbytes
            dropped = 0
            if key is not None:
                while len(q) > 1 and (len(q) > self.max_messages or self._bytes[key] > self.max_bytes):
                    self._bytes[key] -= q.popleft()[3]
                    dropped += 1
                if dropped:
                    self._dropped[key] = self._dropped.get(key, 0) + dropped
            self._cond.notify()
            return dropped

    def wake(self) -> None:
        """End a :meth:`get` that is waiting now (it returns None)."""
        with self._cond:
            self._cond.notify_all()

    def get(self, timeout: float) -> tuple[Callable[[Any], None], Any] | None:
        """The oldest waiting entry of all keys, or None after ``timeout`` seconds without one (or on
        :meth:`wake`)."""
        with self._cond:
            heads = [(q[0][0], k) for k, q in self._queues.items() if q]
            if not heads:
                self._cond.wait(timeout)
                heads = [(q[0][0], k) for k, q in self._queues.items() if q]
                if not heads:
                    return None
            _, key = min(heads, key=lambda h: h[0])
            _, fn, item, nbytes = self._queues[key].popleft()
            self._bytes[key] -= nbytes
            return fn, item

    def backlog(self) -> dict[str, int]:
        with self._cond:
            return {k: len(q) for k, q in self._queues.items() if k is not None}

    def dropped_by(self) -> dict[str, int]:
        with self._cond:
            return dict(self._dropped)


@dataclass
class Counters:
    frames_in: int = 0
    frames_out: int = 0
    invalid: int = 0
    dropped: int = 0
    errors: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


class Service:
    """One artrack process on the bus. Use as a context manager, then call :meth:`run`."""

    STATS_PERIOD_S = 1.0

    def __init__(self, node: str, *, robot: str, fleet: str = keys.DEFAULT_FLEET,
                 settings: ZenohSettings | None = None, params: Params | None = None) -> None:
        self.node = keys.check_chunk(node, "node")
        self.params = params or Params()
        self.robot = keys.check_chunk(robot, "robot")
        self.fleet = keys.check_chunk(fleet, "fleet")
        self.settings = settings or ZenohSettings.from_env("client")
        self.log = logging.getLogger(f"artrack.{node}")
        self.rlog = RateLimitedLog(self.log)
        self.counters = Counters()
        self._params_hash, self._params_tree = self.params.hash, self.params.as_dict()
        self.limits = self.params.limits
        self.stop_event = threading.Event()
        self._inbox = Inbox(self.limits.max_queued_messages, self.limits.max_queued_bytes)
        self._busy_since: float | None = None  # monotonic start of the work the dispatch thread is in
        self._withdrawn = False  # the watchdog took the token back (wedged)
        self._dropped_seen = 0
        self._latencies: deque[float] = deque(maxlen=1000)
        # where a frame's time goes besides its handler (docs/performance.md, "The latency tail"): the wait
        # in the dispatch queue (sample arrived → its turn, decode included), the periodic tasks, and the
        # collector's pauses (gc callbacks; any thread of this process)
        self._queue_waits: deque[float] = deque(maxlen=1000)
        self._timer_ms: dict[str, deque[float]] = {}
        self._gc_pauses: deque[float] = deque(maxlen=1000)
        self._gc_count = [0, 0, 0]
        self._gc_t0 = 0.0
        gc.callbacks.append(self._on_gc)
        self._seq: dict[str, int] = {}
        self._publishers: dict[tuple[str, str], zenoh.Publisher] = {}
        self._timers: list[tuple[float, Callable[[], None], list[float]]] = []
        self._before_stats: list[Callable[[], None]] = []
        self._entities: list[Any] = []
        self._started = time.monotonic()
        self._proc = psutil.Process()
        self._proc.cpu_percent(None)
        self.session: zenoh.Session = open_session(self.settings)
        self._token: zenoh.LivelinessToken | None = None  # declared by run(): alive means subscribed and dispatching
        self._stats_pub = self.session.declare_publisher(keys.stats_key(self.fleet, self.robot, node))
        if self.settings.lowlatency and self.limits.max_message_bytes > LOWLATENCY_MAX_MESSAGE_BYTES:
            self.log.warning("Zenoh low-latency transport: messages over "
                             f"{LOWLATENCY_MAX_MESSAGE_BYTES} bytes are not delivered (limits.max_message_bytes "
                             f"is {self.limits.max_message_bytes})")
        self.log.info("started", extra={"fields": {"robot": robot, "fleet": fleet, "mode": self.settings.mode,
                                                   "connect": self.settings.connect,
                                                   "params_hash": self.params.hash,
                                                   "params": self.params.as_dict()}})

    # ---- keys and publishing

    def key(self, topic: tuple[str, str], robot: str | None = None) -> str:
        return keys.key(self.fleet, robot or self.robot, *topic)

    def next_seq(self, topic: str) -> int:
        self._seq[topic] = self._seq.get(topic, -1) + 1
        return self._seq[topic]

    def publisher(self, topic: tuple[str, str], *, reliable: bool = True,
                  block: bool = True) -> Callable[[schema.Message], None]:
        """A function that encodes and publishes a message on ``…/<node>/<topic>`` of this robot."""
        pub = self.session.declare_publisher(
            self.key(topic),
            congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT,
        )
        self._entities.append(pub)
        self._publishers[topic] = pub

        name = f"put_{topic[1]}"

        def publish(msg: schema.Message) -> None:
            data = schema.encode(msg)
            t0 = time.perf_counter()
            pub.put(data)
            self.record_ms(name, (time.perf_counter() - t0) * 1e3)  # Zenoh's own time in this thread
            self.counters.frames_out += 1

        return publish

    def wait_for_subscribers(self, topic: tuple[str, str], timeout_s: float) -> bool:
        """Wait until something subscribes to this service's publisher of ``topic`` (a publisher declared
        just before its first put may not yet know its subscribers and silently not send); False on timeout
        or stop."""
        pub = self._publishers[topic]
        deadline = time.monotonic() + timeout_s
        while not pub.matching_status.matching:  # type: ignore[attr-defined]  # the stub says bool; it is MatchingStatus
            if self.stop_event.is_set() or time.monotonic() >= deadline:
                return False
            self.stop_event.wait(0.02)
        return True

    # ---- subscribing

    def subscribe(self, key_expr: str, cls: type[M], handler: Callable[[M], None], *,
                  counts_as_frame: bool = True, with_key: bool = False,
                  check: Callable[[M], None] | None = None) -> None:
        """Decode samples on ``key_expr`` as ``cls`` and hand them to ``handler`` in the dispatch thread.
        ``check`` (optional) checks a decoded message further (what the schema cannot say, e.g. that an index
        lies inside an array of the same message); a ``schema.SchemaError`` it raises drops the message as
        invalid, exactly as one that failed to decode, before the handler sees it."""

        timer = f"handle_{cls.__name__.lower()}"  # this input's handler time in stats, apart from the others

        def deliver(kp: tuple[str, bytes, float]) -> None:
            self._deliver(kp, cls, handler, counts_as_frame, with_key, timer, check)

        def on_sample(sample: zenoh.Sample) -> None:  # a Zenoh thread
            item = (str(sample.key_expr), sample.payload.to_bytes(), time.perf_counter())
            dropped = self._inbox.put(key_expr, deliver, item, len(item[1]))
            if dropped:
                self.counters.dropped += dropped
                self.rlog.warning("backlog", "cannot keep up; oldest waiting messages dropped", key=key_expr,
                                  dropped=dropped)

        # indirect=False: in the thread that reads the link, so the inbox holds the samples of all keys in the
        # order they arrived (with the default, each subscription's callback runs in a thread of its own, and
        # an Odom published before a Scan could reach the inbox after it). on_sample only copies and queues.
        self._entities.append(self.session.declare_subscriber(
            key_expr, zenoh.handlers.Callback(on_sample, indirect=False)))

    def _deliver(self, item: tuple[str, bytes, float], cls: type[M], handler: Callable[..., None],
                 counts_as_frame: bool, with_key: bool, timer: str,
                 check: Callable[[M], None] | None = None) -> None:
        key_expr, payload, arrived = item
        try:
            msg = schema.decode(payload, cls, self.limits)
            if check is not None:
                check(msg)
        except schema.SchemaError as exc:
            self.counters.invalid += 1
            if isinstance(exc, schema.LimitError):
                self.counters.extra["over_limit"] = self.counters.extra.get("over_limit", 0) + 1
            self.rlog.warning("invalid", "invalid message dropped", key=key_expr, error=str(exc))
            return
        if counts_as_frame:
            self.counters.frames_in += 1
        t0, c0 = time.perf_counter(), time.thread_time()
        self._queue_waits.append((t0 - arrived) * 1e3)
        try:
            handler(key_expr, msg) if with_key else handler(msg)
        except Exception as exc:  # a bad message must never stop the service
            self.counters.errors += 1
            self.rlog.warning("handler_error", "handler raised; message dropped", key=key_expr,
                              error=repr(exc), trace=traceback.format_exc(limit=4))
        finally:
            ms = (time.perf_counter() - t0) * 1e3
            self._latencies.append(ms)
            self.record_ms(timer, ms)
            self.record_ms(f"{timer}_cpu", (time.thread_time() - c0) * 1e3)  # less than ms: the core was taken

    def record_ms(self, name: str, ms: float) -> None:
        """One duration of ``name`` (e.g. how long a scan waited for feedback): stats carry the p99 and the
        maximum of the last 1000 as ``<name>_p99_ms`` and ``<name>_max_ms``."""
        d = self._timer_ms.get(f"@{name}")
        if d is None:
            d = self._timer_ms[f"@{name}"] = deque(maxlen=1000)
        d.append(ms)

    def call_soon(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` in the dispatch thread (e.g. from a Zenoh callback or another thread), under the guard.
        The service's own deferred work is never dropped."""
        self._inbox.put(None, lambda _: fn(), None, 0)

    def every(self, period_s: float, fn: Callable[[], None]) -> None:
        """Run ``fn`` in the dispatch thread about every ``period_s`` seconds (its duration is in stats)."""
        name = getattr(fn, "__name__", "task")
        durations = self._timer_ms.setdefault(name, deque(maxlen=1000))

        def timed() -> None:
            t0 = time.perf_counter()
            try:
                fn()
            finally:
                durations.append((time.perf_counter() - t0) * 1e3)

        self._timers.append((period_s, timed, [time.monotonic() + period_s]))

    def before_stats(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` in the dispatch thread just before each stats message is built (work whose only use is
        the stats, e.g. a summary of the service's state, done once per stats rather than on a timer)."""
        self._before_stats.append(fn)

    def declare(self, entity: Any) -> Any:
        """Keep a Zenoh entity (queryable, liveliness subscriber, …) alive until shutdown."""
        self._entities.append(entity)
        return entity

    # ---- stats

    def _on_gc(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._gc_t0 = time.perf_counter()
        else:
            self._gc_pauses.append((time.perf_counter() - self._gc_t0) * 1e3)
            self._gc_count[info.get("generation", 0)] += 1

    def stats(self) -> schema.Stats:
        lat = sorted(self._latencies)
        extra = dict(self.counters.extra)
        extra["errors"] = self.counters.errors
        backlog, dropped_by = self._inbox.backlog(), self._inbox.dropped_by()
        extra["backlog"] = backlog
        extra["dropped_by"] = dropped_by
        # cannot keep up: something was dropped since the last stats, or an inbox is more than half full
        extra["overloaded"] = bool(self.counters.dropped > self._dropped_seen or any(
            n > self.limits.max_queued_messages // 2 for n in backlog.values()))
        self._dropped_seen = self.counters.dropped
        extra["params_hash"] = self._params_hash
        extra["params"] = self._params_tree
        if lat:
            extra["latency_p99_ms"] = _p99(lat)
        if self._queue_waits:
            waits = sorted(self._queue_waits)
            extra.update(queue_wait_p50_ms=waits[len(waits) // 2], queue_wait_p99_ms=_p99(waits),
                         queue_wait_max_ms=waits[-1])
        extra["timer_max_ms"] = {n: max(d) for n, d in self._timer_ms.items() if d and n[0] != "@"}
        for n, d in self._timer_ms.items():
            if d and n[0] == "@":
                values = sorted(d)
                extra[f"{n[1:]}_p50_ms"] = values[len(values) // 2]
                extra[f"{n[1:]}_p99_ms"], extra[f"{n[1:]}_max_ms"] = _p99(values), values[-1]
        extra["gc_collections"] = list(self._gc_count)
        if self._gc_pauses:
            extra["gc_pause_max_ms"] = max(self._gc_pauses)
        return schema.Stats(
            robot=self.robot, seq=self.next_seq("stats"), stamp=time.time(), node=self.node,
            frames_in=self.counters.frames_in, frames_out=self.counters.frames_out,
            invalid=self.counters.invalid, dropped=self.counters.dropped,
            latency_ms=float(sum(lat) / len(lat)) if lat else 0.0,
            cpu=self._proc.cpu_percent(None) / 100.0, rss_mb=self._proc.memory_info().rss / 2**20,
            uptime_s=time.monotonic() - self._started, extra=extra,
        )

    def _publish_stats(self) -> None:
        self._stats_pub.put(schema.encode(self.stats()))

    def _stats_round(self) -> None:
        """The :meth:`before_stats` work, then the stats message (each under the guard)."""
        for fn in self._before_stats:
            self._guarded(fn, "stats_error")
        self._guarded(self._publish_stats, "stats_error")

    # ---- lifecycle

    def install_signal_handlers(self) -> None:
        def stop(signum: int, _frame: Any) -> None:
            self.log.info("signal", extra={"fields": {"signal": signal.Signals(signum).name}})
            self.stop()

        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)

    def run(self, until: Callable[[], bool] | None = None) -> None:
        """Dispatch samples and timers until SIGTERM/SIGINT, :meth:`stop` or ``until()`` is true."""
        owns_process = threading.current_thread() is threading.main_thread()
        if owns_process:
            self.install_signal_handlers()
        if self.limits.gc_freeze and owns_process:
            # Everything allocated so far (imports, the parameter tree, the stages' tables) lives as long as
            # the process: collected once now and left out of every later collection, so that a full
            # collection during the stream only walks what the frames allocate, not the whole heap (a full
            # collection of a service's start-up heap pauses for tens of ms: docs/performance.md). Only a
            # service that owns its process does it: one run in a thread of another program (a test, an
            # embedding) must not freeze that program's heap.
            gc.collect()
            gc.freeze()
            self._gc_pauses.clear()  # that collection was before the service took any sample
        self.declare_alive()
        watchdog = threading.Thread(target=self._watch, name=f"{self.node}-watchdog", daemon=True)
        watchdog.start()
        next_stats = time.monotonic()
        idle_wait = float(self.limits.idle_wait_s)
        while not self.stop_event.is_set() and not (until and until()):
            now = time.monotonic()
            if now >= next_stats:
                self._stats_round()
                next_stats = now + self.STATS_PERIOD_S
            for period, fn, due in self._timers:
                if now >= due[0]:
                    self._guarded(fn, "timer_error")
                    due[0] = now + period
            # sleep until the next stats or periodic task is due, a sample comes or stop(), but at most
            # idle_wait (how late an `until` or a signal is noticed): no turn of the loop for nothing
            due_next = min([next_stats, *(due[0] for _, _, due in self._timers)])
            work = self._inbox.get(timeout=min(idle_wait, max(0.0, due_next - time.monotonic())))
            if work is not None:
                self._guarded(functools.partial(work[0], work[1]), "deferred_error")

    def _guarded(self, fn: Callable[[], None], kind: str) -> None:
        """Run one piece of work: count and log what it raises; time it for the watchdog."""
        self._busy_since = time.monotonic()
        try:
            fn()
        except Exception as exc:  # nothing a piece of work raises may stop the service
            self.counters.errors += 1
            self.rlog.warning(kind, "work raised; dropped", error=repr(exc), trace=traceback.format_exc(limit=4))
        finally:
            self._busy_since = None
            if self._withdrawn:
                self._withdrawn = False
                self.declare_alive()
                self.log.warning("dispatch thread back; liveliness token declared again")

    def _watch(self) -> None:
        """Withdraw the liveliness token while one piece of work has run longer than ``alive_stall_s``."""
        stall = float(self.limits.alive_stall_s)
        while not self.stop_event.wait(min(1.0, stall / 4)):
            since = self._busy_since
            if since is not None and not self._withdrawn and time.monotonic() - since > stall:
                token, self._token = self._token, None
                self._withdrawn = True
                self.counters.extra["stalls"] = self.counters.extra.get("stalls", 0) + 1
                if token is not None:
                    try:
                        token.undeclare()
                    except Exception:
                        pass
                self.log.error("dispatch thread stalled; liveliness token withdrawn",
                               extra={"fields": {"stall_s": round(time.monotonic() - since, 1)}})

    def declare_alive(self) -> None:
        """Declare ``…/<node>/alive``; :meth:`run` does it once the service's subscriptions exist."""
        if self._token is None:
            self._token = self.session.liveliness().declare_token(keys.alive_key(self.fleet, self.robot, self.node))

    def stop(self) -> None:
        self.stop_event.set()
        self._inbox.wake()

    def close(self) -> None:
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)
        try:
            self._stats_round()
            for e in reversed(self._entities):
                try:
                    e.undeclare()
                except Exception:
                    pass
            if self._token is not None:
                self._token.undeclare()
        finally:
            self.session.close()
            self.log.info("stopped", extra={"fields": {"frames_in": self.counters.frames_in,
                                                       "frames_out": self.counters.frames_out,
                                                       "invalid": self.counters.invalid}})

    def __enter__(self) -> Service:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _p99(sorted_values: list[float]) -> float:
    return sorted_values[min(len(sorted_values) - 1, int(0.99 * len(sorted_values)))]


def service_from_args(node: str, args: argparse.Namespace) -> Service:
    setup_logging(args.log_level)
    return Service(node, robot=args.robot, fleet=args.fleet, settings=settings_from_args(args),
                   params=params_from_args(args))


# --------------------------------------------------------------------------- feedback from the tracker


class FeedbackGate:
    """Whether a stage before the tracker (background, classifier) should hold its next frame until the
    tracker's ``Verified`` of an earlier scan has come (docs/architecture.md, "Determinism between the
    two"). It only says to wait while the tracker is alive (its liveliness token) and has sent a Verified
    since it came up, so a pipeline without a tracker, or with one that restarts, never stalls. Runs in the
    service's dispatch thread; ``on_change`` is called when the tracker comes or goes.

    ``order`` is the stage's :class:`common.scan_order.ScanOrder`. When it follows a new sequence (the driver
    restarted, or a scan seq jumped far ahead and the numbering came back: RESTART), the last scan verified
    is renumbered with the stage's history (by the same shift), so the gate goes on waiting for the
    Verified of each new scan; a Verified of a scan beyond the last one the stage has taken belongs to a
    numbering left behind (one late across the restart) and is not counted. Without ``order`` the highest
    seq verified counts, until a scan asked about falls more than ``late_window`` (``limits.max_late_frames``)
    behind it: a new numbering, in which nothing is verified yet."""

    def __init__(self, service: Service, on_change: Callable[[], None], order: ScanOrder | None = None,
                 late_window: int = 100) -> None:
        self.service, self.on_change, self.order = service, on_change, order
        self.late_window = int(late_window)
        self.tracker_alive = False
        self.verified_seen = False
        self.last_verified = -1
        self._shift_followed = 0  # the order's total_shift that last_verified is numbered in

    def subscribe(self) -> None:
        """Follow the tracker's liveliness token (with its present state)."""
        self.service.declare(self.service.session.liveliness().declare_subscriber(
            keys.alive_key(self.service.fleet, self.service.robot, "tracker"), self._on_alive, history=True))

    def _on_alive(self, sample: zenoh.Sample) -> None:  # a Zenoh thread: hand over to the dispatch thread
        alive = sample.kind == zenoh.SampleKind.PUT
        self.service.call_soon(lambda: self.set_tracker_alive(alive))

    def set_tracker_alive(self, alive: bool) -> None:
        self.tracker_alive = alive
        if not alive:
            self.verified_seen = False
        self.on_change()

    def _follow_restarts(self) -> None:
        """Renumber ``last_verified`` as the stage renumbered its scans (scan_order.py, RESTART)."""
        if self.order is not None and self.order.total_shift != self._shift_followed:
            self.last_verified += self.order.total_shift - self._shift_followed
            self._shift_followed = self.order.total_shift

    def verified(self, scan_seq: int) -> None:
        """The tracker's Verified of scan ``scan_seq`` has arrived (a late one of an older scan changes nothing)."""
        self._follow_restarts()
        seq = int(scan_seq)
        if self.order is not None and self.order.last_seq is not None and seq > self.order.last_seq:
            return  # not a scan of the stage's present numbering: one from before a restart
        self.last_verified = max(self.last_verified, seq)
        self.verified_seen = True

    def waiting_for(self, scan_seq: int | None) -> bool:
        """Whether the Verified of scan ``scan_seq`` is still to come and worth waiting for."""
        self._follow_restarts()
        if self.order is None and scan_seq is not None and self.last_verified - scan_seq > self.late_window:
            self.last_verified = int(scan_seq) - 1  # the numbering restarted: the one before counts as seen
        return (scan_seq is not None and self.tracker_alive and self.verified_seen
                and self.last_verified < scan_seq)
