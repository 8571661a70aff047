#!/usr/bin/env python3
"""Run a fleet on one machine: the fleet router, one router per robot and each robot's full pipeline.

    python deploy/fleet/fleet_run.py --out /tmp/artrack-fleet [--duration 60] [--speed 1000]

makes the certificates and configurations with ``make_fleet.py`` (robots r1 and r2, a laptop), starts
``artrack router`` with ``fleet-router.json5`` (mutual TLS, access control), ``r1-router.json5`` and
``r2-router.json5`` (each robot's loopback router, connected to the fleet router over TLS), then for each
robot, as separate processes with ``--robot <robot> --connect tcp/127.0.0.1:<its port>``: ``artrack sim``
(the robot's observer in the shared world, writing S300 telegrams to a pseudo-terminal), ``artrack driver
--serial <pty>``, ``artrack background``, ``artrack classifier --state-dir <out>/state`` and ``artrack
tracker``. r1 runs ``services/sim/scenarios/fleet_robot_a.toml`` and r2 ``fleet_robot_b.toml``: one world
(same targets, same seed) seen by two observers. At the end it prints, as JSON, each classifier's fleet view
(its ``view_digest`` and categories per origin, from the classifier's stats) and whether they agree.

Everything is watched from the laptop: a client with ``laptop-client.json5`` on the fleet router, which
may read the whole fleet and publish nothing. The pieces (:class:`FleetNet`, :class:`RobotPipeline`,
:class:`FleetWatch`) are used by ``tests/test_fleet_sharing.py`` and ``fleet_benefit.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from common import keys, schema  # noqa: E402
from common.net import free_port, wait_port  # noqa: E402
from common.processes import stop_process, stop_processes  # noqa: E402
from common.zconfig import ZenohSettings, open_session  # noqa: E402
from services.eval.distributed import artrack  # noqa: E402
from services.eval.scoring import to_truth_frame  # noqa: E402

MAKE_FLEET = ROOT / "deploy" / "fleet" / "make_fleet.py"
SCENARIOS = ROOT / "services" / "sim" / "scenarios"
FLEET_SCENARIOS = {"r1": SCENARIOS / "fleet_robot_a.toml", "r2": SCENARIOS / "fleet_robot_b.toml"}
GATE_M = 0.5  # a confirmed track counts as tracking a target within this distance (DESIGN §6)


class Processes:
    """Child processes started here, by name; logs in ``logdir/<name>.log``; stopped in reverse order."""

    def __init__(self, logdir: Path) -> None:
        self.logdir = logdir
        logdir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.env = dict(os.environ)
        self.env["PYTHONPATH"] = str(ROOT)
        for k in ("ARTRACK_ZENOH_CONNECT", "ARTRACK_ZENOH_CONFIG", "ARTRACK_ROBOT", "ARTRACK_FLEET"):
            self.env.pop(k, None)

    def start(self, name: str, cmd: list[str]) -> subprocess.Popen[bytes]:
        if name in self.procs and self.procs[name].poll() is None:
            raise RuntimeError(f"{name} is already running")
        with (self.logdir / f"{name}.log").open("ab") as log:
            p = subprocess.Popen(cmd, cwd=ROOT, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL)
        self.procs[name] = p
        return p

    def log_tail(self, name: str, n: int = 2000) -> str:
        return (self.logdir / f"{name}.log").read_text(errors="replace")[-n:]

    def check_alive(self, names: list[str] | None = None) -> None:
        for name, p in self.procs.items():
            if (names is None or name in names) and p.poll() is not None and p.returncode != 0:
                raise RuntimeError(f"{name} exited with {p.returncode}:\n{self.log_tail(name)}")

    def kill9(self, name: str) -> None:
        p = self.procs[name]
        p.send_signal(signal.SIGKILL)
        p.wait()

    def signal(self, name: str, sig: signal.Signals) -> None:
        p = self.procs[name]
        if p.poll() is None:
            p.send_signal(sig)

    def stop(self, name: str, timeout: float = 5.0) -> None:
        p = self.procs[name]
        if p.poll() is None:
            p.send_signal(signal.SIGCONT)  # a stopped (SIGSTOP) process cannot act on SIGTERM
        stop_process(p, timeout)

    def stop_all(self, timeout: float = 5.0) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)  # a stopped (SIGSTOP) process cannot act on SIGTERM
        stop_processes(reversed(list(self.procs.values())), timeout)


@dataclass
class FleetNet:
    """Certificates, configurations and the routers of a fleet on loopback."""

    out: Path
    procs: Processes
    robots: list[str]
    fleet: str = keys.DEFAULT_FLEET
    fleet_port: int = field(default_factory=free_port)
    robot_ports: dict[str, int] = field(default_factory=dict)

    def make(self) -> FleetNet:
        for r in self.robots:
            self.robot_ports.setdefault(r, free_port())
        subprocess.run([sys.executable, str(MAKE_FLEET), "--out", str(self.out), "--fleet", self.fleet,
                        "--robots", *self.robots, "--laptops", "laptop", "--fleet-port", str(self.fleet_port),
                        "--robot-ports", *(str(self.robot_ports[r]) for r in self.robots)],
                       check=True, capture_output=True)
        return self

    def start_fleet_router(self) -> None:
        self.procs.start("fleet-router", artrack("router", "--robot", "fleet-router", "--fleet", self.fleet,
                                                 "--zenoh-config", str(self.out / "fleet-router.json5")))
        wait_port(self.fleet_port)

    def start_robot_router(self, robot: str, *, standalone: bool = False) -> None:
        """The robot's loopback router; ``standalone``: not connected to the fleet (a robot on its own)."""
        if standalone:
            cmd = artrack("router", "--robot", robot, "--fleet", self.fleet, "--listen",
                          self.endpoint(robot))
        else:
            cmd = artrack("router", "--robot", robot, "--fleet", self.fleet, "--zenoh-config",
                          str(self.out / f"{robot}-router.json5"))
        self.procs.start(f"{robot}-router", cmd)
        wait_port(self.robot_ports[robot])

    def endpoint(self, robot: str) -> str:
        return f"tcp/127.0.0.1:{self.robot_ports[robot]}"

    def laptop_session(self) -> zenoh.Session:
        return open_session(ZenohSettings(mode="client", connect=[],
                                          config_file=str(self.out / "laptop-client.json5")))

    def robot_session(self, robot: str) -> zenoh.Session:
        return open_session(ZenohSettings(mode="client", connect=[self.endpoint(robot)]))


