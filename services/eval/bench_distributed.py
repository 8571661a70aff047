"""The distributed part of `artrack bench` (DESIGN §7): the real services as processes, fed at the scanner's
rate, measured from outside.

A router, ``artrack background``, ``artrack classifier --state-dir TMP`` and ``artrack tracker`` run as
processes (:class:`common.launch.Launcher`); this process publishes pre-encoded ``Odom`` + ``Scan`` at the
scanner's rate and subscribes to what the services publish. Per scan (keyed by its ``seq``, which every
later message carries as ``scan_seq``) it records when it was published and when ``Moving``, ``Clusters``,
``Verified`` and ``Tracks`` arrived (monotonic clock of this process), so that the end-to-end latency
(scan published → tracks received) comes with its parts (the hops). After a warm-up the stream is cut into
``windows`` consecutive windows of ``window_s`` seconds: each window is one "run" of the latency figures
(p50, p99) and of the CPU share (CPU seconds of each service over the window ÷ its wall time, psutil).

Optionally a busy loop (another process spinning on one core, pinned to the last CPU or left to the
scheduler) runs during the whole stream, and each service's resident memory is sampled every few seconds
(psutil) for a long run. At the end it keeps each service's last ``…/stats`` (its handler times, dispatch
queue waits, periodic tasks and collector pauses: common/runtime.py).

Nothing here asserts on time.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from common import keys, schema
from common.config import Params

ROBOT = "bench"
FLEET = "bench"
SERVICES = ("background", "classifier", "tracker")
#: the messages followed per scan, in pipeline order; the hop "a→b" is the time from a to b
STEPS = ("scan", "moving", "clusters", "verified", "tracks")
_TOPICS = {"moving": keys.MOVING, "clusters": keys.CLUSTERS, "verified": keys.VERIFIED, "tracks": keys.TRACKS}


@dataclass
class Window:
    """One latency window: per scan the end-to-end latency (ms), scans sent and answered, CPU shares."""

    latencies_ms: list[float]
    sent: int
    received: int
    cpu_share_by_service: dict[str, float]
    wall_s: float

    @property
    def cpu_share(self) -> float:
        return sum(v for n, v in self.cpu_share_by_service.items() if n != "router")


@dataclass
class DistributedRun:
    rate_hz: float
    beams: int
    windows: list[Window]
    #: ms of each hop ("scan→moving", …) over every measured scan that has both ends
    hops_ms: dict[str, list[float]]
    #: the last Stats of each service
    stats: dict[str, schema.Stats]
    #: resident memory at the end (MB, psutil) and how long the services had been running then (s)
    rss_mb: dict[str, float]
    rss_after_s: float
    #: (seconds since the stream began, {service: MB}) every ``rss_every_s``
    rss_samples: list[tuple[float, dict[str, float]]] = field(default_factory=list)
    busy_core: str | None = None
    load_avg: list[float] = field(default_factory=list)

    def all_latencies(self) -> list[float]:
        return [v for w in self.windows for v in w.latencies_ms]


def load_average() -> list[float]:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return []


@contextmanager
def busy_core(mode: str | None) -> Iterator[str | None]:
    """Another process busy on one core while the block runs: ``"pinned"`` to the last CPU this process may
    use (the services are left to the scheduler), ``"free"`` left to the scheduler; None: nothing."""
    if mode is None:
        yield None
        return
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL)
    desc = "a busy loop, unpinned"
    try:
        if mode == "pinned":
            cpu = max(os.sched_getaffinity(0))
            os.sched_setaffinity(proc.pid, {cpu})
            desc = f"a busy loop pinned to cpu {cpu}"
        yield desc
    finally:
        proc.kill()
        proc.wait()


def _cpu_seconds(p: Any) -> float:
    t = p.cpu_times()
    return float(t.user + t.system)


def _rss_mb(p: Any) -> float:
    return float(p.memory_info().rss) / 2**20


def run_distributed(scans: list[schema.Scan], odoms: list[schema.Odom], *, rate_hz: float, windows: int,
                    window_s: float, warmup_s: float, params: Params, log: Callable[[str], None],
                    busy: str | None = None, rss_every_s: float | None = None) -> DistributedRun:
    """Stream ``scans`` (each after its odometry) at ``rate_hz`` into the real services: ``warmup_s`` of
    warm-up, then ``windows`` windows of ``window_s`` seconds (see the module docstring)."""
    import psutil
    import zenoh

    from common.launch import Launcher
    from common.zconfig import ZenohSettings, open_session

    per_window = max(1, round(window_s * rate_hz))
    n_warm = round(warmup_s * rate_hz)
    n_total = n_warm + windows * per_window
    if len(scans) < n_total:
        raise RuntimeError(f"distributed run needs {n_total} scans, has {len(scans)}")
    scan_bytes = [schema.encode(s) for s in scans[:n_total]]
    odom_bytes = [schema.encode(o) for o in odoms[:n_total]]
    seqs = [int(s.seq) for s in scans[:n_total]]
    tmp = Path(tempfile.mkdtemp(prefix="artrack-bench-"))
    procs = Launcher(tmp, env={"ARTRACK_ROBOT": ROBOT, "ARTRACK_FLEET": FLEET, "ARTRACK_LOG_LEVEL": "warning"},
                     params=params)
    arrived: dict[str, dict[int, float]] = {s: {} for s in STEPS}
    lock = threading.Lock()
    session = None
    entities: list[Any] = []
    stats: dict[str, schema.Stats] = {}
    rss_samples: list[tuple[float, dict[str, float]]] = []

    def follower(step: str) -> Callable[[Any], None]:
        def on_sample(sample: Any) -> None:
            t = time.monotonic()
            try:  # only the scan number: the bench must not spend its time decoding arrays
                seq = int(msgpack.unpackb(sample.payload.to_bytes())["scan_seq"])
            except (ValueError, KeyError, TypeError, msgpack.UnpackException):
                return
            with lock:
                arrived[step].setdefault(seq, t)

        return on_sample

    def on_stats(sample: Any) -> None:
        try:
            msg = schema.decode(sample.payload.to_bytes(), schema.Stats)
        except schema.SchemaError:
            return
        with lock:
            stats[msg.node] = msg

    cpu_marks: list[dict[str, float]] = []
    mark_times: list[float] = []
    rss_end: dict[str, float] = {}
    started = time.monotonic()
    with busy_core(busy) as busy_desc:
        try:
            endpoint = procs.start_router()
            session = open_session(ZenohSettings(mode="client", connect=[endpoint]))
            for step, topic in _TOPICS.items():
                entities.append(session.declare_subscriber(keys.key(FLEET, ROBOT, *topic), follower(step)))
            entities.append(session.declare_subscriber(f"{FLEET}/{ROBOT}/*/stats", on_stats))
            scan_pub, odom_pub = (session.declare_publisher(keys.key(FLEET, ROBOT, *topic),
                                                            congestion_control=zenoh.CongestionControl.BLOCK,
                                                            reliability=zenoh.Reliability.RELIABLE)
                                  for topic in (keys.SCAN, keys.ODOM))
            entities += [scan_pub, odom_pub]
            common = ["--robot", ROBOT, "--fleet", FLEET, "--connect", endpoint]
            services = {"background": procs.start("background", "background", *common),
                        "classifier": procs.start("classifier", "classifier", *common, "--state-dir",
                                                  str(tmp / "classifier"), "--fleet-query-s", "0.5"),
                        "tracker": procs.start("tracker", "tracker", *common, "--state-dir",
                                               str(tmp / "tracker"))}
            started = time.monotonic()
            procs.wait_alive(session, FLEET, ROBOT, tuple(services))
            time.sleep(min(1.0, warmup_s))  # the classifier's fleet query at start (0.5 s)
            ps = {name: psutil.Process(p.pid) for name, p in services.items()}
            ps["router"] = psutil.Process(procs.process("router").pid)
            log(f"distributed: {n_total} scans of {len(scans[0].ranges)} beams at {rate_hz:g} Hz "
                f"({n_warm} warm-up, {windows} × {per_window})" + (f", with {busy_desc}" if busy_desc else ""))
            period = 1.0 / rate_hz
            marks = {n_warm + w * per_window for w in range(windows + 1)}
            t0 = time.monotonic() + 0.05
            next_rss = t0
            for k in range(n_total + 1):
                due = t0 + k * period
                while (wait := due - time.monotonic()) > 0:
                    time.sleep(wait)
                if k in marks:
                    mark_times.append(time.monotonic())
                    cpu_marks.append({n: _cpu_seconds(p) for n, p in ps.items()})
                if rss_every_s is not None and time.monotonic() >= next_rss:
                    rss_samples.append((time.monotonic() - t0, {n: _rss_mb(p) for n, p in ps.items()}))
                    next_rss += rss_every_s
                if k == n_total:
                    break
                odom_pub.put(odom_bytes[k])
                t = time.monotonic()
                scan_pub.put(scan_bytes[k])
                arrived["scan"][seqs[k]] = t
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:
                with lock:
                    if seqs[-1] in arrived["tracks"]:
                        break
                time.sleep(0.02)
            time.sleep(1.1)  # one more round of stats
            rss_end = {n: _rss_mb(p) for n, p in ps.items()}
            rss_after = time.monotonic() - started
            procs.check()
        finally:
            for e in reversed(entities):
                try:
                    e.undeclare()
                except Exception:
                    pass
            procs.stop_all()
            if session is not None:
                session.close()
            shutil.rmtree(tmp, ignore_errors=True)
    out_windows = []
    for w in range(windows):
        measured = seqs[n_warm + w * per_window: n_warm + (w + 1) * per_window]
        lat = [(arrived["tracks"][s] - arrived["scan"][s]) * 1e3 for s in measured if s in arrived["tracks"]]
        wall = mark_times[w + 1] - mark_times[w]
        share = {n: (cpu_marks[w + 1][n] - cpu_marks[w][n]) / max(wall, 1e-9) for n in cpu_marks[w]}
        out_windows.append(Window(lat, len(measured), len(lat), share, wall))
    hops: dict[str, list[float]] = {}
    measured_all = seqs[n_warm:]
    for a, b in zip(STEPS[:-1], STEPS[1:], strict=True):
        hops[f"{a}→{b}"] = [(arrived[b][s] - arrived[a][s]) * 1e3 for s in measured_all
                            if s in arrived[a] and s in arrived[b]]
    return DistributedRun(rate_hz, int(len(scans[0].ranges)), out_windows, hops,
                          {n: st for n, st in stats.items() if n in SERVICES}, rss_end, rss_after, rss_samples,
                          busy_desc, load_average())


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else math.nan


def service_internals(stats: dict[str, schema.Stats]) -> dict[str, dict[str, Any]]:
    """From each service's last stats: its handler time (mean, p99), the wait of its samples in the dispatch
    queue (p99, max), its periodic tasks' longest run, and the collector's pauses (common/runtime.py)."""
    out: dict[str, dict[str, Any]] = {}
    for n, st in stats.items():
        e = st.extra
        out[n] = {"handler_mean_ms": float(st.latency_ms), "handler_p99_ms": float(e.get("latency_p99_ms", math.nan)),
                  "queue_wait_p50_ms": float(e.get("queue_wait_p50_ms", math.nan)),
                  "queue_wait_p99_ms": float(e.get("queue_wait_p99_ms", math.nan)),
                  "queue_wait_max_ms": float(e.get("queue_wait_max_ms", math.nan)),
                  "timer_max_ms": dict(e.get("timer_max_ms", {})),
                  "gc_collections": list(e.get("gc_collections", [])),
                  "gc_pause_max_ms": float(e.get("gc_pause_max_ms", math.nan)),
                  "feedback_timeouts": int(e.get("feedback_timeouts", 0)),
                  "rss_mb": float(st.rss_mb)}
        for k, v in e.items():  # the service's recorded durations (common.runtime.Service.record_ms)
            if (k.endswith(("_p50_ms", "_p99_ms", "_max_ms")) and k not in out[n]
                    and not k.startswith(("latency_", "queue_wait_")) and isinstance(v, (int, float))):
                out[n][k] = float(v)
        if "odom_timeouts" in e:
            out[n]["odom_timeouts"] = int(e["odom_timeouts"])
    return out
