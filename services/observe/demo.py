"""`artrack demo [--duration S]`: the embedded default, the whole system on one machine.

Writes a supervisord config into ``REPORT/run/`` and runs the real supervisord (``supervisord -n``) with
one program per process: ``router`` (tcp/127.0.0.1:7447, or a free port when that is taken), ``recorder``
(``artrack record -o REPORT/run/run.mcap``), ``tracker``, ``classifier`` (state in ``REPORT/run/state``),
``background``, ``driver`` (reading the simulator's pseudo-terminal ``REPORT/run/s300`` as a serial port)
and ``sim`` (the bundled paper scenario, or ``--scenario``). Every program restarts on a crash
(``autorestart``, ``startretries``); the sim is started once the others are on the bus, and ends the run.

While it runs the terminal shows the frames, tracks, categories and each service's health (liveliness,
stats, supervisord state, restarts); without a terminal (CI, pipes) it prints a plain line every two
seconds. At the end it stops the programs source first and recorder last, shuts supervisord down, and
writes the report of ``artrack eval REPORT/run/run.mcap --out REPORT --score-recorded`` (metrics.json,
tracks.jsonl, truth.jsonl, figures) plus ``REPORT/services.json``, and prints the report's path.
Ctrl-C (or SIGTERM) ends the run early and still writes the report; a second Ctrl-C skips the report.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from common import keys
from common.config import ENV_PREFIX, add_params_arguments, params_from_args
from common.zconfig import ZenohSettings, open_session
from services.eval.sources import scenario_scanner
from services.observe.supervisor import EXITED, FATAL, RUNNING, STOPPED, Program, Supervisord, render_config
from services.observe.watch import BusMonitor, Snapshot, plain_lines, rich_view
from services.sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_PORT = 7447
#: Programs that must be on the bus (liveliness token) before the simulator starts.
PIPELINE = ("router", "recorder", "tracker", "classifier", "background", "driver")
#: Stop order at the end: the source first, the recorder last so that it records everything.
STOP_ORDER = ("sim", "driver", "background", "classifier", "tracker", "recorder", "router")


@dataclass
class DemoPlan:
    report_dir: Path
    run_dir: Path
    socket_path: Path
    port: int
    robot: str
    fleet: str
    scenario: str
    duration: float
    params_file: Path  # the effective parameter tree of every program ($ARTRACK_PARAMS)

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    @property
    def recording(self) -> Path:
        return self.run_dir / "run.mcap"


def port_is_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def pick_port(wanted: int) -> int:
    if wanted and port_is_free(wanted):
        return wanted
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def artrack(*args: str) -> list[str]:
    """An artrack command line with this interpreter (no dependence on PATH)."""
    return [sys.executable, "-m", "services.cli", *args]


def programs(plan: DemoPlan) -> list[Program]:
    """The supervisord programs of the demo. Clients reach the router through ARTRACK_ZENOH_CONNECT."""
    client = {"ARTRACK_ZENOH_CONNECT": plan.endpoint}
    ident = ("--robot", plan.robot, "--fleet", plan.fleet)

    def program(name: str, priority: int, *argv: str, env: dict[str, str] | None = None,
                **kw: Any) -> Program:
        return Program(name, artrack(*argv, *ident), priority=priority, directory=str(ROOT), startretries=5,
                       startsecs=1, environment=client if env is None else env, **kw)

    return [
        program("router", 10, "router", "--listen", plan.endpoint, env={}),
        program("recorder", 20, "record", "-o", str(plan.recording), stopwaitsecs=15),
        program("tracker", 30, "tracker", "--state-dir", str(plan.run_dir / "state")),
        program("classifier", 31, "classifier", "--state-dir", str(plan.run_dir / "state")),
        program("background", 32, "background"),
        program("driver", 40, "driver", "--serial", str(plan.run_dir / "s300"), "--clock", "scan"),
        # The source: started by the demo once the pipeline is up; its normal end is not restarted.
        program("sim", 50, "sim", plan.scenario, "--pty-link", str(plan.run_dir / "s300"),
                "--duration", f"{plan.duration:g}", autostart=False, autorestart="unexpected"),
    ]


def make_plan(args: argparse.Namespace) -> DemoPlan:
    report = Path(args.out) if args.out else Path("reports") / f"demo-{datetime.now():%Y%m%d-%H%M%S}"
    report = report.resolve()
    run_dir = report / "run"
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "state").mkdir(exist_ok=True)
    sock = run_dir / "supervisor.sock"
    if len(str(sock)) > 100:  # AF_UNIX paths are limited to 108 bytes
        sock = Path(tempfile.mkdtemp(prefix="artrack-demo-")) / "supervisor.sock"
    # the tree of every program, as `artrack eval` builds it for the scenario (its scanner over the preset)
    params = params_from_args(args, base=scenario_scanner(load_scenario(args.scenario)))
    params_file = run_dir / "params.toml"
    params_file.write_text(params.to_toml(), encoding="utf-8")
    return DemoPlan(report_dir=report, run_dir=run_dir, socket_path=sock, port=pick_port(args.port),
                    robot=keys.check_chunk(args.robot, "robot"), fleet=keys.check_chunk(args.fleet, "fleet"),
                    scenario=args.scenario, duration=float(args.duration), params_file=params_file)


def child_env(plan: DemoPlan) -> dict[str, str]:
    """Our environment without Zenoh and parameter overrides (the demo sets its own: the endpoint per
    program, the parameter tree in ``$ARTRACK_PARAMS``)."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("ARTRACK_ZENOH_CONNECT", "ARTRACK_ZENOH_LISTEN", "ARTRACK_ZENOH_CONFIG", "ARTRACK_PRESET")
           and not k.upper().startswith(ENV_PREFIX)}
    env["ARTRACK_PARAMS"] = str(plan.params_file)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("ARTRACK_LOG_LEVEL", "info")
    return env


