"""A fleet of ten (issue 18): many robots on one fleet router, or on linked fleet routers, sharing models over
the secured fleet; how long a new category takes to reach every robot, the bytes on each robot's fleet link,
and the cost of a merge as the fleet grows.

    python -m services.eval.fleet ten --out DIR [--robots 10] [--routers 1|2] [--repeat 3] [--speed 1]
    python -m services.eval.fleet merge-cost --out DIR [--robots 2 5 10 20 50 100] [--categories 1 2 5 10]

What each robot runs (ten full pipelines, 50 processes, do not fit two cores in real time): its robot router
(``<robot>-router.json5``: loopback listener, mutual TLS to its fleet router) and ``artrack classifier``, the
service that exchanges models. One process (this one) feeds every classifier its own scene's frames: the
``Moving`` and ``Verified`` messages of the pure stages chained in process (``services.eval.chain.Chain``,
the same modules as the services) on that robot's scene, published on the robot's own router at the scene's
stamps (``--speed`` times real time). So each classifier learns exactly what it would learn in its robot's
full pipeline alone; what a fleet model changes in its clusters' categories does not flow back into the
replayed ``Verified`` (it would, through the tracker's category rule, in a full pipeline).

The scenes: the first ``--robots`` development seeds (0–99) of the procedural suite whose scanner is an S300
(one parameter tree for every process) and that have targets. With ``--routers 2`` the robots are split
in two blocks (r1…r5 on ``fleet-router``, r6…r10 on ``fleet-router-2``); ``deploy/fleet/make_fleet.py``
links the routers with mutual TLS and the same access control on each.

The new-category time, for every category j of every robot o and every other robot r:
- *published*: the wall-clock time (``time.time()``) at which the first model of o holding more than j
  categories arrived at a subscriber on o's own robot router (one loopback hop after the classifier's put);
- *held*: the time (``t``, ms) of the first ``fleet view changed`` log line of r's classifier for origin o
  with a version at least that one (the line is written after the merge, so the view holds it);
- the difference, over all (category, receiver) pairs: p50, p99, max. A pair never held is counted apart.

The bytes: TCP payload bytes (TLS records included, TCP/IP headers not) of each robot router's connection to
its fleet router (``ss -tin``: ``bytes_sent``, ``bytes_received``) from the first frame fed to the last,
per minute; with linked routers also the router-to-router link. Beside them the encoded model sizes and
publication counts seen by the subscribers.

``merge-cost``: :func:`services.classifier.model.merge_models` and the receive path of one model
(``FleetModels.offer`` then the view) for robots × categories per robot, and classification
(``classify_with``) against views of that size; a table (``merge_cost.json``) and a figure.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import statistics
import subprocess
import sys
import threading
import time
import timeit
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh
from numpy.typing import NDArray

from common import jsonio, keys, schema
from common.config import Params, add_params_arguments, params_from_args
from common.launch import Launcher
from common.net import accepts, free_port
from services.eval.bench_distributed import load_average
from services.eval.fleet import DEV_SEEDS, MAKE_FLEET, FleetNet, FleetWatch

COMMANDS = ("ten", "merge-cost")
SETTLE_S = 3.0  # after the last frame: the last models published (2 Hz) and merged everywhere
QUERY_S = 2.0  # the classifiers' fleet query at start (``--fleet-query-s``)


F64 = NDArray[np.float64]


def fleet_router_names(n: int) -> list[str]:
    return ["fleet-router"] + [f"fleet-router-{i}" for i in range(2, n + 1)]


@dataclass
class LinkedFleetNet(FleetNet):
    """:class:`FleetNet` with ``routers`` linked fleet routers; ``attach`` (robot → fleet router) says where
    each robot connects, by default the robots split in contiguous blocks, one per router."""

    routers: int = 1
    router_ports: dict[str, int] = field(default_factory=dict)
    attach: dict[str, str] = field(default_factory=dict)

    def make(self) -> LinkedFleetNet:
        names = fleet_router_names(self.routers)
        self.router_ports = {n: self.fleet_port if i == 0 else free_port() for i, n in enumerate(names)}
        if not self.attach:
            blocks = np.array_split(np.arange(len(self.robots)), self.routers)
            self.attach = {self.robots[int(i)]: names[b] for b, idx in enumerate(blocks) for i in idx}
        for r in self.robots:
            self.robot_ports.setdefault(r, free_port())
        subprocess.run([sys.executable, str(MAKE_FLEET), "--out", str(self.out), "--fleet", self.fleet,
                        "--robots", *self.robots, "--laptops", "laptop", "--fleet-port", str(self.fleet_port),
                        "--robot-ports", *(str(self.robot_ports[r]) for r in self.robots),
                        "--fleet-routers", *names, "--fleet-ports", *(str(self.router_ports[n]) for n in names),
                        "--robot-fleet-routers", *(self.attach[r] for r in self.robots)],
                       check=True, capture_output=True)
        return self

    def start_fleet_router(self) -> None:
        """Every fleet router, in order (each connects to those before it)."""
        for name, port in self.router_ports.items():
            self.procs.start_router(name, port, "--robot", name, "--fleet", self.fleet,
                                    zenoh_config=self.out / f"{name}.json5")

    def start_routers(self) -> None:
        """Every fleet router and every robot's router at once (each retries its connections until the
        other side listens), without waiting: :meth:`wait_routers`."""
        configs = {n: self.out / f"{n}.json5" for n in self.router_ports}
        configs |= {f"{r}-router": self.out / f"{r}-router.json5" for r in self.robots}
        for name, config in configs.items():
            robot = name.removesuffix("-router") if name.endswith("-router") and name != "fleet-router" else name
            self.procs.start(name, "router", "--zenoh-config", str(config), "--robot", robot, "--fleet", self.fleet)

    def wait_routers(self, timeout: float = 60.0) -> None:
        ports = [*self.router_ports.values(), *self.robot_ports.values()]
        self.procs.wait_for(lambda: all(accepts(p) for p in ports), timeout, "every router listening", period=0.1)


# --------------------------------------------------------------------------- scenes and feeds


def choose_scenes(n: int, out: Path) -> list[Path]:
    """The first ``n`` development seeds with an S300 and targets, written as scenario files into ``out``."""
    from services.sim.generate import generate_scenario, scenario_file_name
    from services.sim.scenario import parse_scenario

    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    for seed in DEV_SEEDS:
        text = generate_scenario(seed)
        sc = parse_scenario(text)
        if sc.scanner.model != "s300" or not sc.targets:
            continue
        p = out / scenario_file_name(seed)
        p.write_text(text)
        paths.append(p)
        if len(paths) == n:
            return paths
    raise ValueError(f"only {len(paths)} development seeds with an S300 and targets, not {n}")


def scene_params(scene: Path, args: argparse.Namespace | None = None) -> Params:
    """The tree with the scene's scanner under the user's files and settings (as ``artrack eval`` builds
    it); every chosen scene has the same scanner."""
    from services.eval.sources import scenario_scanner
    from services.sim.scenario import load_scenario

    return params_from_args(args or argparse.Namespace(), base=scenario_scanner(load_scenario(scene)))


@dataclass
class Feed:
    """One robot's scene as its classifier receives it: scan stamps, encoded ``Moving`` and ``Verified``."""

    robot: str
    scene: str
    stamps: list[float]
    moving: list[bytes]
    verified: list[bytes]
    categories: int  # what the classifier alone learns from it (the chain's final model)

    def save(self, path: Path) -> None:
        path.write_bytes(msgpack.packb(self.__dict__, use_bin_type=True))

    @classmethod
    def load(cls, path: Path) -> Feed:
        return cls(**msgpack.unpackb(path.read_bytes(), raw=False))