@dataclass
class RobotPipeline:
    """One robot's sim → driver (pty) → background → classifier → tracker, each its own process."""

    procs: Processes
    robot: str
    endpoint: str
    scenario: Path
    state_dir: Path
    fleet: str = keys.DEFAULT_FLEET
    duration_s: float | None = None
    speed: float = 1000.0
    lockstep: bool = True
    rate_hz: float = 12.5

    def name(self, node: str) -> str:
        return f"{self.robot}-{node}"

    def bus_args(self) -> list[str]:
        return ["--robot", self.robot, "--fleet", self.fleet, "--connect", self.endpoint]

    def start_classifier(self) -> None:
        self.procs.start(self.name("classifier"), artrack("classifier", *self.bus_args(), "--state-dir",
                                                          str(self.state_dir)))

    def start_services(self) -> None:
        """Background, classifier and tracker (they wait for data)."""
        self.procs.start(self.name("background"), artrack("background", *self.bus_args()))
        self.start_classifier()
        self.procs.start(self.name("tracker"), artrack("tracker", *self.bus_args()))

    def start_source(self) -> None:
        """The simulated robot and the driver reading its pseudo-terminal like a serial port."""
        pty = self.state_dir.parent / f"pty-{self.robot}"
        sim = ["sim", str(self.scenario), *self.bus_args(), "--pty-link", str(pty), "--speed", repr(self.speed)]
        if self.lockstep:
            sim.append("--lockstep")
        if self.duration_s is not None:
            sim += ["--duration", repr(self.duration_s)]
        self.procs.start(self.name("sim"), artrack(*sim))
        deadline = time.monotonic() + 30.0
        while not pty.exists():
            self.procs.check_alive([self.name("sim")])
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.robot}: the simulator made no pseudo-terminal")
            time.sleep(0.05)
        self.procs.start(self.name("driver"), artrack("driver", *self.bus_args(), "--serial", str(pty),
                                                      "--clock", "scan", "--set", f"scanner.rate_hz={self.rate_hz!r}"))

    def start(self) -> None:
        self.start_services()
        self.start_source()

    def sim_done(self) -> bool:
        p = self.procs.procs.get(self.name("sim"))
        return p is not None and p.poll() is not None

    def nodes(self) -> list[str]:
        return [self.name(n) for n in ("sim", "driver", "background", "classifier", "tracker")]