# --------------------------------------------------------------------------- progress


class Progress:
    """Supervisord states and restart counts (a program's pid changed) beside the bus view."""

    def __init__(self, sup: Supervisord) -> None:
        self.sup = sup
        self.pids: dict[str, int] = {}
        self.restarts: dict[str, int] = {}
        self.states: dict[str, str] = {}

    def poll(self) -> None:
        for p in self.sup.processes():
            name, pid, state = p["name"], int(p.get("pid") or 0), p["statename"]
            if pid and self.pids.get(name) not in (None, 0, pid):
                self.restarts[name] = self.restarts.get(name, 0) + 1
            if pid:
                self.pids[name] = pid
            self.states[name] = state

    def line(self) -> str:
        return " ".join(f"{n}={self.states[n]}" + (f"(restarts={self.restarts[n]})" if self.restarts.get(n) else "")
                        for n in STOP_ORDER[::-1] if n in self.states)

    def table(self) -> Any:
        from rich.table import Table
        t = Table(title="supervisord", expand=True, title_justify="left")
        for col in ("program", "state", "pid", "restarts"):
            t.add_column(col)
        for n in STOP_ORDER[::-1]:
            if n in self.states:
                style = "green" if self.states[n] == RUNNING else "yellow"
                t.add_row(n, f"[{style}]{self.states[n]}[/]", str(self.pids.get(n, "")),
                          str(self.restarts.get(n, 0)))
        return t


def demo_line(snap: Snapshot, elapsed: float, progress: Progress) -> str:
    head = plain_lines(snap, elapsed)[0]
    return f"demo {head} | {progress.line()}"