def build_feed(scene: Path, robot: str, params: Params, cache: Path | None = None,
               max_frames: int | None = None) -> Feed:
    """The chain run on ``scene`` as ``robot`` (its first ``max_frames``; cached in ``cache``: the same scene,
    robot, frames and tree give the same bytes)."""
    from services.eval.chain import Chain
    from services.eval.sources import open_source

    name = f"{robot}-{scene.stem}-{max_frames or 'all'}-{params.hash[:12]}.msgpack"
    path = cache / name if cache is not None else None
    if path is not None and path.is_file():
        return Feed.load(path)
    src = open_source(str(scene), robot=robot, max_frames=max_frames, limits=params.limits)
    chain = Chain(robot, params)
    stamps, moving, verified = [], [], []
    for f in src.frames:
        step = chain.step(f.scan, f.odom)
        if step is None:  # a duplicated or late scan of the source, dropped (as run_chain)
            continue
        stamps.append(float(f.stamp))
        moving.append(schema.encode(step.moving))
        verified.append(schema.encode(step.verified))
    feed = Feed(robot, scene.stem, stamps, moving, verified, int(chain.classifier.art.n_categories))
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        feed.save(path)
    return feed


class RobotTap:
    """A client session on one robot's router: publishes the robot's feed and timestamps the models its
    classifier publishes (one loopback hop after the put)."""

    def __init__(self, session: zenoh.Session, fleet: str, robot: str) -> None:
        self.session, self.robot = session, robot
        self.pub_moving = session.declare_publisher(keys.key(fleet, robot, *keys.MOVING))
        self.pub_verified = session.declare_publisher(keys.key(fleet, robot, *keys.VERIFIED))
        self.models: list[tuple[float, bytes]] = []  # (time.time() at arrival, payload)
        self.sub = session.declare_subscriber(keys.key(fleet, robot, *keys.MODEL), self._on_model)

    def _on_model(self, sample: zenoh.Sample) -> None:
        self.models.append((time.time(), sample.payload.to_bytes()))

    def close(self) -> None:
        self.sub.undeclare()
        self.pub_moving.undeclare()
        self.pub_verified.undeclare()
        self.session.close()


