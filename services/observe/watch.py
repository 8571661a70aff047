"""`artrack watch [--connect tcp/HOST:7447]`: a live terminal view of a robot's tracks and health.

Shows the tracks (id, position, speed, category, IMM model probabilities μ CV / CT), the scan rate, and
each service's liveliness (``…/<node>/alive``) and stats (``…/<node>/stats``). It is a Zenoh client:
when the robot goes away the session reconnects by itself, and the view says ``disconnected`` while no
liveliness token or stats has been seen for more than :data:`STALE_S` seconds. ``--plain`` prints one
block of text lines per refresh instead of the live view (for logs and tests), ``--json`` one JSON
object per refresh.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from common import jsonio, keys, schema
from common.runtime import add_common_arguments, settings_from_args, setup_logging
from common.zconfig import open_session

#: A service (or the whole robot) is shown as gone after this long without token or stats.
STALE_S = 2.0
NODE_ORDER = ("router", "sim", "driver", "background", "classifier", "tracker", "recorder", "ros2")


@dataclass
class NodeHealth:
    robot: str
    node: str
    alive: bool = False
    alive_since: float = 0.0
    last_stats: float = -math.inf  # monotonic time of the last stats sample
    stats: schema.Stats | None = None
    restarts: int = 0  # liveliness token went away and came back (a restart, or the link to the robot)

    def status(self, now: float) -> str:
        """``up``; ``stale`` (token, but its stats stopped); ``no-token`` (stats, no token); ``down``.
        A node that never publishes stats (the router) is up while its token is."""
        fresh = now - self.last_stats <= STALE_S
        if self.alive:
            return "up" if fresh or self.stats is None else "stale"
        return "no-token" if fresh else "down"


@dataclass
class Snapshot:
    """What the view shows at one instant (also the ``--json`` object)."""

    connected: bool
    age_s: float  # since anything was last heard
    scan_hz: float
    scans: int
    tracks_msgs: int
    robot: str
    tracks: list[dict[str, Any]]
    categories: int
    nodes: list[dict[str, Any]]
    nis: float
    rms: float


class BusMonitor:
    """Subscribes to scans, tracks, model, stats and liveliness of ``<fleet>/<robot>/…`` (robot may be
    ``*``) and keeps the latest of each. Zenoh callbacks only store; :meth:`snapshot` reads."""

    def __init__(self, session: zenoh.Session, fleet: str = keys.DEFAULT_FLEET, robot: str = "*") -> None:
        self.session, self.fleet, self.robot = session, fleet, robot
        self._lock = threading.Lock()
        self.nodes: dict[tuple[str, str], NodeHealth] = {}
        self.scan_times: deque[float] = deque(maxlen=64)
        self.scans = 0
        self.tracks: schema.Tracks | None = None
        self.tracks_msgs = 0
        self.tracks_time = -math.inf
        self.categories = 0
        self.last_heard = -math.inf
        self.invalid = 0
        base = f"{fleet}/{robot}"
        self._entities: list[Any] = [
            session.declare_subscriber(f"{base}/{keys.SCAN[0]}/{keys.SCAN[1]}", self._on_scan),
            session.declare_subscriber(f"{base}/{keys.TRACKS[0]}/{keys.TRACKS[1]}", self._on_tracks),
            session.declare_subscriber(f"{base}/{keys.MODEL[0]}/{keys.MODEL[1]}", self._on_model),
            session.declare_subscriber(f"{base}/*/stats", self._on_stats),
            session.liveliness().declare_subscriber(f"{base}/*/alive", self._on_alive, history=True),
        ]

    def close(self) -> None:
        for e in self._entities:
            try:
                e.undeclare()
            except Exception:
                pass

    def _node(self, key_expr: str) -> NodeHealth:
        _, robot, node, _ = keys.split(key_expr)
        h = self.nodes.get((robot, node))
        if h is None:
            h = self.nodes[(robot, node)] = NodeHealth(robot, node)
        return h

    def _on_alive(self, sample: zenoh.Sample) -> None:
        with self._lock:
            try:
                h = self._node(str(sample.key_expr))
            except ValueError:
                return
            now = time.monotonic()
            if sample.kind == zenoh.SampleKind.PUT:
                if not h.alive and h.alive_since > 0:
                    h.restarts += 1
                h.alive, h.alive_since = True, now
                self.last_heard = now
            else:
                h.alive = False

    def _on_stats(self, sample: zenoh.Sample) -> None:
        try:
            stats = schema.decode(sample.payload.to_bytes(), schema.Stats)
            with self._lock:
                h = self._node(str(sample.key_expr))
                h.stats, h.last_stats = stats, time.monotonic()
                self.last_heard = h.last_stats
        except (schema.SchemaError, ValueError):
            self.invalid += 1

    def _on_scan(self, sample: zenoh.Sample) -> None:
        with self._lock:
            now = time.monotonic()
            self.scan_times.append(now)
            self.scans += 1
            self.last_heard = now

    def _on_tracks(self, sample: zenoh.Sample) -> None:
        try:
            msg = schema.decode(sample.payload.to_bytes(), schema.Tracks)
        except schema.SchemaError:
            self.invalid += 1
            return
        with self._lock:
            self.tracks, self.tracks_time = msg, time.monotonic()
            self.tracks_msgs += 1
            self.last_heard = self.tracks_time

    def _on_model(self, sample: zenoh.Sample) -> None:
        try:
            msg = schema.decode(sample.payload.to_bytes(), schema.Model)
        except schema.SchemaError:
            self.invalid += 1
            return
        with self._lock:
            self.categories = int(msg.weights.shape[0])

    def alive_nodes(self) -> set[str]:
        """Names of the nodes whose liveliness token is present (any robot)."""
        with self._lock:
            return {n for (_r, n), h in self.nodes.items() if h.alive}

    def nodes_with_stats(self) -> set[str]:
        with self._lock:
            return {n for (_r, n), h in self.nodes.items() if h.stats is not None}

    def snapshot(self) -> Snapshot:
        with self._lock:
            now = time.monotonic()
            recent = [t for t in self.scan_times if now - t <= 2.0]
            scan_hz = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) > 2 and \
                recent[-1] > recent[0] else 0.0
            tracks = track_rows(self.tracks) if self.tracks is not None and now - self.tracks_time <= STALE_S \
                else []
            cats = self.categories
            if not cats and self.tracks is not None:
                cats = len({int(c) for c in self.tracks.category if c >= 0})
            nodes = []
            for (robot, node), h in sorted(self.nodes.items(), key=lambda kv: (kv[0][0], _order(kv[0][1]))):
                st = h.stats
                nodes.append({
                    "robot": robot, "node": node, "status": h.status(now), "alive": h.alive,
                    "restarts": h.restarts,
                    "stats_age_s": round(now - h.last_stats, 1) if st else None,
                    "frames_in": st.frames_in if st else 0, "frames_out": st.frames_out if st else 0,
                    "invalid": st.invalid if st else 0, "dropped": st.dropped if st else 0,
                    "latency_ms": round(st.latency_ms, 2) if st else 0.0,
                    "cpu": round(st.cpu, 3) if st else 0.0, "rss_mb": round(st.rss_mb, 1) if st else 0.0,
                })
            age = now - self.last_heard
            tr = self.tracks
            return Snapshot(
                connected=age <= STALE_S, age_s=round(age, 1) if math.isfinite(age) else -1.0,
                scan_hz=round(scan_hz, 2), scans=self.scans, tracks_msgs=self.tracks_msgs,
                robot=tr.robot if tr else "", tracks=tracks, categories=cats, nodes=nodes,
                nis=float(tr.nis) if tr else math.nan, rms=float(tr.rms) if tr else math.nan,
            )


def _order(node: str) -> int:
    return NODE_ORDER.index(node) if node in NODE_ORDER else len(NODE_ORDER)


def track_rows(msg: schema.Tracks) -> list[dict[str, Any]]:
    """One dict per track: id, x, y, speed, heading, category, confirmed, μ CV, μ CT (state [x vx y vy ω])."""
    if len(msg.ids) == 0:
        return []
    s = np.asarray(msg.state, float)
    speed = np.hypot(s[:, 1], s[:, 3])
    heading = np.degrees(np.arctan2(s[:, 3], s[:, 1]))
    rows = []
    for i in np.argsort(msg.ids, kind="stable"):
        rows.append({"id": int(msg.ids[i]), "x": round(float(s[i, 0]), 3), "y": round(float(s[i, 2]), 3),
                     "speed": round(float(speed[i]), 3), "heading_deg": round(float(heading[i]), 1),
                     "category": int(msg.category[i]), "confirmed": bool(msg.confirmed[i]),
                     "mu_cv": round(float(msg.mu[i, 0]), 3), "mu_ct": round(float(msg.mu[i, 1]), 3)})
    return rows


# --------------------------------------------------------------------------- rendering


def plain_lines(snap: Snapshot, elapsed: float) -> list[str]:
    """The non-interactive view: a status line, one line per service, one line per track."""
    state = "connected" if snap.connected else "disconnected"
    confirmed = sum(t["confirmed"] for t in snap.tracks)
    out = [f"t={elapsed:.1f}s {state} scan_hz={snap.scan_hz:.2f} scans={snap.scans} tracks={len(snap.tracks)} "
           f"confirmed={confirmed} categories={snap.categories} nis={snap.nis:.3g} rms={snap.rms:.3g}"]
    for n in snap.nodes:
        out.append(f"  service {n['robot']}/{n['node']} {n['status']} in={n['frames_in']} out={n['frames_out']} "
                   f"invalid={n['invalid']} dropped={n['dropped']} lat={n['latency_ms']}ms cpu={n['cpu']:.2f} "
                   f"rss={n['rss_mb']}MB restarts={n['restarts']}")
    for t in snap.tracks:
        out.append(f"  track {t['id']} x={t['x']:.2f} y={t['y']:.2f} v={t['speed']:.2f} cat={t['category']} "
                   f"{'confirmed' if t['confirmed'] else 'tentative'} mu_cv={t['mu_cv']:.2f} "
                   f"mu_ct={t['mu_ct']:.2f}")
    return out


_STATUS_STYLE = {"up": "green", "stale": "yellow", "no-token": "yellow", "down": "red"}


def rich_view(snap: Snapshot, elapsed: float, title: str = "artrack watch", extra: Any = None) -> Any:
    """The live view: a header, the services table and the tracks table."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    state = Text("connected", style="bold green") if snap.connected else \
        Text(f"disconnected ({snap.age_s:.0f} s)", style="bold red")
    head = Text.assemble((f"{title}  ", "bold"), state,
                         f"   t {elapsed:5.1f} s   scan {snap.scan_hz:5.2f} Hz   scans {snap.scans}"
                         f"   tracks {len(snap.tracks)} ({sum(t['confirmed'] for t in snap.tracks)} confirmed)"
                         f"   categories {snap.categories}   NIS {snap.nis:.3g}   RMS {snap.rms:.3g} m")
    svc = Table(title="services", expand=True, title_justify="left")
    for col in ("service", "status", "in", "out", "invalid", "dropped", "latency ms", "cpu", "rss MB",
                "restarts"):
        svc.add_column(col, justify="left" if col in ("service", "status") else "right")
    for n in snap.nodes:
        svc.add_row(f"{n['robot']}/{n['node']}", Text(n["status"], style=_STATUS_STYLE.get(n["status"], "")),
                    str(n["frames_in"]), str(n["frames_out"]), str(n["invalid"]), str(n["dropped"]),
                    f"{n['latency_ms']:.2f}", f"{n['cpu']:.2f}", f"{n['rss_mb']:.0f}", str(n["restarts"]))
    trk = Table(title="tracks", expand=True, title_justify="left")
    for col in ("id", "x m", "y m", "speed m/s", "heading °", "category", "state", "μ CV", "μ CT"):
        trk.add_column(col, justify="right")
    for t in snap.tracks:
        trk.add_row(str(t["id"]), f"{t['x']:.2f}", f"{t['y']:.2f}", f"{t['speed']:.2f}",
                    f"{t['heading_deg']:.0f}", str(t["category"]),
                    Text("confirmed", style="green") if t["confirmed"] else Text("tentative", style="dim"),
                    f"{t['mu_cv']:.2f}", f"{t['mu_ct']:.2f}")
    parts = [head, svc, trk] + ([extra] if extra is not None else [])
    return Group(*parts)