# --------------------------------------------------------------------------- the run


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=60.0, help="simulated seconds (default 60)")
    p.add_argument("--scenario", default="paper",
                   help="scenario .toml or bundled name (paper, static, crowded_lab, new_shape)")
    p.add_argument("--out", default=None, metavar="DIR", help="report folder (default reports/demo-<time>)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help="router port on 127.0.0.1 (default 7447; a free one if that is taken)")
    p.add_argument("--robot", default=os.environ.get("ARTRACK_ROBOT") or keys.default_robot())
    p.add_argument("--fleet", default=os.environ.get("ARTRACK_FLEET", keys.DEFAULT_FLEET))
    p.add_argument("--plain", action="store_true", help="plain progress lines even on a terminal")
    p.add_argument("--no-report", action="store_true", help="skip `artrack eval` at the end")
    p.add_argument("--ready-timeout", type=float, default=60.0,
                   help="longest wait for the pipeline to be on the bus before the sim starts")
    add_params_arguments(p)


def run(args: argparse.Namespace) -> int:
    plan = make_plan(args)
    env = child_env(plan)
    conf = plan.run_dir / "supervisord.conf"
    conf.write_text(render_config(programs(plan), socket_path=plan.socket_path, log_dir=plan.run_dir / "logs",
                                  pidfile=plan.run_dir / "supervisord.pid"))
    (plan.run_dir / "logs").mkdir(exist_ok=True)
    interactive = sys.stdout.isatty() and not args.plain
    print(f"artrack demo: {plan.scenario} for {plan.duration:g} s, router {plan.endpoint}", flush=True)
    print(f"supervisor unix://{plan.socket_path}  config {conf}", flush=True)

    stops = 0
    stop = threading.Event()

    def on_signal(_signum: int, _frame: Any) -> None:
        nonlocal stops
        stops += 1
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    sup = Supervisord(conf, plan.socket_path, log_path=plan.run_dir / "logs" / "supervisord.out", env=env)
    session = None
    live: _Display | None = None
    monitor: BusMonitor | None = None
    progress = Progress(sup)
    started = time.monotonic()
    summary: dict[str, Any] = {}
    try:
        try:
            sup.wait_ready()
        except (RuntimeError, TimeoutError) as exc:
            print(f"artrack demo: {exc} ({plan.run_dir / 'logs' / 'supervisord.out'})", file=sys.stderr)
            return 1
        session = open_session(ZenohSettings(mode="client", connect=[plan.endpoint]))
        monitor = BusMonitor(session, fleet=plan.fleet, robot=plan.robot)
        live = _Display(interactive)
        # 1. the pipeline comes up; 2. the sim runs the scenario; 3. drain.
        deadline = time.monotonic() + args.ready_timeout
        while not stop.is_set() and time.monotonic() < deadline:
            progress.poll()
            alive = monitor.alive_nodes()
            live.show(monitor.snapshot(), time.monotonic() - started, progress, "starting")
            if alive >= set(PIPELINE):
                break
            stop.wait(0.25)
        else:
            if not stop.is_set():
                missing = sorted(set(PIPELINE) - monitor.alive_nodes())
                live.note(f"not on the bus after {args.ready_timeout:g} s: {', '.join(missing)}; starting anyway")
        sim_started = time.monotonic()
        if not stop.is_set():
            sup.server.startProcess("sim", False)
        while not stop.is_set():
            progress.poll()
            now = time.monotonic()
            live.show(monitor.snapshot(), now - started, progress, "running")
            sim_state = progress.states.get("sim")
            if now - sim_started > 3.0 and sim_state in (EXITED, STOPPED, FATAL):
                break
            if now - sim_started > plan.duration + 60.0:  # the sim never ended: do not hang
                live.note("the simulator did not finish in time; stopping")
                break
            stop.wait(0.25)
        # Let the last scans flow through the pipeline before stopping it.
        scans = -1
        drain_end = time.monotonic() + 5.0
        while stops < 2 and time.monotonic() < drain_end:
            snap = monitor.snapshot()
            if snap.tracks_msgs == scans:
                break
            scans = snap.tracks_msgs
            time.sleep(0.5)
        progress.poll()
        summary = _summary(plan, monitor, progress, time.monotonic() - sim_started)
        live.close(monitor.snapshot(), time.monotonic() - started, progress)
        live = None
    finally:
        if live is not None:
            live.abort()
        sup.stop_in_order(STOP_ORDER)
        sup.shutdown()
        if monitor is not None:
            monitor.close()
        if session is not None:
            session.close()
        for s, h in old.items():
            signal.signal(s, h)
    (plan.report_dir / "services.json").write_text(json.dumps(summary, indent=2, default=str))
    if not plan.recording.exists():
        print(f"artrack demo: no recording was written ({plan.recording}); see {plan.run_dir / 'logs'}",
              file=sys.stderr)
        return 1
    if args.no_report or stops >= 2:
        print(f"recording: {plan.recording}")
        return 0
    rc = write_report(plan)
    print(f"report: {plan.report_dir}", flush=True)
    return rc


def _summary(plan: DemoPlan, monitor: BusMonitor, progress: Progress, elapsed: float) -> dict[str, Any]:
    snap = monitor.snapshot()
    return {"scenario": plan.scenario, "duration_s": plan.duration, "elapsed_s": round(elapsed, 2),
            "router": plan.endpoint, "robot": plan.robot, "fleet": plan.fleet, "scans": snap.scans,
            "tracks_messages": snap.tracks_msgs, "categories": snap.categories,
            "services": {n["node"]: {**n, "supervisord": progress.states.get(n["node"]),
                                     "restarts_supervisord": progress.restarts.get(n["node"], 0)}
                         for n in snap.nodes},
            "stats_seen": sorted(monitor.nodes_with_stats())}


def write_report(plan: DemoPlan) -> int:
    """`artrack eval` on the recording, in its own process (matplotlib and the eval stages stay out of
    this one)."""
    cmd = artrack("eval", str(plan.recording), "--out", str(plan.report_dir), "--score-recorded")
    print("writing the report: " + " ".join(cmd[2:]), flush=True)
    try:
        res = subprocess.run(cmd, cwd=str(ROOT), env=child_env(plan), timeout=600)
    except subprocess.TimeoutExpired:
        print("artrack eval took longer than 10 minutes; stopped", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"report interrupted; the recording is {plan.recording}", file=sys.stderr)
        return 130
    if res.returncode != 0:
        print(f"artrack eval failed with exit code {res.returncode}", file=sys.stderr)
    return res.returncode


class _Display:
    """rich Live on a terminal; a plain line every two seconds otherwise."""

    def __init__(self, interactive: bool) -> None:
        self.interactive = interactive
        self.live: Any = None
        self.last = -1e9
        self.notes: list[str] = []
        if interactive:
            from rich.live import Live
            self.live = Live(refresh_per_second=4, transient=False)
            self.live.start()

    def note(self, text: str) -> None:
        self.notes.append(text)
        if not self.interactive:
            print(f"demo: {text}", flush=True)

    def show(self, snap: Snapshot, elapsed: float, progress: Progress, phase: str) -> None:
        if self.interactive:
            from rich.console import Group
            from rich.text import Text
            extra = Group(progress.table(), *(Text(n, style="yellow") for n in self.notes))
            self.live.update(rich_view(snap, elapsed, title=f"artrack demo ({phase})", extra=extra))
        elif time.monotonic() - self.last >= 2.0:
            self.last = time.monotonic()
            print(demo_line(snap, elapsed, progress), flush=True)

    def close(self, snap: Snapshot, elapsed: float, progress: Progress) -> None:
        if self.interactive:
            self.show(snap, elapsed, progress, "done")
            self.live.stop()
        else:
            print(demo_line(snap, elapsed, progress), flush=True)

    def abort(self) -> None:
        if self.live is not None:
            self.live.stop()