def feed_all(taps: dict[str, RobotTap], feeds: dict[str, Feed], speed: float,
             stop: threading.Event | None = None) -> float:
    """Publish every robot's frames at their stamps (``speed`` times real time), all robots from one common
    start; returns the wall time taken."""
    order = sorted((feeds[r].stamps[k] - feeds[r].stamps[0], r, k) for r in feeds for k in range(len(feeds[r].stamps)))
    t0 = time.monotonic()
    for dt, r, k in order:
        wait = t0 + dt / speed - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        if stop is not None and stop.is_set():
            break
        tap = taps[r]
        tap.pub_moving.put(feeds[r].moving[k])
        tap.pub_verified.put(feeds[r].verified[k])
    return time.monotonic() - t0


# --------------------------------------------------------------------------- what the wire carried


_SS_LINE = re.compile(r"(\S+):(\d+)\s+(\S+):(\d+)\s+users:.*pid=(\d+),")
_SS_BYTES = re.compile(r"bytes_(sent|received):(\d+)")


def tcp_bytes(pid: int, peer_port: int) -> tuple[int, int]:
    """(bytes sent, bytes received) of process ``pid``'s established TCP connections to ``peer_port`` on
    loopback, from ``ss -tinp`` (the kernel's tcp_info: payload bytes, TLS records included)."""
    text = subprocess.run(["ss", "-tinpH", "state", "established"], capture_output=True, text=True,
                          check=True).stdout
    sent = received = 0
    lines = text.splitlines()
    for i, line in enumerate(lines):
        m = _SS_LINE.search(line)
        if m is None or int(m.group(5)) != pid or int(m.group(4)) != peer_port:
            continue
        info = lines[i + 1] if i + 1 < len(lines) else ""
        got = dict(_SS_BYTES.findall(info))
        sent += int(got.get("sent", 0))
        received += int(got.get("received", 0))
    return sent, received


def link_bytes(net: LinkedFleetNet) -> dict[str, tuple[int, int]]:
    """Bytes of each robot router's fleet link and, with linked routers, of each router-to-router link
    (nothing without ``ss``: the run then reports only the encoded model bytes)."""
    if shutil.which("ss") is None:
        return {}
    out = {r: tcp_bytes(net.procs.process(f"{r}-router").pid, net.router_ports[net.attach[r]]) for r in net.robots}
    names = list(net.router_ports)
    for i, name in enumerate(names[1:], start=1):
        for earlier in names[:i]:
            out[f"{name}->{earlier}"] = tcp_bytes(net.procs.process(name).pid, net.router_ports[earlier])
    return out


# --------------------------------------------------------------------------- the new-category time


def view_changes(log: Path) -> list[tuple[float, str, int]]:
    """(time, origin, version) of every ``fleet view changed`` line of a classifier's JSON log."""
    out: list[tuple[float, str, int]] = []
    for line in log.read_text(errors="replace").splitlines():
        if "fleet view changed" not in line:
            continue
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if rec.get("msg") == "fleet view changed":
            out.append((float(rec["t"]), str(rec["from"]), int(rec["version"])))
    return out


def publications(tap: RobotTap) -> list[tuple[float, int, int]]:
    """(arrival time, version, categories) of the models a robot published, in arrival order."""
    out = []
    for t, payload in tap.models:
        m = schema.decode(payload, schema.Model)
        out.append((t, int(m.version), int(np.asarray(m.votes).size)))
    return out


