"""Fleet runs on one machine: the fleet router, one router per robot and each robot's full pipeline, all
real processes on loopback (:class:`common.launch.Launcher`), watched from the laptop.

    python -m services.eval.fleet run --out /tmp/artrack-fleet [--duration 60] [--speed 1000]
    python -m services.eval.fleet benefit --out /tmp/artrack-benefit [--seeds 10 11 12] [--duration 40]
    python -m services.eval.fleet benefit --in-process --out DIR [--pairs A:B ...] [--params FILE]

Both make the certificates and configurations with ``deploy/fleet/make_fleet.py`` (robots r1 and r2, a
laptop; the operator's tool for a real fleet), start ``artrack router`` with ``fleet-router.json5``
(mutual TLS, access control), ``r1-router.json5`` and ``r2-router.json5`` (each robot's loopback router,
connected to the fleet router over TLS), then for each robot, as separate processes with ``--robot <robot>
--connect tcp/127.0.0.1:<its port>``: ``artrack sim`` (the robot's observer in the shared world, writing
S300 telegrams to a pseudo-terminal), ``artrack driver --serial <pty>``, ``artrack background``,
``artrack classifier --state-dir <out>/state`` and ``artrack tracker``; every process with the same
parameter tree (``--params``, ``--set``: ``<out>/logs/params.toml``). r1 runs
``services/sim/scenarios/fleet_robot_a.toml`` and r2 ``fleet_robot_b.toml``: one world (same targets, same
seed) seen by two observers.

- ``run``: both robots to the end of their simulations; prints, as JSON, each classifier's fleet view (its
  ``view_digest`` and categories per origin, from the classifier's stats) and whether they agree.
- ``benefit``: does robot B confirm its first tracks sooner with robot A's model? For each seed (the
  scenarios' ``seed`` replaced; the world stays the same), two runs of robot B's pipeline (sim in lockstep,
  so that both see exactly the same frames). **fleet**: robot A (r1) runs its scenario first and learns;
  its classifier stays up; then B (r2) starts with an empty model file, queries the fleet at start
  (``<fleet>/*/classifier/model``, through r2's router and the fleet router over mutual TLS), merges A's
  model and classifies with it from frame 0. **alone**: B's router on no fleet, an empty model file. For
  both, the laptop-side watcher pairs B's ``Tracks`` with the simulator's ``Truth`` of the same scan and
  records the first frame at which a confirmed track lies within 0.5 m of a target of each kind (person,
  robot), in the world frame. Prints one JSON object (also written to ``--out/benefit.json``).
- ``benefit --in-process``: the same question on pairs of scenes "A:B" (scenarios, augmented recordings,
  ``gen:N`` procedural development scenes) with the in-process chain (:func:`benefit_in_process`): A learns,
  B's classifier starts from A's final model merged as the classifier service merges it; B's false tracks in
  its first minute, its first confirmed track of each kind A has seen, and how many of its clusters on true
  targets fall into A's categories, fleet and alone. On the two-robot scenario it gives the distributed
  harness's first confirmed frames (docs/fleet.md).

Everything is watched from the laptop: a client with ``laptop-client.json5`` on the fleet router, which may
read the whole fleet and publish nothing. The pieces (:class:`FleetNet`, :class:`RobotPipeline`,
:class:`FleetWatch`) are used by ``tests/test_fleet_sharing.py``; docs/fleet.md gives the measured figures.
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common import jsonio, keys, schema
from common.config import Params, ScannerParams, add_params_arguments, params_from_args
from common.launch import Launcher
from common.net import free_port
from common.zconfig import ZenohSettings, open_session
from services.classifier.model import motion_of, unverified_of
from services.eval.scoring import to_truth_frame

ROOT = Path(__file__).resolve().parents[2]
MAKE_FLEET = ROOT / "deploy" / "fleet" / "make_fleet.py"
SCENARIOS = ROOT / "services" / "sim" / "scenarios"
FLEET_SCENARIOS = {"r1": SCENARIOS / "fleet_robot_a.toml", "r2": SCENARIOS / "fleet_robot_b.toml"}
PIPELINE = ("background", "classifier", "tracker")
GATE_M = 0.5  # a confirmed track counts as tracking a target within this distance (DESIGN §6)


@dataclass
class FleetNet:
    """Certificates, configurations and the routers of a fleet on loopback."""

    out: Path
    procs: Launcher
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
        self.procs.start_router("fleet-router", self.fleet_port, "--robot", "fleet-router", "--fleet", self.fleet,
                                zenoh_config=self.out / "fleet-router.json5")

    def start_robot_router(self, robot: str, *, standalone: bool = False) -> None:
        """The robot's loopback router; ``standalone``: not connected to the fleet (a robot on its own)."""
        config = None if standalone else self.out / f"{robot}-router.json5"
        self.procs.start_router(f"{robot}-router", self.robot_ports[robot], "--robot", robot, "--fleet", self.fleet,
                                zenoh_config=config)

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

    procs: Launcher
    robot: str
    endpoint: str
    scenario: Path
    state_dir: Path
    fleet: str = keys.DEFAULT_FLEET
    duration_s: float | None = None
    speed: float = 1000.0
    lockstep: bool = True

    def name(self, node: str) -> str:
        return f"{self.robot}-{node}"

    def bus_args(self) -> list[str]:
        return ["--robot", self.robot, "--fleet", self.fleet, "--connect", self.endpoint]

    def start_classifier(self) -> None:
        self.procs.start(self.name("classifier"), "classifier", *self.bus_args(), "--state-dir", str(self.state_dir))

    def start_services(self) -> None:
        """Background, classifier and tracker (they wait for data)."""
        self.procs.start(self.name("background"), "background", *self.bus_args())
        self.start_classifier()
        self.procs.start(self.name("tracker"), "tracker", *self.bus_args(), "--state-dir", str(self.state_dir))

    def wait_services(self, session: zenoh.Session, timeout: float = 60.0) -> None:
        """Until background, classifier and tracker are on the bus (as ``session`` sees it)."""
        self.procs.wait_alive(session, self.fleet, self.robot, PIPELINE, timeout)

    def start_source(self) -> None:
        """The simulated robot and the driver reading its pseudo-terminal like a serial port."""
        pty = self.state_dir.parent / f"pty-{self.robot}"
        sim = [str(self.scenario), *self.bus_args(), "--pty-link", str(pty), "--speed", repr(self.speed)]
        if self.lockstep:
            sim.append("--lockstep")
        if self.duration_s is not None:
            sim += ["--duration", repr(self.duration_s)]
        self.procs.start(self.name("sim"), "sim", *sim)
        self.procs.wait_path(pty)
        self.procs.start(self.name("driver"), "driver", *self.bus_args(), "--serial", str(pty), "--clock", "scan")

    def start(self) -> None:
        self.start_services()
        self.start_source()

    def sim_done(self) -> bool:
        return self.procs.exited(self.name("sim"))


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

    def __init__(self, session: zenoh.Session, fleet: str = keys.DEFAULT_FLEET,
                 rate_hz: float = ScannerParams().rate_hz,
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

    def __enter__(self) -> FleetWatch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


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


def two_robot_run(out: Path, duration_s: float, speed: float, params: Params,
                  scenarios: dict[str, Path] | None = None) -> dict[str, Any]:
    """The two-robot scenario to the end of both simulations; the classifiers' views at the end."""
    out = out.resolve()
    scenarios = scenarios or FLEET_SCENARIOS
    rate_hz = params.scanner.rate_hz
    with Launcher(out / "logs", params=params) as procs:
        net = FleetNet(out / "fleet", procs, ["r1", "r2"]).make()
        net.start_fleet_router()
        for r in net.robots:
            net.start_robot_router(r)
        with net.laptop_session() as laptop, FleetWatch(laptop, net.fleet, rate_hz, tuple(net.robots)) as watch:
            pipes = [RobotPipeline(procs, r, net.endpoint(r), scenarios[r], out / "state", net.fleet,
                                   duration_s=duration_s, speed=speed) for r in net.robots]
            for p in pipes:
                p.start_services()
            for p in pipes:
                p.wait_services(laptop)
            t0 = time.monotonic()
            for p in pipes:
                p.start_source()
            procs.wait_for(lambda: all(p.sim_done() for p in pipes), 30 + 20 * duration_s, "both simulations end",
                           period=0.5)
            run_s = time.monotonic() - t0
            settle: float | None = None
            try:
                procs.wait_for(lambda: same_views(watch, net.robots), 10.0, "the same view on both robots")
                settle = round(time.monotonic() - t0 - run_s, 2)
            except TimeoutError:
                pass
            return {
                "wall_s": round(run_s, 1), "views_agree": settle is not None, "views_agree_after_s": settle,
                "expected_digest": watch.expected_digest(),
                "views": {r: {"digest": watch.view(r)[0], "per_origin": watch.view(r)[1]} for r in net.robots},
                "first_confirmed_frame": {r: watch.first[r].tracked for r in net.robots},
                "first_visible_frame": {r: watch.first[r].visible for r in net.robots},
                "logs": str(procs.logdir),
            }


# --------------------------------------------------------------------------- the fleet benefit


def with_seed(src: Path, seed: int, out: Path) -> Path:
    """A copy of scenario ``src`` with another seed (the world and the targets unchanged)."""
    text, n = re.subn(r"(?m)^seed\s*=\s*\d+", f"seed = {seed}", src.read_text())
    if n != 1:
        raise ValueError(f"{src}: no single top-level seed line")
    dst = out / f"{src.stem}-seed{seed}.toml"
    dst.write_text(text)
    return dst


def run_b(out: Path, scenario_a: Path, scenario_b: Path, with_fleet: bool, duration_a: float,
          duration_b: float, params: Params) -> dict[str, Any]:
    """One run of robot B (r2), after robot A (r1) learned when ``with_fleet``; B's first confirmed frames."""
    rate_hz = params.scanner.rate_hz
    with Launcher(out / "logs", params=params) as procs:
        net = FleetNet(out / "fleet", procs, ["r1", "r2"]).make()
        a_model_categories, a_model_max_vote = 0, 0.0
        if with_fleet:
            net.start_fleet_router()
            net.start_robot_router("r1")
            net.start_robot_router("r2")
            session = net.laptop_session()
        else:
            net.start_robot_router("r2", standalone=True)
            session = net.robot_session("r2")
        with session, FleetWatch(session, net.fleet, rate_hz, ("r2",)) as watch:
            if with_fleet:
                a = RobotPipeline(procs, "r1", net.endpoint("r1"), scenario_a, out / "state", net.fleet,
                                  duration_s=duration_a)
                a.start_services()
                a.wait_services(session)
                a.start_source()
                procs.wait_for(a.sim_done, 600.0, "robot A's run", period=0.5)
                procs.wait_for(lambda: watch.extra("r1", "classifier").get("model_version")
                               == getattr(watch.latest_model("r1"), "version", None), 10.0,
                               "robot A's last model published")
                m = watch.latest_model("r1")
                a_model_categories = len(m.votes) if m is not None else 0
                a_model_max_vote = float(max(m.votes)) if m is not None and len(m.votes) else 0.0
            b = RobotPipeline(procs, "r2", net.endpoint("r2"), scenario_b, out / "state", net.fleet,
                              duration_s=duration_b)
            b.start_services()
            b.wait_services(session)
            t0 = time.monotonic()
            b.start_source()
            procs.wait_for(b.sim_done, 600.0, "robot B's run", period=0.5)
            time.sleep(1.0)
            first = watch.first["r2"]
            return {
                "with_fleet": with_fleet,
                "a_model_categories": a_model_categories,
                "b_fleet_models_at_end": watch.extra("r2", "classifier").get("fleet_models"),
                "b_view_at_end": watch.view("r2")[1],
                "first_confirmed_frame": dict(first.tracked),
                "first_confirmed_s": {k: round(v / rate_hz, 2) for k, v in first.tracked.items()},
                "first_visible_frame": dict(first.visible),
                "early_clusters": dict(first.early_clusters),
                "a_model_max_vote": a_model_max_vote,
                "frames": first.frames,
                "tracks_confirmed": watch.extra("r2", "tracker").get("confirmed"),
                "wall_s": round(time.monotonic() - t0, 1),
            }


def benefit(out: Path, seeds: list[int], duration_s: float, a_duration_s: float | None,
            params: Params) -> dict[str, Any]:
    """Both conditions for every seed, and the median first-confirmation times per kind and condition."""
    rate_hz = params.scanner.rate_hz
    out.mkdir(parents=True, exist_ok=True)
    runs: list[dict[str, Any]] = []
    for seed in seeds:
        sa = with_seed(FLEET_SCENARIOS["r1"], seed, out)
        sb = with_seed(FLEET_SCENARIOS["r2"], seed, out)
        a_duration = a_duration_s or targets_gone_frame([sa]) / rate_hz
        for with_fleet in (True, False):
            res = run_b(out / f"seed{seed}-{'fleet' if with_fleet else 'alone'}", sa, sb, with_fleet, a_duration,
                        duration_s, params)
            res["seed"] = seed
            res["a_duration_s"] = round(a_duration, 2)
            runs.append(res)
            print(jsonio.dumps(res), file=sys.stderr, flush=True)
    summary: dict[str, Any] = {}
    for kind in ("person", "robot"):
        for cond, flag in (("fleet", True), ("alone", False)):
            frames = [r["first_confirmed_frame"].get(kind) for r in runs if r["with_fleet"] == flag]
            got = [f for f in frames if f is not None]
            summary[f"{kind}_{cond}_frames"] = frames
            summary[f"{kind}_{cond}_median_s"] = round(statistics.median(got) / rate_hz, 2) if got else None
    return {"runs": runs, "summary": summary}


# --------------------------------------------------------------------------- the fleet benefit, in process

#: Dev pairs of the in-process benefit (A learns on the first, B runs the second; B's scene never seen by A):
#: augmented real recordings and procedural suite scenes of development seeds (`artrack scenarios generate`).
DEFAULT_PAIRS = (
    "augment_corridor_keep:augment_mir_legs_front",
    "augment_mir_legs_front:augment_tamu_example2",
    "augment_tamu_example2:augment_leigh_negative_2",
    "augment_leigh_negative_2:augment_mit_csail",
    "augment_mit_csail:augment_corridor_keep",
    "gen:0:gen:3", "gen:3:gen:10", "gen:4:gen:15", "gen:15:gen:17", "gen:17:gen:16", "gen:10:gen:1",
    "gen:11:gen:18", "gen:13:gen:19",
    "paper:new_shape",  # B's cart (0.9 m × 0.6 m, from 30 s) is a shape A never saw
)
DEV_SEEDS = range(100)  # development seeds of the procedural suite: never tune on the reporting ones
FIRST_S = 60.0  # B's first minute


def split_pair(pair: str, scenes: Path) -> tuple[str, str]:
    """"A:B" into two sources; "gen:N" is procedural scene N (development seeds only), written to ``scenes``."""
    from services.sim.generate import generate_scenario, scenario_file_name

    parts = pair.split(":")
    out: list[str] = []
    while parts:
        head = parts.pop(0)
        if head == "gen" and parts:
            seed = int(parts.pop(0))
            if seed not in DEV_SEEDS:
                raise ValueError(f"gen:{seed}: only development seeds 0–99")
            scenes.mkdir(parents=True, exist_ok=True)
            path = scenes / scenario_file_name(seed)
            path.write_text(generate_scenario(seed))
            out.append(str(path))
        else:
            out.append(head)
    if len(out) != 2:
        raise ValueError(f"pair {pair!r}: expected A:B")
    return out[0], out[1]


def learn_model(source: str, robot: str, sets: tuple[str, ...], params_files: tuple[str, ...] = ()) -> tuple[
        schema.Model, dict[str, Any]]:
    """Robot A: the whole of ``source`` through the in-process chain; its final model (as it would publish
    it) and what it saw (kinds of its targets)."""
    from services.eval.chain import Chain
    from services.eval.run import source_params
    from services.eval.sources import open_source

    src = open_source(source, robot=robot)
    params = source_params(src, files=params_files, sets=sets)
    chain = Chain(robot, params)
    kinds: set[str] = set()
    # until the targets are out of sight, as the distributed harness (targets_gone_frame): after it nothing
    # is learned, and forgetting would only lower the votes that A publishes
    if src.kind == "scenario":  # the simulator's own beams (all the telegram's, not only the field of view)
        from services.sim.simulator import Simulator

        hit = [f.index for f in Simulator(src.scenario, telegrams=False).frames() if np.any(f.beam_hit > 0)]
    else:
        hit = [i for i, f in enumerate(src.frames) if f.beam_hit is not None and np.any(f.beam_hit > 0)]
    frames = src.frames[:hit[-1] + 1] if hit else src.frames
    for f in frames:
        chain.step(f.scan, f.odom)
        if f.targets is not None:
            kinds.update(k for k in f.targets.kinds if k != "unknown")
    model = chain.classifier.model()
    # per category: its vote, verified clusters of moving / near-static tracks, clusters never verified
    record = [[round(float(v), 2), *(round(float(x), 1) for x in m), round(float(u), 1)]
              for v, m, u in zip(model.votes, motion_of(model), unverified_of(model), strict=True)]
    return model, {"source": src.name, "frames": len(frames), "kinds": sorted(kinds),
                   "categories": int(len(model.votes)), "max_vote": float(max(model.votes, default=0.0)),
                   "record": record}


def run_b_in_process(source: str, robot: str, fleet_model: schema.Model | None, sender: str, sets: tuple[str, ...],
                     params_files: tuple[str, ...] = (), first_s: float = FIRST_S, watch: Any = None) -> dict[str, Any]:
    """Robot B: the first ``first_s`` of ``source`` through the in-process chain, its classifier started from
    ``fleet_model`` (encoded and decoded, merged by ``on_fleet_model`` as the classifier service does with a
    model of robot ``sender``) or alone. Its metrics, the first confirmed track of each kind, and the fraction
    of its clusters on each kind of true target that fall into the fleet's categories. ``watch``: an object
    with ``step(chain, out, frame)``, called after every scan, and ``finish(log)`` (fleet_breakdown.py)."""
    from services.classifier.fuzzy_art import l1_rows
    from services.classifier.pipeline import classify_with
    from services.eval.chain import Chain
    from services.eval.run import score, source_params
    from services.eval.scoring import RunLog, ScoringConfig
    from services.eval.sources import open_source

    probe = open_source(source, robot=robot, max_frames=1)
    src = open_source(source, robot=robot, max_frames=int(round(first_s * probe.rate_hz)))
    params = source_params(src, files=params_files, sets=sets)
    chain = Chain(robot, params)
    if fleet_model is not None:
        msg = schema.decode(schema.encode(fleet_model), schema.Model, params.limits)
        chain.classifier.on_fleet_model(msg, sender=sender)
    fleet_w = np.zeros((0, 28)) if fleet_model is None else np.asarray(fleet_model.weights, dtype=float)
    fleet_norm = l1_rows(fleet_w) if len(fleet_w) else np.zeros(0)
    in_fleet: dict[str, list[int]] = {}
    log = RunLog(funnel_gate_m=GATE_M)
    first_frame = FirstConfirmed()  # the distributed harness's measure, on the same messages
    for f in src.frames:
        out = chain.step(f.scan, f.odom)
        if out is None:  # a duplicated or late scan of the source, dropped (as run_chain)
            continue
        if watch is not None:
            watch.step(chain, out, f)
        if f.truth is not None:
            first_frame.on_truth(f.truth)
            first_frame.on_tracks(out.tracks, src.rate_hz)
        log.add(f.frame, f.stamp, tracks=out.tracks, moving=out.moving, clusters=out.clusters,
                verified=out.verified, targets=f.targets, true_pose=f.true_pose, beam_hit=f.beam_hit)
        cl, tg = out.clusters, f.targets
        if fleet_model is None or tg is None or len(tg.ids) == 0 or len(cl.cog) == 0:
            continue
        state = np.zeros((len(cl.cog), 5))
        state[:, 0], state[:, 2] = cl.cog[:, 0], cl.cog[:, 1]
        cog, _ = to_truth_frame(state, np.asarray(cl.pose), f.true_pose)
        d = np.sqrt(((cog[:, None, :] - tg.xy[None, :, :]) ** 2).sum(axis=-1))
        near = d.min(axis=1) <= GATE_M
        cats = classify_with(fleet_w, fleet_norm, np.asarray(cl.features), params.classifier.fuzzy_art)
        for i in np.flatnonzero(near):
            kind = tg.kinds[int(d[i].argmin())]
            in_fleet.setdefault(kind, [0, 0])
            in_fleet[kind][0] += int(cats[i] >= 0)
            in_fleet[kind][1] += 1
    metrics = score(log, src, ScoringConfig(gate_m=GATE_M))
    if watch is not None:
        watch.finish(log)
    t0 = src.frames[0].stamp if src.frames else 0.0
    first: dict[str, float | None] = {}
    for t in metrics.get("time_to_track_s", {}).values():
        k, seen, tracked = t["kind"], t["first_seen_s"], t["tracked_s"]
        if k == "unknown":
            continue
        first.setdefault(k, None)
        if np.isfinite(tracked):
            delay = float(tracked - seen)
            first[k] = delay if first[k] is None else min(first[k], delay)  # type: ignore[type-var]
    return {
        "source": src.name, "fleet": fleet_model is not None, "frames": src.n_frames,
        "duration_s": round(src.n_frames / src.rate_hz, 2), "t0": t0,
        "false_tracks": metrics.get("false_tracks"), "tracks_confirmed": metrics.get("tracks_confirmed"),
        "static_tracks": metrics.get("static_tracks"), "mota_visible": metrics.get("mota_visible"),
        "first_tracked_delay_s": {k: None if v is None else round(v, 3) for k, v in sorted(first.items())},
        "first_confirmed_frame": dict(first_frame.tracked),
        "targets": {i: {"kind": t["kind"], "first_seen_s": round(t["first_seen_s"], 3),
                        "delay_s": round(t["delay_s"], 3) if np.isfinite(t["delay_s"]) else None}
                    for i, t in metrics.get("time_to_track_s", {}).items() if t["kind"] != "unknown"},
        "clusters_in_fleet_categories": {k: v for k, v in sorted(in_fleet.items())},
    }


def benefit_in_process(out: Path, pairs: list[str], sets: tuple[str, ...], params_files: tuple[str, ...] = (),
                       first_s: float = FIRST_S, book: Callable[[], Any] | None = None) -> dict[str, Any]:
    """For each pair "A:B": A learns on its scene until its targets are out of sight; B's first minute with
    A's model and alone. ``book``: makes the ``watch`` of each of B's runs (fleet_breakdown.py); its
    ``report(result, kinds)`` goes into the run's ``breakdown``."""
    runs: list[dict[str, Any]] = []
    for pair in pairs:
        a_src, b_src = split_pair(pair, out / "scenes")
        model, a_info = learn_model(a_src, "r1", sets, params_files)
        sides: dict[str, dict[str, Any]] = {}
        for side, m in (("fleet", model), ("alone", None)):
            watch = None if book is None else book()
            sides[side] = run_b_in_process(b_src, "r2", m, "r1", sets, params_files, first_s, watch)
            if watch is not None:
                sides[side]["breakdown"] = watch.report(sides[side], a_info["kinds"])
        fleet, alone = sides["fleet"], sides["alone"]
        kinds = [k for k in a_info["kinds"] if k in fleet["first_tracked_delay_s"]]
        row = {"pair": pair, "a": a_info, "fleet": fleet, "alone": alone, "kinds_a_has_seen": kinds}
        runs.append(row)
        print(jsonio.dumps({"pair": pair, "false_tracks": [fleet["false_tracks"], alone["false_tracks"]],
                            "first": {k: [fleet["first_tracked_delay_s"][k], alone["first_tracked_delay_s"][k]]
                                      for k in kinds},
                            "in_fleet": fleet["clusters_in_fleet_categories"],
                            **({"false_by_kind": {s: sides[s]["breakdown"]["false_by_kind"] for s in sides}}
                               if book is not None else {})}), file=sys.stderr, flush=True)
    ft_f = sum(r["fleet"]["false_tracks"] or 0 for r in runs)
    ft_a = sum(r["alone"]["false_tracks"] or 0 for r in runs)
    ratios = []
    for r in runs:
        for k in r["kinds_a_has_seen"]:
            f, a = r["fleet"]["first_tracked_delay_s"][k], r["alone"]["first_tracked_delay_s"][k]
            if f is not None and a is not None and a > 0:
                ratios.append(f / a)
    # what the first-track ratio leaves out: B's targets never confirmed in its first minute, and MOTA
    tracked = {side: sum(t["delay_s"] is not None for r in runs for t in r[side]["targets"].values())
               for side in ("fleet", "alone")}
    mota = {side: [r[side]["mota_visible"] for r in runs if r[side]["targets"]] for side in ("fleet", "alone")}
    summary = {"false_tracks_fleet": ft_f, "false_tracks_alone": ft_a,
               "false_tracks_change": round(ft_f / ft_a - 1.0, 3) if ft_a else None,
               "first_track_ratio_median": round(statistics.median(ratios), 3) if ratios else None,
               "first_track_ratios": [round(x, 3) for x in ratios],
               "targets": sum(len(r["alone"]["targets"]) for r in runs),
               "targets_tracked_fleet": tracked["fleet"], "targets_tracked_alone": tracked["alone"],
               "mota_visible_median_fleet": round(statistics.median(mota["fleet"]), 3) if mota["fleet"] else None,
               "mota_visible_median_alone": round(statistics.median(mota["alone"]), 3) if mota["alone"] else None}
    return {"pairs": pairs, "sets": list(sets), "first_s": first_s, "runs": runs, "summary": summary}


# --------------------------------------------------------------------------- command


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.eval.fleet", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    r = sub.add_parser("run", help="both robots to the end; their fleet views")
    r.add_argument("--out", type=Path, required=True, help="folder for certificates, configs, state and logs")
    r.add_argument("--duration", type=float, default=60.0, help="simulated seconds (default 60)")
    r.add_argument("--speed", type=float, default=1000.0,
                   help="sim real-time factor; the sims run in lockstep with their pipelines (default 1000)")
    r.add_argument("--scenarios", nargs=2, type=Path, default=None, metavar=("R1", "R2"),
                   help="scenario files of r1 and r2 (default fleet_robot_a.toml, fleet_robot_b.toml)")
    b = sub.add_parser("benefit", help="robot B's first confirmed tracks with and without robot A's model")
    b.add_argument("--out", type=Path, required=True)
    b.add_argument("--in-process", action="store_true",
                   help="the in-process chain on pairs of scenes (--pairs), B's classifier started from A's final "
                        "model as the classifier service merges it; false tracks in B's first minute, first "
                        "confirmed track of each kind A has seen, clusters in A's categories")
    b.add_argument("--pairs", nargs="+", default=list(DEFAULT_PAIRS), metavar="A:B",
                   help="with --in-process: scenario (or recording) of A and of B, by name or path")
    b.add_argument("--first", type=float, default=FIRST_S, help="with --in-process: B's seconds (default 60)")
    b.add_argument("--seeds", type=int, nargs="+", default=[10, 11, 12])
    b.add_argument("--duration", type=float, default=40.0, help="simulated seconds of robot B (default 40)")
    b.add_argument("--a-duration", type=float, default=None,
                   help="simulated seconds robot A learns before B starts (default: until the targets are out "
                        "of its sight, so that A's votes are at their height)")
    for q in (r, b):
        add_params_arguments(q)
    from services.eval import fleet_scale  # many robots, linked routers, the merge cost

    fleet_scale.add_commands(sub)
    args = p.parse_args(argv)
    if args.what in fleet_scale.COMMANDS:
        return fleet_scale.run(args)
    params = params_from_args(args)
    if args.what == "run":
        scenarios = dict(zip(("r1", "r2"), args.scenarios, strict=True)) if args.scenarios else None
        print(jsonio.dumps(two_robot_run(args.out, args.duration, args.speed, params, scenarios), indent=2))
        return 0
    out: Path = args.out.resolve()
    if args.in_process:
        out.mkdir(parents=True, exist_ok=True)
        result = benefit_in_process(out, args.pairs, tuple(args.set_params or ()), tuple(args.params or ()), args.first)
    else:
        result = benefit(out, args.seeds, args.duration, args.a_duration, params)
    (out / "benefit.json").write_text(jsonio.dumps(result, indent=2) + "\n")
    print(jsonio.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