def snapshot_json(snap: Snapshot, elapsed: float) -> str:
    d = dict(snap.__dict__)
    d["t"] = round(elapsed, 2)
    d["status"] = "connected" if snap.connected else "disconnected"
    return jsonio.dumps(d)


# --------------------------------------------------------------------------- command


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.set_defaults(robot=os.environ.get("ARTRACK_WATCH_ROBOT", "*"))
    p.add_argument("--once", action="store_true", help="print one snapshot (after --settle s) and exit")
    p.add_argument("--settle", type=float, default=2.5, help="with --once: listen this long first")
    p.add_argument("--duration", type=float, default=None, help="exit after this many seconds")
    p.add_argument("--period", type=float, default=1.0, help="refresh period in seconds (default 1)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--plain", action="store_true", help="plain text lines, no live view")
    mode.add_argument("--json", action="store_true", help="one JSON object per refresh")


def watch_settings(args: argparse.Namespace) -> Any:
    # With a laptop config file (deploy/zenoh/laptop.json5) its endpoints apply unless --connect or
    # ARTRACK_ZENOH_CONNECT say otherwise (common.zconfig).
    return settings_from_args(args)


def run(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    robot = args.robot if args.robot == "*" else keys.check_chunk(args.robot, "robot")
    session = open_session(watch_settings(args))
    monitor = BusMonitor(session, fleet=args.fleet, robot=robot)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    started = time.monotonic()
    interactive = not (args.plain or args.json or args.once) and sys.stdout.isatty()

    def emit() -> None:
        snap, elapsed = monitor.snapshot(), time.monotonic() - started
        if args.json:
            print(snapshot_json(snap, elapsed), flush=True)
        else:
            print("\n".join(plain_lines(snap, elapsed)), flush=True)

    try:
        if args.once:
            stop.wait(args.settle)
            emit()
            return 0 if monitor.snapshot().connected else 3
        deadline = started + args.duration if args.duration else math.inf
        if interactive:
            from rich.live import Live

            with Live(rich_view(monitor.snapshot(), 0.0), refresh_per_second=4, screen=False) as live:
                while not stop.is_set() and time.monotonic() < deadline:
                    stop.wait(min(0.25, args.period))
                    live.update(rich_view(monitor.snapshot(), time.monotonic() - started))
        else:
            while not stop.wait(args.period) and time.monotonic() < deadline:
                emit()
        return 0
    finally:
        monitor.close()
        session.close()