def new_category_delays(pubs: dict[str, list[tuple[float, int, int]]],
                        changes: dict[str, list[tuple[float, str, int]]]
                        ) -> tuple[list[tuple[str, str, float]], int]:
    """(origin, receiver, seconds) from each new category's publication to each other robot's view holding
    it; and the number of (category, receiver) pairs never held."""
    delays: list[tuple[str, str, float]] = []
    missing = 0
    for origin, seq in pubs.items():
        first: dict[int, tuple[float, int]] = {}  # category index -> (published, version)
        for t, version, c in sorted(seq, key=lambda p: p[1]):
            for j in range(c):
                first.setdefault(j, (t, version))
        for receiver, lines in changes.items():
            if receiver == origin:
                continue
            for t_pub, version in first.values():
                held = [t for t, o, v in lines if o == origin and v >= version]
                if held:
                    delays.append((origin, receiver, min(held) - t_pub))
                else:
                    missing += 1
    return delays, missing


def percentiles(x: list[float]) -> dict[str, float | None]:
    if not x:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    a = np.asarray(x) * 1e3
    return {"p50": round(float(np.percentile(a, 50)), 1), "p99": round(float(np.percentile(a, 99)), 1),
            "max": round(float(a.max()), 1), "n": int(a.size)}


# --------------------------------------------------------------------------- one run


def cpu_seconds(pids: list[int]) -> tuple[float, float]:
    """(CPU seconds used by ``pids``, busy CPU seconds of the whole machine), from /proc (clock ticks)."""
    import os

    tick = os.sysconf("SC_CLK_TCK")
    own = 0.0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        own += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
    cpu = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = cpu[3] + cpu[4]  # idle, iowait
    return own, (sum(cpu[:8]) - idle) / tick


def fleet_run(out: Path, feeds: dict[str, Feed], routers: int, speed: float, params: Params) -> dict[str, Any]:
    """One run of the fleet: routers, a classifier per robot, every feed once; the figures of the run. The
    laptop watches the classifiers' stats only after the bytes are counted (its subscription would carry
    every robot's stats over the fleet links)."""
    from services.classifier.model import merge_models

    robots = list(feeds)
    with Launcher(out / "logs", params=params) as procs:
        net = LinkedFleetNet(out / "fleet", procs, robots, routers=routers).make()
        net.start_routers()
        net.wait_routers()
        with net.laptop_session() as laptop:
            for r in robots:
                procs.start(f"{r}-classifier", "classifier", "--robot", r, "--fleet", net.fleet,
                            "--connect", net.endpoint(r), "--state-dir", str(out / "state"),
                            "--fleet-query-s", repr(QUERY_S))
            for r in robots:
                procs.wait_alive(laptop, net.fleet, r, ("classifier",), 60.0)
            time.sleep(QUERY_S + 1.0)  # each classifier's start-up query of the fleet is over
            taps = {r: RobotTap(net.robot_session(r), net.fleet, r) for r in robots}
            try:
                time.sleep(1.0)  # the taps' subscriptions reach the classifiers' routers
                pids = [c.proc.pid for c in procs.children.values()]
                bytes0, load0, cpu0 = link_bytes(net), load_average(), cpu_seconds(pids)
                wall = feed_all(taps, feeds, speed)
                time.sleep(SETTLE_S)
                bytes1, load1, cpu1 = link_bytes(net), load_average(), cpu_seconds(pids)
                pubs = {r: publications(taps[r]) for r in robots}
            finally:
                for tap in taps.values():
                    tap.close()
            latest = {r: schema.decode(taps[r].models[-1][1], schema.Model) for r in robots if taps[r].models}
            expected = merge_models(latest).digest()
            with FleetWatch(laptop, net.fleet) as watch:
                try:
                    procs.wait_for(lambda: all(watch.view(r)[0] for r in robots), 10.0, "every classifier's stats")
                except TimeoutError:
                    pass
                views = {r: watch.view(r) for r in robots}
        procs.stop_all()
    changes = {r: view_changes(procs.log(f"{r}-classifier")) for r in robots}
    delays, missing = new_category_delays(pubs, changes)
    (out / "new_category_pairs.json").write_text(jsonio.dumps(delays) + "\n")
    split = {}
    if routers > 1:  # pairs whose models crossed the router-to-router link, and the others
        for name, across in (("across_link", True), ("same_router", False)):
            split[f"new_category_ms_{name}"] = percentiles(
                [d for o, r, d in delays if (net.attach[o] != net.attach[r]) == across])
    minutes = (wall + SETTLE_S) / 60.0
    per_min = {k: {"sent": round((bytes1[k][0] - bytes0[k][0]) / minutes),
                   "received": round((bytes1[k][1] - bytes0[k][1]) / minutes)} for k in bytes1}
    model_bytes = {r: [len(p) for _, p in taps[r].models] for r in robots}
    return {
        "robots": len(robots), "routers": routers, "speed": speed, "feed_wall_s": round(wall, 1),
        "load_before": load0, "load_after": load1,
        # fractions of one core over the feed: this run's routers and classifiers, and the whole machine
        "cpu_fleet_cores": round((cpu1[0] - cpu0[0]) / (wall + SETTLE_S), 2),
        "cpu_machine_cores": round((cpu1[1] - cpu0[1]) / (wall + SETTLE_S), 2),
        "new_category_ms": percentiles([d for _, _, d in delays]), **split, "pairs_never_held": missing,
        "categories": {r: max((c for _, _, c in pubs[r]), default=0) for r in robots},
        "publications": {r: len(pubs[r]) for r in robots},
        "model_bytes_mean": {r: round(statistics.mean(b)) if b else 0 for r, b in model_bytes.items()},
        "model_bytes_per_min": {r: round(sum(b) / minutes) for r, b in model_bytes.items()},
        "bytes_per_min": per_min,
        "views_agree_at_end": {v[0] for v in views.values()} == {expected},
        "view_categories_at_end": {r: sum(v[1].values()) for r, v in views.items()},
    }