@dataclass
class FirstConfirmed:
    """Per robot: the first frame at which a confirmed track lay within ``GATE_M`` of a true target of each
    kind, and the first frame each kind was in the robot's view (a beam hit it)."""

    tracked: dict[str, int] = field(default_factory=dict)
    visible: dict[str, int] = field(default_factory=dict)
    #: clusters of the first ``early_frames`` frames: all, with a category (≥ 0), in a dominant category
    early_frames: int = 125
    early_clusters: dict[str, int] = field(default_factory=lambda: {"all": 0, "categorised": 0, "dominant": 0})
    truth: dict[int, schema.Truth] = field(default_factory=dict)
    tracks: dict[int, schema.Tracks] = field(default_factory=dict)
    frames: int = 0

    def scan_of(self, stamp: float, rate_hz: float) -> int:
        return int(round(stamp * rate_hz))

    def on_truth(self, msg: schema.Truth) -> None:
        k = int(msg.scan_seq)
        ids = np.asarray(msg.ids)
        hit = np.asarray(msg.beam_hit)
        for i, kind in zip(ids, msg.kinds, strict=True):
            if kind not in self.visible and np.count_nonzero(hit == i) > 0:
                self.visible[kind] = k
        self.truth[k] = msg
        self._pair(k)

    def on_clusters(self, msg: schema.Clusters, rate_hz: float) -> None:
        if self.scan_of(float(msg.stamp), rate_hz) < self.early_frames:
            cat = np.asarray(msg.category)
            self.early_clusters["all"] += int(cat.size)
            self.early_clusters["categorised"] += int(np.count_nonzero(cat >= 0))
            self.early_clusters["dominant"] += int(np.count_nonzero(np.asarray(msg.dominant)))

    def clusters_handler(self, rate_hz: float) -> Callable[[schema.Clusters], None]:
        return lambda msg: self.on_clusters(msg, rate_hz)

    def tracks_handler(self, rate_hz: float) -> Callable[[schema.Tracks], None]:
        return lambda msg: self.on_tracks(msg, rate_hz)

    def on_tracks(self, msg: schema.Tracks, rate_hz: float) -> None:
        k = self.scan_of(float(msg.stamp), rate_hz)
        self.tracks[k] = msg
        self.frames = max(self.frames, k + 1)
        self._pair(k)

    def _pair(self, k: int) -> None:
        if k not in self.truth or k not in self.tracks:
            return
        truth, tracks = self.truth.pop(k), self.tracks.pop(k)
        conf = np.asarray(tracks.confirmed, dtype=bool)
        if not conf.any() or len(truth.ids) == 0:
            return
        # the tracker's absolute frame (the background's pose estimate) put into the world frame
        pos, _ = to_truth_frame(np.asarray(tracks.state)[conf], np.asarray(tracks.pose),
                                np.asarray(truth.observer))
        tp = np.asarray(truth.poses)[:, :2]
        d = np.sqrt(((tp[:, None, :] - pos[None, :, :]) ** 2).sum(axis=-1)).min(axis=1)
        for kind, dist in zip(truth.kinds, d, strict=True):
            if dist <= GATE_M and kind not in self.tracked:
                self.tracked[kind] = k


