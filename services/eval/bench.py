"""`artrack bench [--json] [--quick]`: the performance suite of DESIGN §7, in one run on one machine.

What is measured, in this order (docs/performance.md gives the figures, the machine and the goals):

1. the simulator on the bundled paper scenario (frames/s), then the driver's decoding of its telegram
   stream into ``Scan`` messages (stage ``decode``, telegrams/s); both are done before the pipeline is
   timed, so simulation and decoding never count in ``pipeline_fps``;
2. the whole in-process pipeline (:class:`services.eval.chain.Chain`, as ``artrack eval`` runs it, every
   message encoded and decoded between stages) on those scans and odometry: ``pipeline_fps``;
3. each stage alone on the same frames, called in the order of docs/architecture.md (``stage_fps``), the
   background again without ICP, and the median time of one ICP registration;
4. the tracker at 1, 10 and 50 targets in clutter (``services.tracker.bench_support``);
5. the peers on the same work, as ``peer time ÷ artrack time`` (higher is better): Stone Soup's JPDA
   (Kalman, CV) on the same detections, filterpy's ``IMMEstimator`` (CV Kalman + CT EKF) on the same
   single-target sequence, artlib's ``FuzzyART`` (one ``partial_fit`` per sample) on the same features;
6. the distributed pipeline: a router, ``artrack background``, ``artrack classifier``, ``artrack tracker``
   as processes; this process publishes the paper scans (and odometry) at 12.5 Hz and receives the tracks;
   latency = tracks received − scan published (monotonic clock), p50 and p99; ``cpu_share`` = CPU seconds
   of the three services over the window ÷ its wall time (a fraction of one core).

In-process figures are per CPU-second of this process (``time.process_time``): the machine may be shared,
and CPU time is what a frame costs whatever else runs. Wall-clock figures are reported beside them
(``*_wall``), with the load average. The distributed figures are wall-clock by nature.

With ``--json`` the last stdout line is one JSON object with the keys of DESIGN §7 (and extras).
Benchmarks measure; nothing here asserts on time.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from itertools import islice
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import jsonio, keys, schema
from common.config import Params, ScannerParams, add_params_arguments, params_from_args

F64 = NDArray[np.float64]

ROBOT = "bench"
FLEET = "bench"
SCENARIO = "paper"
RATE_HZ = 12.5

#: The goals of issue 12: (key path, comparison, threshold).
GOALS: tuple[tuple[str, str, float], ...] = (
    ("pipeline_fps", ">=", 250.0),
    ("latency_ms.p99", "<=", 10.0),
    ("cpu_share", "<", 0.25),
    ("tracker_hz.10", ">=", 500.0),
    ("tracker_hz.50", ">=", 100.0),
    ("peers.stonesoup_jpda", ">=", 10.0),
    ("peers.filterpy_imm", ">=", 3.0),
    ("peers.artlib_fuzzyart", ">=", 10.0),
)


@dataclass(frozen=True)
class BenchConfig:
    """How much work each part does. ``quick()`` is for tests: short, the figures mean little."""

    scenario: str = SCENARIO
    pipeline_frames: int | None = None  # None: the whole scenario (2250 frames for paper)
    tracker_frames: int = 300
    tracker_repeats: int = 3
    stonesoup_targets: int = 10
    stonesoup_frames: int = 40
    imm_steps: int = 1000
    art_samples: int = 3000
    latency_s: float = 30.0
    latency_warmup_s: float = 2.0
    distributed: bool = True
    seed: int = 0
    quick: bool = False
    params: Params = field(default_factory=Params)  # the parameter tree of every stage and service

    @classmethod
    def quick_config(cls) -> BenchConfig:
        return cls(pipeline_frames=80, tracker_frames=20, tracker_repeats=1, stonesoup_targets=10,
                   stonesoup_frames=3, imm_steps=100, art_samples=300, latency_s=2.0, latency_warmup_s=0.5,
                   quick=True)


# --------------------------------------------------------------------------- clocks and the machine


@dataclass
class Timer:
    """CPU seconds of this process and wall seconds, summed over the ``with`` blocks."""

    cpu: float = 0.0
    wall: float = 0.0

    @contextmanager
    def __call__(self) -> Iterator[None]:
        c0, w0 = time.process_time(), time.perf_counter()
        try:
            yield
        finally:
            self.cpu += time.process_time() - c0
            self.wall += time.perf_counter() - w0

    def rate(self, n: int) -> tuple[float, float]:
        """(per CPU-second, per wall-second)."""
        return n / max(self.cpu, 1e-9), n / max(self.wall, 1e-9)


def load_average() -> list[float]:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return []


def machine_info() -> dict[str, Any]:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    from importlib.metadata import PackageNotFoundError, version

    libs: dict[str, str | None] = {}
    for dist in ("scipy", "eclipse-zenoh", "kiss-icp", "stonesoup", "filterpy", "artlib"):
        try:
            libs[dist] = version(dist)
        except PackageNotFoundError:
            libs[dist] = None
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
            "libraries": libs, "platform": platform.platform(), "load_avg_start": load_average()}


# --------------------------------------------------------------------------- 1. sim and decode


@dataclass
class Frames:
    """The pre-generated input of the pipeline: scans and the odometry of the same stamps."""

    scans: list[schema.Scan] = field(default_factory=list)
    odoms: list[schema.Odom] = field(default_factory=list)


def simulate_and_decode(scenario: str, n_frames: int | None) -> tuple[Frames, dict[str, Any]]:
    """The scenario's telegrams (sim timed), then decoded into scans exactly as the driver and
    ``services.eval.sources.scenario_source`` do (decode timed)."""
    from services.driver.beams import telegram_to_scan
    from services.driver.s300 import TelegramDecoder
    from services.eval.sources import scenario_scanner
    from services.sim.scenario import load_scenario
    from services.sim.simulator import Simulator, odom_message

    sc = load_scenario(scenario)
    rate = float(sc.scanner.rate_hz)
    sim_t = Timer()
    with sim_t():
        sim_frames = list(islice(Simulator(sc).frames(), n_frames))
    cfg = ScannerParams(**scenario_scanner(sc)["scanner"])
    decoder = TelegramDecoder()
    out = Frames()
    dec_t = Timer()
    with dec_t():
        for f in sim_frames:
            for tel in decoder.feed(f.telegram):
                out.scans.append(telegram_to_scan(tel, cfg, robot=ROBOT, seq=len(out.scans),
                                                  stamp=tel.scan / rate))
    for seq, f in enumerate(sim_frames[: len(out.scans)]):
        out.odoms.append(odom_message(f, ROBOT, seq))
    n = len(sim_frames)
    sim_cpu, sim_wall = sim_t.rate(n)
    dec_cpu, dec_wall = dec_t.rate(len(out.scans))
    return out, {"frames": n, "beams": int(out.scans[0].ranges.shape[0]) if out.scans else 0,
                 "readings": int(sim_frames[0].words.shape[0]) if sim_frames else 0,
                 "sim_fps": sim_cpu, "sim_fps_wall": sim_wall, "decode_fps": dec_cpu, "decode_fps_wall": dec_wall}


# --------------------------------------------------------------------------- 2.-3. pipeline and stages


def bench_pipeline(frames: Frames, params: Params) -> dict[str, Any]:
    """The whole chain, as ``artrack eval`` runs it (every message encoded and decoded between stages, as
    the next process would receive it), frame by frame; then the same without the encoding, and with the
    background on odometry alone (no ICP)."""
    from services.eval.chain import Chain

    out: dict[str, Any] = {}
    for wire, icp in ((True, True), (False, True), (True, False)):
        # without ICP: as `--set background.registration.enabled=false`, odometry alone
        p = params if icp else params.with_overrides({"background.registration.enabled": False})
        chain = Chain(ROBOT, p, through_wire=wire)
        t = Timer()
        with t():
            for scan, odom in zip(frames.scans, frames.odoms, strict=True):
                chain.step(scan, [odom])
        cpu, wall = t.rate(len(frames.scans))
        suffix = ("" if wire else "_no_wire") + ("" if icp else "_no_icp")
        out[f"pipeline_fps{suffix}"], out[f"pipeline_fps{suffix}_wall"] = cpu, wall
    return out


@dataclass
class StageRun:
    fps: dict[str, float]
    fps_wall: dict[str, float]
    icp_ms: list[float]
    features: F64  # normalised features of every cluster (the Fuzzy ART peer's input)
    clusters: list[schema.Clusters]
    verified: list[schema.Verified]


def timed_registration(stage: Any, out: list[float]) -> None:
    """Record the CPU milliseconds of each ICP registration of a BackgroundStage (instance wrapper; the
    stage's behaviour is unchanged)."""
    reg = stage.registration
    inner = reg.register

    def register(*a: Any, **kw: Any) -> Any:
        c0 = time.process_time()
        try:
            return inner(*a, **kw)
        finally:
            out.append((time.process_time() - c0) * 1e3)

    reg.register = register


def bench_stages(frames: Frames, params: Params) -> StageRun:
    """Each stage alone (no encoding between them), in the order of the stage interface."""
    from services.background.pipeline import BackgroundStage
    from services.classifier.pipeline import ClassifierStage
    from services.tracker.pipeline import TrackerStage

    background, classifier, tracker = (BackgroundStage(params), ClassifierStage(params, robot=ROBOT),
                                       TrackerStage(params))
    icp_ms: list[float] = []
    timed_registration(background, icp_ms)
    tb, tc, tt = Timer(), Timer(), Timer()
    feats: list[F64] = []
    clusters_out: list[schema.Clusters] = []
    verified_out: list[schema.Verified] = []
    for scan, odom in zip(frames.scans, frames.odoms, strict=True):
        with tb():
            background.on_odom(odom)
            moving = background.on_scan(scan)
        with tc():
            clusters = classifier.on_moving(moving)
        with tt():
            _tracks, verified = tracker.on_clusters(clusters)
        with tc():
            classifier.on_verified(verified)
        with tb():
            background.on_verified(verified)
        feats.append(np.asarray(clusters.features, dtype=float).reshape(-1, 14))
        clusters_out.append(clusters)
        verified_out.append(verified)
    n = len(frames.scans)
    fps, fps_wall = {}, {}
    for name, t in (("background", tb), ("classifier", tc), ("tracker", tt)):
        fps[name], fps_wall[name] = t.rate(n)
    return StageRun(fps, fps_wall, icp_ms, np.concatenate(feats) if feats else np.zeros((0, 14)),
                    clusters_out, verified_out)


def bench_background_no_icp(frames: Frames, verified: list[schema.Verified], params: Params
                            ) -> tuple[float, float]:
    """The background stage with odometry alone (no ICP) on the same scans and the same feedback."""
    from services.background.pipeline import BackgroundStage

    stage = BackgroundStage(params.with_overrides({"background.registration.enabled": False}))
    t = Timer()
    with t():
        for scan, odom, ver in zip(frames.scans, frames.odoms, verified, strict=True):
            stage.on_odom(odom)
            stage.on_scan(scan)
            stage.on_verified(ver)
    return t.rate(len(frames.scans))


# --------------------------------------------------------------------------- 5. peers


def turning_sequence(steps: int, dt: float, seed: int) -> F64:
    """Noisy positions (σ 0.05 m) of one target going straight, turning at 0.6 rad/s, then straight."""
    rng = np.random.default_rng(seed)
    pos, heading, out = np.zeros(2), 0.3, []
    for k in range(steps):
        heading += (0.6 if steps // 3 <= k < 2 * steps // 3 else 0.0) * dt
        pos = pos + dt * np.array([math.cos(heading), math.sin(heading)])
        out.append(pos + rng.normal(0.0, 0.05, 2))
    return np.array(out)


def imm_peer(steps: int, seed: int, params: Params, n_targets: int = 1) -> dict[str, float]:
    """filterpy's IMMEstimator (a CV KalmanFilter and an EKF with the same CT model and Jacobian) against
    artrack's IMM on the same sequences, same models and parameters: ``n_targets`` independent targets, one
    IMMEstimator each for filterpy, one batched cycle for artrack (1: the single-target sequence of DESIGN
    §7). Returns the time ratio and the largest difference of the combined states (the same arithmetic)."""
    from filterpy.kalman import ExtendedKalmanFilter, IMMEstimator, KalmanFilter

    from services.tracker import imm, models

    dt = 1.0 / RATE_HZ
    cfg = params.tracker.imm
    z_all = np.stack([turning_sequence(steps + 1, dt, seed + k) for k in range(n_targets)], axis=1)  # (K, T, 2)
    x0 = np.stack([np.array([z[0], 0.5, z[1], 0.2, 0.1]) for z in z_all[0]])  # (T, 5)
    P0 = np.diag([0.1, 1.0, 0.1, 1.0, 0.3])

    class CTEKF(ExtendedKalmanFilter):  # type: ignore[misc]
        x: Any
        F: Any

        def predict_x(self, u: object = 0) -> None:
            prior = np.asarray(self.x).reshape(1, 5)
            self.F = models.ct_jacobian(prior, dt)[0]
            self.x = models.ct_transition(prior, dt).reshape(5, 1)

        def update(self, z: F64) -> None:  # type: ignore[override]
            super().update(z, HJacobian=lambda _x: models.H, Hx=lambda x: models.H @ x)

    refs = []
    for t in range(n_targets):
        kf = KalmanFilter(dim_x=5, dim_z=2)
        kf.F, kf.Q, kf.H = models.cv_transition(dt), models.cv_process_noise(dt, cfg.q_cv), models.H.copy()
        kf.R = imm.measurement_noise(cfg)
        ekf = CTEKF(dim_x=5, dim_z=2)
        ekf.Q, ekf.R = models.ct_process_noise(dt, cfg.q_ct, cfg.q_omega), imm.measurement_noise(cfg)
        for f in (kf, ekf):
            f.x, f.P = x0[t].reshape(5, 1).copy(), P0.copy()
        refs.append(IMMEstimator([kf, ekf], np.array(cfg.mu0), imm.transition_matrix(cfg)))
    zs = [[z.reshape(2, 1).copy() for z in frame] for frame in z_all[1:]]
    theirs_x = np.empty((steps, n_targets, 5))
    t_peer = Timer()
    with t_peer():
        for k, frame in enumerate(zs):
            for t, (ref, z) in enumerate(zip(refs, frame, strict=True)):
                ref.predict()
                ref.update(z)
                theirs_x[k, t] = ref.x.ravel()

    x = np.repeat(x0[:, None], 2, axis=1)
    P = np.broadcast_to(P0, (n_targets, 2, 5, 5)).copy()
    mu = np.tile(np.asarray(cfg.mu0, dtype=float), (n_targets, 1))
    ours_x = np.empty((steps, n_targets, 5))
    zr = [frame.copy() for frame in z_all[1:]]
    t_ours = Timer()
    with t_ours():
        for k, z in enumerate(zr):
            pred = imm.predict(x, P, mu, dt, cfg)
            x, P, mu = imm.update_single(pred, z)
            xbar, _ = imm.combine(x, P, mu)
            ours_x[k] = xbar
    return {"ratio": t_peer.cpu / max(t_ours.cpu, 1e-12), "targets": n_targets,
            "peer_us_per_step": t_peer.cpu / steps * 1e6, "artrack_us_per_step": t_ours.cpu / steps * 1e6,
            "max_state_difference": float(np.abs(ours_x - theirs_x).max())}


def art_peer(features: F64, n_samples: int) -> dict[str, Any]:
    """artlib's FuzzyART (ρ 0.85, α 1e-6, β 1, bounds [0, 1]^14, one ``partial_fit`` per sample) against
    :meth:`services.classifier.fuzzy_art.FuzzyART.learn` on the same normalised cluster features, in the
    same order. No category cap on our side, so that both do the same work; labels are compared."""
    from artlib import FuzzyART as ArtlibFuzzyART

    from services.classifier.fuzzy_art import FuzzyART

    x = np.ascontiguousarray(features[:n_samples], dtype=float)
    n = len(x)
    if n == 0:
        return {"ratio": math.nan, "samples": 0}
    ours = FuzzyART(rho=0.85, alpha=1e-6, beta=1.0, max_categories=max(n, 1))
    t_ours = Timer()
    with t_ours():
        labels = [ours.learn(v) for v in x]
    warm = ArtlibFuzzyART(rho=0.85, alpha=1e-6, beta=1.0)  # compiles artlib's numba kernels first
    warm.set_data_bounds(np.zeros(14), np.ones(14))
    for r in warm.prepare_data(x[:3]):
        warm.partial_fit(r[None])
    peer = ArtlibFuzzyART(rho=0.85, alpha=1e-6, beta=1.0)
    peer.set_data_bounds(np.zeros(14), np.ones(14))
    prepared = peer.prepare_data(x)
    rows = [prepared[i: i + 1] for i in range(n)]
    t_peer = Timer()
    with t_peer():
        for r in rows:
            peer.partial_fit(r)
    same = bool(np.array_equal(np.asarray(peer.labels_), np.asarray(labels)))
    return {"ratio": t_peer.cpu / max(t_ours.cpu, 1e-12), "samples": n, "categories": ours.n_categories,
            "peer_us_per_sample": t_peer.cpu / n * 1e6, "artrack_us_per_sample": t_ours.cpu / n * 1e6,
            "same_labels": same}


def stonesoup_peer(n_targets: int, frames: int, seed: int) -> float:
    from services.tracker.bench_support import stonesoup_ratio

    return float(stonesoup_ratio(n_targets, frames, seed, "jpda"))


# --------------------------------------------------------------------------- 6. distributed


@dataclass
class LatencyRun:
    latencies_ms: list[float]
    sent: int
    received: int
    cpu_share: float
    cpu_share_by_service: dict[str, float]
    window_s: float
    load_avg: list[float]
    #: the last ``Stats`` of each service: mean and p99 ms of its message handlers (runtime.Service)
    handler_ms: dict[str, dict[str, float]] = field(default_factory=dict)


def bench_distributed(frames: Frames, seconds: float, warmup_s: float, params: Params,
                      log: Callable[[str], None]) -> LatencyRun:
    """Scans (+ odometry) at 12.5 Hz into the real services; latency scan published → tracks received."""
    import psutil
    import zenoh

    from common.launch import Launcher
    from common.zconfig import ZenohSettings, open_session

    n_total = min(len(frames.scans), max(1, round((seconds + warmup_s) * RATE_HZ)))
    n_warm = min(n_total - 1, round(warmup_s * RATE_HZ))
    scan_bytes = [schema.encode(s) for s in frames.scans[:n_total]]
    odom_bytes = [schema.encode(o) for o in frames.odoms[:n_total]]
    stamps = [float(s.stamp) for s in frames.scans[:n_total]]
    tmp = Path(tempfile.mkdtemp(prefix="artrack-bench-"))
    procs = Launcher(tmp, env={"ARTRACK_ROBOT": ROBOT, "ARTRACK_FLEET": FLEET, "ARTRACK_LOG_LEVEL": "warning"},
                     params=params)
    published: dict[float, float] = {}
    received: dict[float, float] = {}
    lock = threading.Lock()
    session = None
    entities: list[Any] = []

    def on_tracks(sample: Any) -> None:
        t = time.monotonic()
        try:
            msg = schema.decode(sample.payload.to_bytes(), schema.Tracks)
        except schema.SchemaError:
            return
        with lock:
            received.setdefault(float(msg.stamp), t)

    stats: dict[str, schema.Stats] = {}

    def on_stats(sample: Any) -> None:
        try:
            msg = schema.decode(sample.payload.to_bytes(), schema.Stats)
        except schema.SchemaError:
            return
        with lock:
            stats[msg.node] = msg

    try:
        endpoint = procs.start_router()
        session = open_session(ZenohSettings(mode="client", connect=[endpoint]))
        entities.append(session.declare_subscriber(keys.key(FLEET, ROBOT, *keys.TRACKS), on_tracks))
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
                    "tracker": procs.start("tracker", "tracker", *common)}
        procs.wait_alive(session, FLEET, ROBOT, tuple(services))
        time.sleep(min(1.0, warmup_s))  # the classifier's fleet query at start (0.5 s)
        ps = {name: psutil.Process(p.pid) for name, p in services.items()}
        router_ps = psutil.Process(procs.process("router").pid)
        log(f"distributed: streaming {n_total} scans at {RATE_HZ} Hz ({n_warm} warm-up)")
        period = 1.0 / RATE_HZ
        cpu0: dict[str, float] = {}
        t_window0 = 0.0
        t0 = time.monotonic() + 0.05
        for k in range(n_total):
            due = t0 + k * period
            while (wait := due - time.monotonic()) > 0:
                time.sleep(wait)
            if k == n_warm:
                t_window0 = time.monotonic()
                cpu0 = {n: _cpu_seconds(p) for n, p in ps.items()}
                cpu0["router"] = _cpu_seconds(router_ps)
            odom_pub.put(odom_bytes[k])
            t = time.monotonic()
            scan_pub.put(scan_bytes[k])
            published[stamps[k]] = t
        t_end = t0 + n_total * period
        while (wait := t_end - time.monotonic()) > 0:
            time.sleep(wait)
        window = time.monotonic() - t_window0
        cpu1 = {n: _cpu_seconds(p) for n, p in ps.items()}
        cpu1["router"] = _cpu_seconds(router_ps)
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            with lock:
                if stamps[-1] in received:
                    break
            time.sleep(0.02)
        time.sleep(1.1)  # one more round of stats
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
    measured = stamps[n_warm:]
    lat = [(received[s] - published[s]) * 1e3 for s in measured if s in received]
    share = {n: (cpu1[n] - cpu0[n]) / max(window, 1e-9) for n in cpu1}
    handler = {n: {"mean": float(st.latency_ms), "p99": float(st.extra.get("latency_p99_ms", math.nan))}
               for n, st in stats.items() if n in ("background", "classifier", "tracker")}
    return LatencyRun(lat, len(measured), len(lat), sum(v for n, v in share.items() if n != "router"),
                      share, window, load_average(), handler)


def _cpu_seconds(p: Any) -> float:
    t = p.cpu_times()
    return float(t.user + t.system)


# --------------------------------------------------------------------------- the suite


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else math.nan


def run_suite(cfg: BenchConfig, log: Callable[[str], None]) -> dict[str, Any]:
    from services.driver.capture import decode_rate
    from services.tracker.bench_support import tracker_updates_per_s

    out: dict[str, Any] = {}
    machine = machine_info()
    log(f"sim and decode: {cfg.scenario} (load {machine['load_avg_start']})")
    frames, sim = simulate_and_decode(cfg.scenario, cfg.pipeline_frames)
    log(f"pipeline: {len(frames.scans)} frames")
    pipe = bench_pipeline(frames, cfg.params)
    load_pipeline = load_average()
    log("stages")
    stages = bench_stages(frames, cfg.params)
    no_icp, no_icp_wall = bench_background_no_icp(frames, stages.verified, cfg.params)
    telegrams_per_s = decode_rate(telegrams=200 if cfg.quick else 5000, readings=sim["readings"] or 541)
    log("tracker: 1, 10, 50 targets in clutter")
    tracker_hz = {str(n): float(tracker_updates_per_s(n, cfg.tracker_frames, cfg.seed, cfg.tracker_repeats))
                  for n in (1, 10, 50)}
    log("peers: filterpy IMM, artlib Fuzzy ART, Stone Soup JPDA")
    imm = imm_peer(cfg.imm_steps, cfg.seed, cfg.params)
    imm10 = imm_peer(max(cfg.imm_steps // 10, 10), cfg.seed, cfg.params, n_targets=10)
    art = art_peer(stages.features, cfg.art_samples)
    stonesoup = stonesoup_peer(cfg.stonesoup_targets, cfg.stonesoup_frames, cfg.seed)
    load_inprocess = load_average()

    out["pipeline_fps"] = pipe["pipeline_fps"]
    out["stage_fps"] = {"decode": sim["decode_fps"], **stages.fps}
    lat: LatencyRun | None = None
    if cfg.distributed:
        log("distributed: router, background, classifier, tracker")
        try:
            lat = bench_distributed(frames, cfg.latency_s, cfg.latency_warmup_s, cfg.params, log)
        except (OSError, RuntimeError, TimeoutError) as exc:  # the other figures still count
            log(f"distributed run failed: {exc}")
            out["distributed_error"] = str(exc)[-2000:]
    out["latency_ms"] = {"p50": percentile(lat.latencies_ms, 50) if lat else math.nan,
                         "p99": percentile(lat.latencies_ms, 99) if lat else math.nan}
    out["cpu_share"] = lat.cpu_share if lat else math.nan
    out["tracker_hz"] = tracker_hz
    out["peers"] = {"stonesoup_jpda": stonesoup, "filterpy_imm": imm["ratio"], "artlib_fuzzyart": art["ratio"]}
    # extras
    out["pipeline_fps_wall"] = pipe["pipeline_fps_wall"]
    out["pipeline_fps_no_wire"] = pipe["pipeline_fps_no_wire"]
    out["pipeline_fps_no_wire_wall"] = pipe["pipeline_fps_no_wire_wall"]
    out["pipeline_fps_no_icp"] = pipe["pipeline_fps_no_icp"]
    out["pipeline_fps_no_icp_wall"] = pipe["pipeline_fps_no_icp_wall"]
    out["stage_fps_wall"] = {"decode": sim["decode_fps_wall"], **stages.fps_wall}
    out["sim_fps"] = sim["sim_fps"]
    out["sim_fps_wall"] = sim["sim_fps_wall"]
    out["decode_telegrams_per_s"] = telegrams_per_s
    out["background_fps_no_icp"] = no_icp
    out["background_fps_no_icp_wall"] = no_icp_wall
    out["background_icp_median_ms"] = percentile(stages.icp_ms, 50)
    out["background_icp_p99_ms"] = percentile(stages.icp_ms, 99)
    out["frames"] = len(frames.scans)
    out["beams"] = sim["beams"]
    if lat is not None:
        out["latency_ms"].update(mean=float(np.mean(lat.latencies_ms)) if lat.latencies_ms else math.nan,
                                 max=max(lat.latencies_ms, default=math.nan), frames=lat.sent,
                                 received=lat.received, window_s=lat.window_s)
        out["cpu_share_by_service"] = lat.cpu_share_by_service
        out["service_handler_ms"] = lat.handler_ms
    out["peer_details"] = {"filterpy_imm": imm, "filterpy_imm_10_targets": imm10, "artlib_fuzzyart": art,
                           "stonesoup_jpda": {"targets": cfg.stonesoup_targets, "frames": cfg.stonesoup_frames}}
    machine.update(load_avg_pipeline=load_pipeline, load_avg_inprocess_end=load_inprocess,
                   load_avg_distributed_end=lat.load_avg if lat else [])
    out["machine"] = machine
    out["scenario"] = cfg.scenario
    out["params"] = cfg.params.as_dict()
    out["params_hash"] = cfg.params.hash
    out["quick"] = cfg.quick
    out["clock"] = "in-process: per CPU-second of this process (process_time); *_wall: per wall second"
    out["goals"] = goal_report(out)
    return out


def lookup(d: dict[str, Any], path: str) -> Any:
    v: Any = d
    for k in path.split("."):
        v = v.get(k) if isinstance(v, dict) else None
    return v


def goal_report(out: dict[str, Any]) -> dict[str, Any]:
    """Each goal of issue 12: the figure, the goal, met or not, and by how much it is missed."""
    rep: dict[str, Any] = {}
    for path, op, goal in GOALS:
        v = lookup(out, path)
        if not isinstance(v, int | float) or not math.isfinite(v):
            rep[path] = {"value": None, "goal": f"{op} {goal:g}", "met": None}
            continue
        met = {">=": v >= goal, "<=": v <= goal, "<": v < goal}[op]
        missed = 0.0 if met else (goal / v if op == ">=" else v / goal)
        rep[path] = {"value": v, "goal": f"{op} {goal:g}", "met": bool(met), "missed_by_factor": missed}
    return rep


def _rounded(v: Any) -> Any:
    """Bench figures to 4 decimals (the JSON writer makes the rest strict)."""
    v = jsonio.plain(v)
    if isinstance(v, float):
        return round(v, 4)
    if isinstance(v, dict):
        return {k: _rounded(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_rounded(x) for x in v]
    return v


def print_table(out: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    def fmt(v: Any, unit: str = "") -> str:
        if not isinstance(v, int | float) or not math.isfinite(v):
            return "—"
        return f"{v:,.3f}{unit}" if abs(v) < 1 else f"{v:,.1f}{unit}"

    goals = out["goals"]

    def status(path: str) -> str:
        g = goals.get(path)
        if not g or g["met"] is None:
            return ""
        return f"[green]{g['goal']} ok[/]" if g["met"] else f"[red]{g['goal']} missed ×{g['missed_by_factor']:.2f}[/]"

    m = out["machine"]
    t = Table(title=f"artrack bench — {out['scenario']} scenario, {out['frames']} frames, {out['beams']} beams"
                    + (" (quick: figures not meaningful)" if out["quick"] else ""))
    t.add_column("measure")
    t.add_column("value", justify="right")
    t.add_column("wall clock", justify="right")
    t.add_column("goal")
    t.add_row("pipeline, in process", fmt(out["pipeline_fps"], " fps"), fmt(out["pipeline_fps_wall"], " fps"),
              status("pipeline_fps"))
    t.add_row("  ... without encoding between stages", fmt(out["pipeline_fps_no_wire"], " fps"),
              fmt(out["pipeline_fps_no_wire_wall"], " fps"), "")
    t.add_row("  ... background without ICP (--no-icp)", fmt(out["pipeline_fps_no_icp"], " fps"),
              fmt(out["pipeline_fps_no_icp_wall"], " fps"), "")
    for s in ("decode", "background", "classifier", "tracker"):
        t.add_row(f"  stage {s}", fmt(out["stage_fps"][s], " fps"), fmt(out["stage_fps_wall"][s], " fps"), "")
    t.add_row("  background without ICP", fmt(out["background_fps_no_icp"], " fps"),
              fmt(out["background_fps_no_icp_wall"], " fps"), "")
    t.add_row("  ICP registration, median / p99",
              f"{fmt(out['background_icp_median_ms'])} / {fmt(out['background_icp_p99_ms'])} ms", "", "")
    t.add_row("simulator", fmt(out["sim_fps"], " fps"), fmt(out["sim_fps_wall"], " fps"), "")
    t.add_row("decode (541 readings)", fmt(out["decode_telegrams_per_s"], " tel/s"), "", "")
    lat = out["latency_ms"]
    t.add_row("distributed latency p50", "", fmt(lat["p50"], " ms"), "")
    t.add_row("distributed latency p99", "", fmt(lat["p99"], " ms"), status("latency_ms.p99"))
    t.add_row("CPU share of the services", fmt(out["cpu_share"]), "", status("cpu_share"))
    h = out.get("service_handler_ms") or {}
    if h:
        t.add_row("  handler p99 background / classifier / tracker", "",
                  " / ".join(fmt(h.get(n, {}).get("p99")) for n in ("background", "classifier", "tracker")) + " ms",
                  "")
    for n in ("1", "10", "50"):
        t.add_row(f"tracker, {n} targets in clutter", fmt(out["tracker_hz"][n], " upd/s"), "",
                  status(f"tracker_hz.{n}"))
    for k, label in (("stonesoup_jpda", "Stone Soup JPDA ÷ artrack"), ("filterpy_imm", "filterpy IMM ÷ artrack"),
                     ("artlib_fuzzyart", "artlib FuzzyART ÷ artrack")):
        t.add_row(label, fmt(out["peers"][k], "×"), "", status(f"peers.{k}"))
    t.add_row("  filterpy IMM ÷ artrack, 10 targets (batched)",
              fmt(out["peer_details"]["filterpy_imm_10_targets"]["ratio"], "×"), "", "")
    console = Console(width=120)
    console.print(t)
    console.print(f"{m['cpu']}, {m['cores']} cores, Python {m['python']}, numpy {m['numpy']}; load average "
                  f"{m['load_avg_start']} at start, {m['load_avg_distributed_end'] or m['load_avg_inprocess_end']}"
                  " at end. Values: per CPU-second of the bench process.", highlight=False)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object (DESIGN §7) as the last line")
    p.add_argument("--quick", action="store_true", help="short runs (for tests: the figures mean little)")
    p.add_argument("--scenario", default=SCENARIO, help="scenario for the pipeline figures (default: paper)")
    p.add_argument("--frames", type=int, default=None, metavar="N",
                   help="pipeline frames (default: the whole scenario; --quick: 80)")
    p.add_argument("--latency-s", type=float, default=None, metavar="S",
                   help="seconds of scans at 12.5 Hz for the distributed latency (default 30; --quick: 2)")
    p.add_argument("--no-distributed", action="store_true", help="skip the distributed latency and CPU share")
    p.add_argument("--seed", type=int, default=0)
    add_params_arguments(p)


def config_from_args(args: argparse.Namespace) -> BenchConfig:
    cfg = BenchConfig.quick_config() if args.quick else BenchConfig()
    cfg = replace(cfg, scenario=args.scenario, seed=args.seed, distributed=not args.no_distributed,
                  params=params_from_args(args))
    if args.frames is not None:
        cfg = replace(cfg, pipeline_frames=args.frames)
    if args.latency_s is not None:
        cfg = replace(cfg, latency_s=args.latency_s)
    return cfg


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)

    t0 = time.monotonic()

    def log(msg: str) -> None:
        print(f"[bench {time.monotonic() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    out = run_suite(cfg, log)
    print_table(out)
    if args.json:
        figures = _rounded({k: v for k, v in out.items() if k != "params"})  # the tree as it is
        print(jsonio.dumps({**figures, "params": out["params"]}), flush=True)
    return 1 if "distributed_error" in out else 0