def ten(out: Path, n_robots: int, routers: int, repeat: int, speed: float,
        args: argparse.Namespace) -> dict[str, Any]:
    out = out.resolve()
    scenes = choose_scenes(n_robots, out / "scenes")
    tree = scene_params(scenes[0], args)
    robots = [f"r{i + 1}" for i in range(n_robots)]
    feeds = {r: build_feed(s, r, tree, out / "feeds") for r, s in zip(robots, scenes, strict=True)}
    runs = []
    for i in range(repeat):
        res = fleet_run(out / f"run{routers}-{i}", feeds, routers, speed, tree)
        print(jsonio.dumps(res), file=sys.stderr, flush=True)
        runs.append(res)
    return {"scenes": {r: s.stem for r, s in zip(robots, scenes, strict=True)},
            "frames": {r: len(f.stamps) for r, f in feeds.items()},
            "chain_categories": {r: f.categories for r, f in feeds.items()}, "runs": runs}


# --------------------------------------------------------------------------- merge cost


def synthetic_models(robots: int, categories: int, seed: int = 0) -> dict[str, schema.Model]:
    """``robots`` models of ``categories`` random complement-coded categories each (as Fuzzy ART makes)."""
    from services.classifier.features import N_FEATURES

    rng = np.random.default_rng(seed)
    models = {}
    for i in range(robots):
        name = f"r{i + 1}"
        lo = rng.uniform(0.0, 0.6, (categories, N_FEATURES))
        hi = np.minimum(1.0, lo + rng.uniform(0.0, 0.4, (categories, N_FEATURES)))
        w = np.concatenate([lo, 1.0 - hi], axis=1)
        models[name] = schema.Model(robot=name, seq=1, stamp=0.0, origin=name, version=1, weights=w,
                                    votes=rng.uniform(0.0, 50.0, categories), origins=[name] * categories)
    return models


def _best_of(fn: Any, number: int, repeat: int = 5) -> float:
    """Seconds per call: the best of ``repeat`` timings of ``number`` calls."""
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number