class FleetWatch:
    """What the laptop sees: every robot's classifier stats and models, sim progress, and (optionally) the
    first confirmed track of each kind per robot."""

    def __init__(self, session: zenoh.Session, fleet: str = keys.DEFAULT_FLEET, rate_hz: float = 12.5,
                 track_robots: tuple[str, ...] = ()) -> None:
        self.session, self.fleet, self.rate_hz = session, fleet, rate_hz
        self.lock = threading.Lock()
        self.errors = 0
        self.stats: dict[tuple[str, str], schema.Stats] = {}
        self.models: dict[str, schema.Model] = {}
        self.model_log: list[tuple[float, schema.Model]] = []  # (monotonic arrival, model)
        self.first: dict[str, FirstConfirmed] = {r: FirstConfirmed() for r in track_robots}
        self.alive_at: dict[str, float] = {}  # monotonic time each robot's classifier token last appeared
        self._generation: dict[tuple[str, str], float] = {}
        self.subs: list[Any] = [
            session.declare_subscriber(f"{fleet}/*/*/stats", self._on(schema.Stats, self._stats)),
            session.declare_subscriber(keys.fleet_model_selector(fleet), self._on(schema.Model, self._model)),
            session.liveliness().declare_subscriber(f"{fleet}/*/classifier/alive", self._on_alive),
        ]
        for r in track_robots:
            first = self.first[r]
            self.subs.append(session.declare_subscriber(keys.key(fleet, r, *keys.TRUTH),
                                                        self._on(schema.Truth, first.on_truth)))
            self.subs.append(session.declare_subscriber(keys.key(fleet, r, *keys.TRACKS),
                                                        self._on(schema.Tracks, first.tracks_handler(rate_hz))))
            self.subs.append(session.declare_subscriber(keys.key(fleet, r, *keys.CLUSTERS),
                                                        self._on(schema.Clusters, first.clusters_handler(rate_hz))))

    def _on(self, cls: type[schema.Message], fn: Callable[[Any], None]) -> Callable[[zenoh.Sample], None]:
        def handler(sample: zenoh.Sample) -> None:
            try:
                msg = schema.decode(sample.payload.to_bytes(), cls)
                with self.lock:
                    fn(msg)
            except Exception:  # a bad sample must not kill the watch; counted
                self.errors += 1
        return handler

    def _on_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            with self.lock:
                self.alive_at[keys.split(str(sample.key_expr))[1]] = time.monotonic()

    def _stats(self, msg: schema.Stats) -> None:
        since = self._generation.get((msg.robot, msg.node))
        if since is not None and msg.uptime_s > time.monotonic() - since + 0.5:
            return  # from the process that was running before :meth:`forget`
        self.stats[(msg.robot, msg.node)] = msg

    def forget(self, robot: str, node: str) -> None:
        """Drop what ``robot``'s ``node`` reported so far, and ignore stats of processes started before now
        (call it when that service is restarted)."""
        with self.lock:
            self.stats.pop((robot, node), None)
            self._generation[(robot, node)] = time.monotonic()
            if node == "classifier":
                self.alive_at.pop(robot, None)

    def _model(self, msg: schema.Model) -> None:
        cur = self.models.get(msg.origin)
        if cur is None or msg.version >= cur.version:
            self.models[msg.origin] = msg
        self.model_log.append((time.monotonic(), msg))

    def extra(self, robot: str, node: str) -> dict[str, Any]:
        with self.lock:
            s = self.stats.get((robot, node))
            return dict(s.extra) if s is not None else {}

    def stats_of(self, robot: str, node: str) -> schema.Stats | None:
        with self.lock:
            return self.stats.get((robot, node))

    def view(self, robot: str) -> tuple[str | None, dict[str, int]]:
        """(view_digest, categories per origin) of ``robot``'s classifier, from its latest stats."""
        e = self.extra(robot, "classifier")
        return e.get("view_digest"), dict(e.get("view_origins") or {})

    def expected_digest(self) -> str:
        """The digest of the merge of the latest model the laptop saw from every robot."""
        from services.classifier.model import merge_models

        with self.lock:
            models = dict(self.models)
        return merge_models(models).digest()

    def latest_model(self, robot: str) -> schema.Model | None:
        with self.lock:
            return self.models.get(robot)

    def models_since(self, robot: str, since: float) -> list[schema.Model]:
        """The models ``robot`` published that arrived after monotonic time ``since``, in arrival order."""
        with self.lock:
            return [m for t, m in self.model_log if t > since and m.origin == robot]

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def wait_for(cond: Callable[[], bool], timeout: float, procs: Processes | None = None, what: str = "",
             period: float = 0.1) -> float:
    """Poll ``cond`` until true; the seconds it took. TimeoutError (with ``what``) if it never holds."""
    t0 = time.monotonic()
    while not cond():
        if procs is not None:
            procs.check_alive()
        if time.monotonic() - t0 > timeout:
            raise TimeoutError(f"not within {timeout} s: {what}")
        time.sleep(period)
    return time.monotonic() - t0