def merge_cost_cell(robots: int, categories: int, max_categories: int, x: F64) -> dict[str, Any]:
    """One cell of :func:`merge_cost`: a fleet of ``robots`` models of ``categories`` each, seen by r1."""
    from common.config import FuzzyARTParams
    from services.classifier.fuzzy_art import l1_rows
    from services.classifier.model import FleetModels, merge_models
    from services.classifier.pipeline import classify_with

    models = synthetic_models(robots, categories)
    own = models.pop("r1")
    fleet = FleetModels("r1", max_categories=max_categories, max_robots=robots,
                        max_view=schema.DEFAULT_LIMITS.max_categories)
    refused = 0
    for m in models.values():
        try:
            fleet.offer(m)
        except ValueError:  # the view's cap (limits.max_categories)
            refused += 1
    taken = {**fleet.latest, "r1": own}
    number = max(1, 2000 // (robots * categories))
    merge_s = _best_of(lambda: merge_models(taken, "r1"), number=number)
    last = next(reversed(fleet.latest.values()), None)

    def receive() -> None:  # what the classifier does with one model: offer it, then the new view
        if last is not None:
            fleet.latest[last.origin] = last
            fleet.offer(schema.Model(**{**last.__dict__, "version": last.version + 1}))
        fleet.view(own)

    receive_s = _best_of(receive, number=number)
    view = fleet.view(own)
    norm = l1_rows(view.weights)
    cfg = FuzzyARTParams()
    classify_s = _best_of(lambda: classify_with(view.weights, norm, x, cfg), number=200)
    return {"robots": robots, "categories_per_robot": categories, "view_categories": view.count,
            "refused_models": refused, "merge_ms": round(merge_s * 1e3, 4), "receive_ms": round(receive_s * 1e3, 4),
            "classify_ms": round(classify_s * 1e3, 4)}


def merge_cost(robot_counts: list[int], category_counts: list[int], clusters: int = 20) -> list[dict[str, Any]]:
    """Per (robots, categories per robot): one merge, one model received (offer + the new view) and the
    classification of ``clusters`` clusters against the view, in ms (best of 5)."""
    from services.classifier.features import N_FEATURES

    x = np.random.default_rng(1).uniform(0.0, 1.0, (clusters, N_FEATURES))
    rows = []
    for n in robot_counts:
        for c in category_counts:
            rows.append(merge_cost_cell(n, c, max(category_counts), x))
            print(jsonio.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def merge_figure(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for c in sorted({r["categories_per_robot"] for r in rows}):
        sel = [r for r in rows if r["categories_per_robot"] == c]
        n = [r["robots"] for r in sel]
        axes[0].plot(n, [r["merge_ms"] for r in sel], "o-", label=f"{c} categories / robot")
        axes[1].plot(n, [r["classify_ms"] for r in sel], "o-", label=f"{c} categories / robot")
        for r in sel:
            if r["refused_models"]:  # the view's cap (limits.max_categories) binds: robots left out
                for ax, k in ((axes[0], "merge_ms"), (axes[1], "classify_ms")):
                    ax.annotate(f"cap: {r['refused_models']} robots refused", (r["robots"], r[k]), fontsize=7,
                                xytext=(-120, -12), textcoords="offset points")
    axes[0].set(xscale="log", yscale="log", xlabel="robots", ylabel="ms", title="merge_models: one fleet view")
    axes[1].set(xscale="log", yscale="log", xlabel="robots", ylabel="ms",
                title="classify 20 clusters against the view")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --------------------------------------------------------------------------- command


def add_commands(sub: Any) -> None:
    """The ``ten`` and ``merge-cost`` subcommands of ``python -m services.eval.fleet``."""
    t = sub.add_parser("ten", help="a fleet of many robots: new-category time, bytes on the fleet links")
    t.add_argument("--out", type=Path, required=True)
    t.add_argument("--robots", type=int, default=10)
    t.add_argument("--routers", type=int, choices=(1, 2), default=1, help="fleet routers, linked (default 1)")
    t.add_argument("--repeat", type=int, default=3)
    t.add_argument("--speed", type=float, default=1.0, help="feed rate, times real time (default 1)")
    add_params_arguments(t)
    m = sub.add_parser("merge-cost", help="merge and classification cost against robots and categories")
    m.add_argument("--out", type=Path, required=True)
    m.add_argument("--robots", type=int, nargs="+", default=[2, 5, 10, 20, 50, 100, 200])
    m.add_argument("--categories", type=int, nargs="+", default=[1, 2, 5, 10])
    m.add_argument("--figure", type=Path, default=None, help="PNG of the table (default OUT/merge_cost.png)")


def run(args: argparse.Namespace) -> int:
    out: Path = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    if args.what == "ten":
        result = ten(out, args.robots, args.routers, args.repeat, args.speed, args)
        (out / f"ten-routers{args.routers}.json").write_text(jsonio.dumps(result, indent=2) + "\n")
    else:
        rows = merge_cost(args.robots, args.categories)
        result = {"rows": rows}
        (out / "merge_cost.json").write_text(jsonio.dumps(result, indent=2) + "\n")
        merge_figure(rows, args.figure or out / "merge_cost.png")
    print(jsonio.dumps(result, indent=2))
    return 0