def wait_alive(session: zenoh.Session, fleet: str, robot: str, nodes: tuple[str, ...], timeout: float = 30.0,
               procs: Processes | None = None) -> None:
    def all_alive() -> bool:
        got = set()
        for reply in session.liveliness().get(f"{fleet}/{robot}/*/alive", timeout=1.0):
            if reply.ok is not None:
                got.add(keys.split(str(reply.ok.key_expr))[2])
        return set(nodes) <= got

    wait_for(all_alive, timeout, procs, f"{robot}: {nodes} alive", period=0.2)


def targets_gone_frame(scenarios: list[Path]) -> int:
    """The first frame after which no beam of any of these observers hits a target again (the simulator run
    in process, without telegrams): from then on nothing moves in sight and learning stops."""
    from services.sim.scenario import load_scenario
    from services.sim.simulator import Simulator

    last = -1
    for path in scenarios:
        for f in Simulator(load_scenario(path), telegrams=False).frames():
            if np.any(f.beam_hit > 0):
                last = max(last, f.index)
    return last + 1


def same_views(watch: FleetWatch, robots: list[str]) -> bool:
    """Every robot's classifier reports the same view, and it is the merge of all robots' latest models."""
    digests = {watch.view(r)[0] for r in robots}
    return len(digests) == 1 and None not in digests and digests == {watch.expected_digest()}


def two_robot_run(out: Path, duration_s: float, speed: float,
                  scenarios: dict[str, Path] | None = None) -> dict[str, Any]:
    """The two-robot scenario to the end of both simulations; the classifiers' views at the end."""
    out = out.resolve()
    scenarios = scenarios or FLEET_SCENARIOS
    procs = Processes(out / "logs")
    net = FleetNet(out / "fleet", procs, ["r1", "r2"]).make()
    watch: FleetWatch | None = None
    laptop: zenoh.Session | None = None
    try:
        net.start_fleet_router()
        for r in net.robots:
            net.start_robot_router(r)
        laptop = net.laptop_session()
        watch = FleetWatch(laptop, net.fleet, track_robots=tuple(net.robots))
        pipes = [RobotPipeline(procs, r, net.endpoint(r), scenarios[r], out / "state", net.fleet,
                               duration_s=duration_s, speed=speed) for r in net.robots]
        for p in pipes:
            p.start_services()
        for p in pipes:
            wait_alive(laptop, net.fleet, p.robot, ("background", "classifier", "tracker"), procs=procs)
        t0 = time.monotonic()
        for p in pipes:
            p.start_source()
        wait_for(lambda: all(p.sim_done() for p in pipes), 30 + 20 * duration_s, procs, "both simulations end",
                 period=0.5)
        run_s = time.monotonic() - t0
        try:
            settle: float | None = round(wait_for(lambda: same_views(watch, net.robots), 10.0), 2)
        except TimeoutError:
            settle = None
        return {
            "wall_s": round(run_s, 1), "views_agree": settle is not None, "views_agree_after_s": settle,
            "expected_digest": watch.expected_digest(),
            "views": {r: {"digest": watch.view(r)[0], "per_origin": watch.view(r)[1]} for r in net.robots},
            "first_confirmed_frame": {r: watch.first[r].tracked for r in net.robots},
            "first_visible_frame": {r: watch.first[r].visible for r in net.robots},
            "logs": str(procs.logdir),
        }
    finally:
        if watch is not None:
            watch.close()
        if laptop is not None:
            laptop.close()
        procs.stop_all()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="folder for certificates, configs, state and logs")
    p.add_argument("--duration", type=float, default=60.0, help="simulated seconds (default 60)")
    p.add_argument("--speed", type=float, default=1000.0,
                   help="sim real-time factor; the sims run in lockstep with their pipelines (default 1000)")
    p.add_argument("--scenarios", nargs=2, type=Path, default=None, metavar=("R1", "R2"),
                   help="scenario files of r1 and r2 (default fleet_robot_a.toml, fleet_robot_b.toml)")
    args = p.parse_args(argv)
    scenarios = dict(zip(("r1", "r2"), args.scenarios, strict=True)) if args.scenarios else None
    print(json.dumps(two_robot_run(args.out, args.duration, args.speed, scenarios), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
