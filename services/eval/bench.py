"""`artrack bench [--json] [--quick]`: the performance suite of DESIGN §7, in one run on one machine.

What is measured (docs/performance.md gives the figures, the machine and the goals of issue 21):

1. the simulator on the bundled paper scenario, and on the same scenario seen by two other scanner
   geometries built from the S300 simulator's ray caster (541 beams: 270° at 0.5°, 12.5 Hz; 1081 beams:
   270° at 0.25°, 25 Hz); done once, before anything is timed;
2. ``runs`` times (default 3), one after the other: the driver's decoding of the telegram stream (stage
   ``decode``); the whole in-process pipeline (:class:`services.eval.chain.Chain`, as ``artrack eval`` runs
   it, every message encoded and decoded between stages): ``pipeline_fps``, also without the encoding and
   with the background on odometry alone; each stage alone on the same frames (``stage_fps``) and one ICP
   registration; the same pipeline and stages on the 1081-beam scans (``pipeline_fps_1081``) and on the
   541-beam scans (for the growth figure); the tracker at 1 … 200 targets in clutter
   (``services.tracker.bench_support``); the peers on the same work, as ``peer time ÷ artrack time`` (higher
   is better): Stone Soup's brute-force ``JPDA`` and its ``JPDAwithEHM`` (Kalman, CV) on the same
   detections, filterpy's ``IMMEstimator`` (CV Kalman + CT EKF) on the same single-target sequence, artlib's
   ``FuzzyART`` (one ``partial_fit`` per sample) on the same features;
3. the distributed pipeline (services.eval.bench_distributed): the paper scans at 12.5 Hz through the real
   services, ``runs`` consecutive windows of ``latency_s`` seconds (latency p50/p99, CPU share), optionally
   again with another process busy on one core (``--busy-core``); the 1081-beam scans at 25 Hz (does it keep
   up in real time); optionally a long run (``--soak-s``, ``--long`` = 10 minutes) for resident memory.

Every figure is the median of its runs (the headline value, under the key of DESIGN §7), with the runs'
min / median / max beside it in ``spread`` (keyed by the figure's dotted path). In-process figures are per
CPU-second of this process (``time.process_time``; the tracker's per CPU-second of its thread): the machine
may be shared, and CPU time is what a frame costs whatever else runs. Wall-clock figures are reported
beside them (``*_wall``), with the load average before and after each part. The distributed figures are
wall-clock by nature. ``--figure PNG`` writes the growth figure (time per frame against beams and targets).

With ``--json`` the last stdout line is one JSON object with the keys of DESIGN §7 (and extras).
Benchmarks measure; nothing here asserts on time.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from itertools import islice
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import jsonio, schema
from common.config import Params, ScannerParams, add_params_arguments, params_from_args
from services.eval.bench_distributed import (
    DistributedRun,
    load_average,
    percentile,
    run_distributed,
    service_internals,
)

F64 = NDArray[np.float64]

ROBOT = "bench"
SCENARIO = "paper"
RATE_HZ = 12.5

#: The goals of issue 21: (key path, comparison, threshold). ``latency_ms_busy_core`` and ``rss_mb_max`` after
#: 10 minutes are only measured when asked (``--busy-core``, ``--long``); ``rss_mb_max`` is otherwise the
#: figure after the short distributed run (``rss_after_s`` says how long the services had run).
GOALS: tuple[tuple[str, str, float], ...] = (
    ("pipeline_fps", ">=", 300.0),
    ("pipeline_fps_1081", ">=", 150.0),
    ("pipeline_fps_suite.median", ">=", 250.0),
    ("latency_ms.p99", "<=", 10.0),
    ("latency_ms_busy_core.p99", "<=", 10.0),
    ("cpu_share", "<=", 0.10),
    ("distributed_1081.real_time", "==", 1.0),
    ("tracker_hz.10", ">=", 800.0),
    ("tracker_hz.50", ">=", 300.0),
    ("tracker_hz.200", ">=", 60.0),
    ("peers.stonesoup_jpda", ">=", 10.0),
    ("peers.stonesoup_jpda_ehm_10", ">=", 10.0),
    ("peers.stonesoup_jpda_ehm_50", ">=", 10.0),
    ("peers.filterpy_imm", ">=", 3.0),
    ("peers.artlib_fuzzyart", ">=", 10.0),
    ("rss_mb_max", "<=", 80.0),
)

#: Scanner geometries of the growth figure: beams → (field of view used °, resolution °, scans/s). 361 is the
#: paper's S300 set-up; 1081 is the 270° at 0.25° scanner of issue 21 (25 Hz).
GEOMETRIES: dict[int, tuple[float, float, float]] = {361: (180.0, 0.5, 12.5), 541: (270.0, 0.5, 12.5),
                                                     1081: (270.0, 0.25, 25.0)}
WIDE = 1081


@dataclass(frozen=True)
class BenchConfig:
    """How much work each part does. ``quick_config()`` is for tests: short, the figures mean little."""

    scenario: str = SCENARIO
    pipeline_frames: int | None = None  # None: the whole scenario (2250 frames for paper)
    runs: int = 3
    tracker_frames: int = 300
    tracker_targets: tuple[int, ...] = (1, 2, 5, 10, 20, 50, 100, 200)
    stonesoup_frames: int = 40  # 10 targets (JPDA and EHM)
    stonesoup_frames_50: int = 20  # 50 targets (EHM)
    imm_steps: int = 1000
    art_samples: int = 3000
    geometry_frames: int = 600  # frames of the 541- and 1081-beam pipelines
    #: development seeds of the procedural suite (`artrack scenarios generate`), and the frames of each
    suite_seeds: tuple[int, ...] = tuple(range(10))
    suite_frames: int = 300
    latency_s: float = 30.0  # one latency window
    latency_warmup_s: float = 2.0
    wide_latency_s: float = 20.0  # the 1081-beam stream at 25 Hz
    distributed: bool = True
    busy_core: str | None = None  # None, "pinned", "free"
    soak_s: float = 0.0  # > 0: a long distributed run for resident memory
    figure: Path | None = None
    seed: int = 0
    quick: bool = False
    params: Params = field(default_factory=Params)  # the parameter tree of every stage and service

    @classmethod
    def quick_config(cls) -> BenchConfig:
        return cls(pipeline_frames=80, runs=3, tracker_frames=12, tracker_targets=(1, 10, 50, 200),
                   stonesoup_frames=3, stonesoup_frames_50=2, imm_steps=100, art_samples=300, geometry_frames=30,
                   suite_seeds=(0, 1), suite_frames=10,
                   latency_s=1.0, latency_warmup_s=0.5, wide_latency_s=1.0, quick=True)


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
            "libraries": libs, "platform": platform.platform(), "load_avg_start": load_average(),
            "commit": _commit()}


def _commit() -> str | None:
    import subprocess

    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=Path(__file__).resolve().parents[2],
                             capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


# --------------------------------------------------------------------------- 1. sim and decode


@dataclass
class Frames:
    """The pre-generated input of the pipeline: scans and the odometry of the same stamps."""

    scans: list[schema.Scan] = field(default_factory=list)
    odoms: list[schema.Odom] = field(default_factory=list)


@dataclass
class Simulated:
    """One scenario's simulated telegrams and odometry, the scanner table to decode them, and the sim's speed."""

    telegrams: list[bytes]
    odoms: list[schema.Odom]
    scanner: ScannerParams
    rate_hz: float
    sim_fps: float
    sim_fps_wall: float
    readings: int


def scenario_geometry(scenario: str, beams: int | None, duration_s: float | None = None) -> Any:
    """The scenario, seen by the scanner geometry of ``beams`` (GEOMETRIES; None: as the file says) and
    lasting ``duration_s`` (None: as the file says). The world, the observer and the targets are unchanged:
    the S300 simulator's ray caster casts the other beams."""
    from services.sim.scenario import load_scenario

    sc = load_scenario(scenario)
    if beams is not None:
        fov, res, rate = GEOMETRIES[beams]
        sc = replace(sc, scanner=replace(sc.scanner, fov_deg=fov, resolution_deg=res, rate_hz=rate))
    if duration_s is not None:
        sc = replace(sc, duration_s=duration_s)
    return sc


def geometry_params(params: Params, beams: int) -> Params:
    """The parameter tree with the scanner table of the geometry of ``beams``."""
    fov, res, rate = GEOMETRIES[beams]
    return params.with_overrides({"scanner.fov_deg": fov, "scanner.resolution_deg": res, "scanner.rate_hz": rate})


def simulate(sc: Any, n_frames: int | None) -> Simulated:
    """The scenario's telegrams and odometry, the simulator timed."""
    from services.eval.sources import scenario_scanner
    from services.sim.simulator import Simulator, odom_message

    sim_t = Timer()
    with sim_t():
        sim_frames = list(islice(Simulator(sc).frames(), n_frames))
    cpu, wall = sim_t.rate(len(sim_frames))
    odoms = [odom_message(f, ROBOT, seq) for seq, f in enumerate(sim_frames)]
    return Simulated([f.telegram for f in sim_frames], odoms, ScannerParams(**scenario_scanner(sc)["scanner"]),
                     float(sc.scanner.rate_hz), cpu, wall,
                     int(sim_frames[0].words.shape[0]) if sim_frames else 0)


def decode(sim: Simulated) -> tuple[Frames, float, float]:
    """The telegrams decoded into scans exactly as the driver and ``services.eval.sources.scenario_source``
    do (timed: stage ``decode``), each with the odometry of its frame."""
    from services.driver.beams import telegram_to_scan
    from services.driver.s300 import TelegramDecoder

    decoder = TelegramDecoder()
    out = Frames()
    t = Timer()
    with t():
        for tel_bytes in sim.telegrams:
            for tel in decoder.feed(tel_bytes):
                out.scans.append(telegram_to_scan(tel, sim.scanner, robot=ROBOT, seq=len(out.scans),
                                                  stamp=tel.scan / sim.rate_hz))
    out.odoms = sim.odoms[: len(out.scans)]
    cpu, wall = t.rate(len(out.scans))
    return out, cpu, wall


# --------------------------------------------------------------------------- 2. pipeline and stages


def bench_pipeline(frames: Frames, params: Params, variants: bool = True) -> dict[str, float]:
    """The whole chain, as ``artrack eval`` runs it (every message encoded and decoded between stages, as
    the next process would receive it), frame by frame; with ``variants`` also without the encoding, and
    with the background on odometry alone (no ICP)."""
    from services.eval.chain import Chain

    out: dict[str, float] = {}
    for wire, icp in ((True, True), (False, True), (True, False)) if variants else ((True, True),):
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
class SuiteScene:
    """One procedural scene's frames and its parameter tree (its own scanner)."""

    seed: int
    params: Params
    scans: list[schema.Scan]
    odoms: list[list[schema.Odom]]


def suite_scenes(cfg: BenchConfig) -> list[SuiteScene]:
    """The first ``suite_frames`` frames of each procedural scene of ``suite_seeds`` (generated, then read as
    `artrack eval` reads a scenario file), each with its own scanner in the tree (services/eval/run.py)."""
    import tempfile

    from services.eval.sources import open_source
    from services.sim.generate import generate_scenario, scenario_file_name

    out = []
    with tempfile.TemporaryDirectory(prefix="artrack-bench-suite-") as tmp:
        for seed in cfg.suite_seeds:
            path = Path(tmp) / scenario_file_name(seed)
            path.write_text(generate_scenario(seed))
            src = open_source(str(path), robot=ROBOT, max_frames=cfg.suite_frames)
            params = cfg.params.with_overrides({f"scanner.{k}": v for k, v in src.params_base["scanner"].items()})
            out.append(SuiteScene(seed, params, [f.scan for f in src.frames], [list(f.odom) for f in src.frames]))
    return out


def bench_suite(scenes: list[SuiteScene]) -> dict[str, float]:
    """The whole chain (with encoding, as ``pipeline_fps``) on each suite scene: CPU frames/s by seed."""
    from services.eval.chain import Chain

    out: dict[str, float] = {}
    for sc in scenes:
        chain = Chain(ROBOT, sc.params)
        t = Timer()
        with t():
            for scan, odoms in zip(sc.scans, sc.odoms, strict=True):
                chain.step(scan, odoms)
        out[str(sc.seed)] = t.rate(len(sc.scans))[0]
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
    """Record the CPU milliseconds of each ICP registration of a BackgroundStage (an instance wrapper of the
    registration's ``align``, which the stage calls once per frame; its behaviour is unchanged)."""
    reg = stage.registration
    inner = reg.align

    def align(*a: Any, **kw: Any) -> Any:
        c0 = time.process_time()
        try:
            return inner(*a, **kw)
        finally:
            out.append((time.process_time() - c0) * 1e3)

    reg.align = align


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
        assert moving is not None  # the bench's frames are in order: none is dropped
        with tc():
            clusters = classifier.on_moving(moving)
        assert clusters is not None
        with tt():
            out = tracker.on_clusters(clusters)
        assert out is not None
        verified = out[1]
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


# --------------------------------------------------------------------------- 3. peers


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


def stonesoup_peers(cfg: BenchConfig) -> dict[str, float]:
    """Stone Soup ÷ artrack: brute-force JPDA and JPDAwithEHM at 10 targets, JPDAwithEHM at 50."""
    from services.tracker.bench_support import stonesoup_ratios

    r10 = stonesoup_ratios(10, cfg.stonesoup_frames, cfg.seed, ("jpda", "ehm"))
    r50 = stonesoup_ratios(50, cfg.stonesoup_frames_50, cfg.seed, ("ehm",))
    return {"peers.stonesoup_jpda": r10["jpda"], "peers.stonesoup_jpda_ehm_10": r10["ehm"],
            "peers.stonesoup_jpda_ehm_50": r50["ehm"]}


# --------------------------------------------------------------------------- the runs and their spread


def spread_of(values: list[float]) -> dict[str, Any]:
    """min / median / max of one figure over the runs (and the runs themselves, in order)."""
    v = [float(x) for x in values if isinstance(x, int | float) and math.isfinite(x)]
    if not v:
        return {"min": math.nan, "median": math.nan, "max": math.nan, "runs": []}
    return {"min": min(v), "median": float(statistics.median(v)), "max": max(v), "runs": v}


def set_path(d: dict[str, Any], path: str, value: Any) -> None:
    *head, last = path.split(".")
    for k in head:
        d = d.setdefault(k, {})
    d[last] = value


def lookup(d: dict[str, Any], path: str) -> Any:
    v: Any = d
    for k in path.split("."):
        v = v.get(k) if isinstance(v, dict) else None
    return v


@dataclass
class Inputs:
    """Everything simulated before timing: the main scenario and the other geometries (by beams)."""

    main: Simulated
    geometries: dict[int, Simulated]
    suite: list[SuiteScene] = field(default_factory=list)


def inprocess_run(cfg: BenchConfig, inputs: Inputs, log: Callable[[str], None]) -> tuple[dict[str, float],
                                                                                          dict[str, Any]]:
    """One run of every in-process figure: a flat {dotted key: value} and the peers' details."""
    from services.driver.capture import decode_rate
    from services.tracker.bench_support import tracker_updates_per_s

    flat: dict[str, float] = {}
    frames, dec, dec_wall = decode(inputs.main)
    flat["stage_fps.decode"], flat["stage_fps_wall.decode"] = dec, dec_wall
    log(f"  pipeline: {len(frames.scans)} frames (with and without encoding, without ICP)")
    flat.update(bench_pipeline(frames, cfg.params))
    log("  stages")
    stages = bench_stages(frames, cfg.params)
    for s in stages.fps:
        flat[f"stage_fps.{s}"], flat[f"stage_fps_wall.{s}"] = stages.fps[s], stages.fps_wall[s]
    flat["background_icp_median_ms"] = percentile(stages.icp_ms, 50)
    flat["background_icp_p99_ms"] = percentile(stages.icp_ms, 99)
    flat["background_fps_no_icp"], flat["background_fps_no_icp_wall"] = bench_background_no_icp(
        frames, stages.verified, cfg.params)
    flat["decode_telegrams_per_s"] = decode_rate(telegrams=200 if cfg.quick else 5000,
                                                 readings=inputs.main.readings or 541)
    for beams, sim in inputs.geometries.items():
        log(f"  pipeline and stages, {beams} beams")
        g_frames, g_dec, _ = decode(sim)
        g_frames = Frames(g_frames.scans[: cfg.geometry_frames], g_frames.odoms[: cfg.geometry_frames])
        g_params = geometry_params(cfg.params, beams)
        g_pipe = bench_pipeline(g_frames, g_params, variants=False)
        flat[f"pipeline_fps_{beams}"], flat[f"pipeline_fps_{beams}_wall"] = (g_pipe["pipeline_fps"],
                                                                             g_pipe["pipeline_fps_wall"])
        g_stages = bench_stages(g_frames, g_params)
        flat[f"stage_fps_{beams}.decode"] = g_dec
        for s in g_stages.fps:
            flat[f"stage_fps_{beams}.{s}"] = g_stages.fps[s]
    if inputs.suite:
        log(f"  pipeline on {len(inputs.suite)} procedural suite scenes")
        by_seed = bench_suite(inputs.suite)
        for seed, fps in by_seed.items():
            flat[f"pipeline_fps_suite.by_seed.{seed}"] = fps
        flat["pipeline_fps_suite.median"] = float(np.median(list(by_seed.values())))
    log(f"  tracker: {', '.join(map(str, cfg.tracker_targets))} targets in clutter")
    for n in cfg.tracker_targets:
        hz = float(tracker_updates_per_s(n, cfg.tracker_frames, cfg.seed, repeats=1))
        flat[f"tracker_hz.{n}" if str(n) in ("1", "10", "50", "200") else f"tracker_hz_more.{n}"] = hz
    log("  peers: filterpy IMM, artlib Fuzzy ART, Stone Soup JPDA and JPDAwithEHM")
    imm = imm_peer(cfg.imm_steps, cfg.seed, cfg.params)
    imm10 = imm_peer(max(cfg.imm_steps // 10, 10), cfg.seed, cfg.params, n_targets=10)
    art = art_peer(stages.features, cfg.art_samples)
    flat["peers.filterpy_imm"], flat["peers.artlib_fuzzyart"] = imm["ratio"], art["ratio"]
    flat["peers.filterpy_imm_10_targets"] = imm10["ratio"]
    flat.update(stonesoup_peers(cfg))
    details = {"filterpy_imm": imm, "filterpy_imm_10_targets": imm10, "artlib_fuzzyart": art,
               "stonesoup_jpda": {"targets": 10, "frames": cfg.stonesoup_frames},
               "stonesoup_jpda_ehm_50": {"targets": 50, "frames": cfg.stonesoup_frames_50},
               "frames": len(frames.scans), "beams": int(frames.scans[0].ranges.shape[0]) if frames.scans else 0}
    return flat, details


def merge_details(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The peers' details of the last run, with the checks over every run (largest state difference of
    the IMMs; whether the Fuzzy ART labels were equal in all runs)."""
    out = dict(runs[-1])
    for k in ("filterpy_imm", "filterpy_imm_10_targets"):
        out[k] = {**runs[-1][k], "max_state_difference": max(r[k]["max_state_difference"] for r in runs)}
    out["artlib_fuzzyart"] = {**runs[-1]["artlib_fuzzyart"],
                              "same_labels": all(r["artlib_fuzzyart"].get("same_labels", False) for r in runs)}
    return out


def window_figures(run: DistributedRun, prefix: str, spread: dict[str, Any]) -> dict[str, Any]:
    """Latency figures of a distributed run: per window p50, p99 and CPU share (their median is the
    headline, their spread goes to ``spread[prefix…]``), the pooled figures over all windows beside them."""
    p50 = [percentile(w.latencies_ms, 50) for w in run.windows]
    p99 = [percentile(w.latencies_ms, 99) for w in run.windows]
    cpu = [w.cpu_share for w in run.windows]
    spread[f"{prefix}.p50"], spread[f"{prefix}.p99"] = spread_of(p50), spread_of(p99)
    spread[f"{prefix}.cpu_share"] = spread_of(cpu)
    pooled = run.all_latencies()
    return {"p50": spread_of(p50)["median"], "p99": spread_of(p99)["median"],
            "mean": float(np.mean(pooled)) if pooled else math.nan, "max": max(pooled, default=math.nan),
            "p99_pooled": percentile(pooled, 99), "frames": sum(w.sent for w in run.windows),
            "received": sum(w.received for w in run.windows), "windows": len(run.windows),
            "window_s": float(np.mean([w.wall_s for w in run.windows])) if run.windows else math.nan,
            "cpu_share": spread_of(cpu)["median"],
            # the shares of the window whose total is the median (they add up to the headline share)
            "cpu_share_by_service": (min(run.windows, key=lambda w: abs(w.cpu_share - spread_of(cpu)["median"]))
                                     .cpu_share_by_service if run.windows else {}),
            "hops_ms": {h: {"p50": percentile(v, 50), "p99": percentile(v, 99), "max": max(v, default=math.nan),
                            "mean": float(np.mean(v)) if v else math.nan} for h, v in run.hops_ms.items()},
            "service_internals": service_internals(run.stats), "busy_core": run.busy_core,
            "load_avg_end": run.load_avg, "beams": run.beams, "rate_hz": run.rate_hz}


def growth(spread: dict[str, Any], main_beams: int, cfg: BenchConfig) -> dict[str, Any]:
    """Milliseconds (CPU) per frame against beams (pipeline and stages) and against targets (tracker), as
    min / median / max over the runs (from the frames-per-second spreads)."""

    def ms(key: str) -> dict[str, float]:
        s = spread.get(key)
        if not s or not s["runs"]:
            return {"min": math.nan, "median": math.nan, "max": math.nan}
        return {"min": 1e3 / s["max"], "median": 1e3 / s["median"], "max": 1e3 / s["min"]}

    beams: dict[str, Any] = {str(main_beams): {"pipeline_ms": ms("pipeline_fps"), **{
        f"{s}_ms": ms(f"stage_fps.{s}") for s in ("background", "classifier", "tracker")}}}
    for b in sorted(GEOMETRIES):
        if b != main_beams and f"pipeline_fps_{b}" in spread:
            beams[str(b)] = {"pipeline_ms": ms(f"pipeline_fps_{b}"), **{
                f"{s}_ms": ms(f"stage_fps_{b}.{s}") for s in ("background", "classifier", "tracker")}}
    targets = {str(n): ms(f"tracker_hz.{n}" if f"tracker_hz.{n}" in spread else f"tracker_hz_more.{n}")
               for n in cfg.tracker_targets}
    return {"beams": beams, "targets": targets,
            "rates_hz": {str(b): GEOMETRIES[b][2] for b in GEOMETRIES}}


def run_suite(cfg: BenchConfig, log: Callable[[str], None]) -> dict[str, Any]:
    from services.sim.scenario import load_scenario

    machine = machine_info()
    log(f"simulating: {cfg.scenario} and the {', '.join(map(str, GEOMETRIES))}-beam geometries "
        f"(load {machine['load_avg_start']})")
    main_sc = load_scenario(cfg.scenario)
    main = simulate(main_sc, cfg.pipeline_frames)
    main_beams = round(main_sc.scanner.fov_deg / main_sc.scanner.resolution_deg) + 1
    wide_needed = round((cfg.latency_warmup_s + cfg.runs * cfg.wide_latency_s) * GEOMETRIES[WIDE][2]) + 5
    geometries = {}
    for b in GEOMETRIES:
        if b == main_beams:
            continue
        n = max(cfg.geometry_frames, wide_needed if (b == WIDE and cfg.distributed) else 0)
        geometries[b] = simulate(scenario_geometry(cfg.scenario, b), n)
    log(f"simulating: procedural suite seeds {', '.join(map(str, cfg.suite_seeds))} ({cfg.suite_frames} frames each)")
    inputs = Inputs(main, geometries, suite_scenes(cfg))
    flats, details, loads = [], [], [load_average()]
    for r in range(cfg.runs):
        log(f"in-process run {r + 1} of {cfg.runs} (load {loads[-1]})")
        flat, det = inprocess_run(cfg, inputs, log)
        flats.append(flat)
        details.append(det)
        loads.append(load_average())
    spread = {k: spread_of([f.get(k, math.nan) for f in flats]) for k in flats[0]}
    out: dict[str, Any] = {}
    for k, s in spread.items():
        set_path(out, k, s["median"])
    out["sim_fps"], out["sim_fps_wall"] = main.sim_fps, main.sim_fps_wall
    out["sim_fps_by_beams"] = {str(b): s.sim_fps for b, s in geometries.items()}
    det = merge_details(details)
    out["frames"], out["beams"] = det.pop("frames"), det.pop("beams")
    out["peer_details"] = det
    load_inprocess = load_average()

    if cfg.distributed:
        distributed_part(cfg, out, spread, main, geometries.get(WIDE), log)
    out["growth"] = growth(spread, main_beams, cfg)
    out["spread"] = spread
    machine.update(load_avg_runs=loads, load_avg_inprocess_end=load_inprocess,
                   load_avg_distributed_end=load_average() if cfg.distributed else [])
    out["machine"] = machine
    out["runs"] = cfg.runs
    out["headline"] = "median of the runs (spread: min / median / max of each figure)"
    out["scenario"] = cfg.scenario
    out["params"] = cfg.params.as_dict()
    out["params_hash"] = cfg.params.hash
    out["quick"] = cfg.quick
    out["clock"] = ("in-process: per CPU-second of this process (process_time; tracker_hz: of its thread); "
                    "*_wall: per wall second; distributed: wall clock")
    out["goals"] = goal_report(out)
    if cfg.figure is not None:
        from services.eval.bench_figure import growth_figure

        growth_figure(out, cfg.figure)
        out["figure"] = str(cfg.figure)
    return out


def distributed_part(cfg: BenchConfig, out: dict[str, Any], spread: dict[str, Any], main: Simulated,
                     wide: Simulated | None, log: Callable[[str], None]) -> None:
    """The distributed figures into ``out`` (keys of DESIGN §7 and extras); a failure is recorded in
    ``distributed_error`` and leaves the figures NaN."""
    out["latency_ms"] = {"p50": math.nan, "p99": math.nan}
    out["cpu_share"] = math.nan
    frames, _, _ = decode(main)
    errors = []

    def attempt(what: str, fn: Callable[[], DistributedRun]) -> DistributedRun | None:
        log(f"distributed: {what}")
        try:
            return fn()
        except (OSError, RuntimeError, TimeoutError) as exc:  # the other figures still count
            log(f"distributed run failed ({what}): {exc}")
            errors.append(f"{what}: {str(exc)[-2000:]}")
            return None

    rate = main.rate_hz
    lat = attempt("the paper scans", lambda: run_distributed(
        frames.scans, frames.odoms, rate_hz=rate, windows=cfg.runs, window_s=cfg.latency_s,
        warmup_s=cfg.latency_warmup_s, params=cfg.params, log=log))
    rss_run = lat
    if lat is not None:
        figs = window_figures(lat, "latency_ms", spread)
        out["cpu_share"] = figs.pop("cpu_share")
        spread["cpu_share"] = spread.pop("latency_ms.cpu_share")
        out["cpu_share_by_service"] = figs.pop("cpu_share_by_service")
        out["latency_hops_ms"] = figs.pop("hops_ms")
        out["service_internals"] = figs.pop("service_internals")
        out["service_handler_ms"] = {n: {"mean": v["handler_mean_ms"], "p99": v["handler_p99_ms"]}
                                     for n, v in out["service_internals"].items()}
        for k in ("busy_core", "load_avg_end", "beams", "rate_hz"):
            figs.pop(k)
        out["latency_ms"] = figs
    if cfg.busy_core:
        busy = attempt(f"the paper scans with another process busy ({cfg.busy_core})", lambda: run_distributed(
            frames.scans, frames.odoms, rate_hz=rate, windows=cfg.runs, window_s=cfg.latency_s,
            warmup_s=cfg.latency_warmup_s, params=cfg.params, log=log, busy=cfg.busy_core))
        if busy is not None:
            out["latency_ms_busy_core"] = window_figures(busy, "latency_ms_busy_core", spread)
    if wide is not None:
        w_frames, _, _ = decode(wide)
        w_rate = GEOMETRIES[WIDE][2]
        wr = attempt(f"{WIDE} beams at {w_rate:g} Hz", lambda: run_distributed(
            w_frames.scans, w_frames.odoms, rate_hz=w_rate, windows=cfg.runs, window_s=cfg.wide_latency_s,
            warmup_s=cfg.latency_warmup_s, params=geometry_params(cfg.params, WIDE), log=log))
        if wr is not None:
            figs = window_figures(wr, f"distributed_{WIDE}", spread)
            period_ms = 1e3 / w_rate
            # real time: every scan answered, and the p99 latency within one scan period (no backlog grows)
            figs["real_time"] = bool(figs["received"] == figs["frames"] and figs["p99"] <= period_ms)
            figs["period_ms"] = period_ms
            out[f"distributed_{WIDE}"] = figs
    if cfg.soak_s > 0:
        from services.sim.scenario import load_scenario

        sc = load_scenario(cfg.scenario)
        long_sc = replace(sc, duration_s=cfg.soak_s + cfg.latency_warmup_s + 10.0)
        log(f"simulating {long_sc.duration_s:g} s of {cfg.scenario} for the long run")
        s_frames, _, _ = decode(simulate(long_sc, None))
        soak = attempt(f"long run, {cfg.soak_s:g} s", lambda: run_distributed(
            s_frames.scans, s_frames.odoms, rate_hz=rate, windows=1, window_s=cfg.soak_s,
            warmup_s=cfg.latency_warmup_s, params=cfg.params, log=log, rss_every_s=10.0))
        if soak is not None:
            figs = window_figures(soak, "soak", {})
            samples = soak.rss_samples
            figs["rss_mb_start"] = samples[0][1] if samples else {}
            figs["rss_mb_end"] = soak.rss_mb
            figs["rss_mb_max"] = {n: max(s[1][n] for s in samples) for n in soak.rss_mb} if samples else {}
            figs["rss_samples"] = [{"t_s": t, **v} for t, v in samples]
            figs["seconds"] = cfg.soak_s
            out["soak"] = figs
            rss_run = soak
    if rss_run is not None:
        out["rss_mb"] = rss_run.rss_mb
        out["rss_after_s"] = rss_run.rss_after_s
        out["rss_mb_max"] = max(rss_run.rss_mb.values(), default=math.nan)
    if errors:
        out["distributed_error"] = "\n".join(errors)


def goal_report(out: dict[str, Any]) -> dict[str, Any]:
    """Each goal of issue 21: the figure, the goal, met or not, and by how much it is missed."""
    rep: dict[str, Any] = {}
    for path, op, goal in GOALS:
        v = lookup(out, path)
        if not isinstance(v, int | float) or not math.isfinite(v):
            rep[path] = {"value": None, "goal": f"{op} {goal:g}", "met": None}
            continue
        if op == "==":
            rep[path] = {"value": v, "goal": "true", "met": bool(v == goal), "missed_by_factor": None}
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
        if isinstance(v, bool):
            return "yes" if v else "no"
        if not isinstance(v, int | float) or not math.isfinite(v):
            return "—"
        return f"{v:,.3f}{unit}" if abs(v) < 1 else f"{v:,.1f}{unit}"

    goals, spread = out["goals"], out["spread"]

    def status(path: str) -> str:
        g = goals.get(path)
        if not g or g["met"] is None:
            return ""
        if g["met"]:
            return f"[green]{g['goal']} ok[/]"
        by = f" ×{g['missed_by_factor']:.2f}" if g.get("missed_by_factor") else ""
        return f"[red]{g['goal']} missed{by}[/]"

    def rng(path: str) -> str:
        s = spread.get(path)
        if not s or not s["runs"]:
            return ""
        return f"{fmt(s['min'])} – {fmt(s['max'])}"

    m = out["machine"]
    t = Table(title=f"artrack bench — {out['scenario']} scenario, {out['frames']} frames, {out['beams']} beams, "
                    f"median of {out['runs']} runs" + (" (quick: figures not meaningful)" if out["quick"] else ""))
    for col, just in (("measure", "left"), ("median", "right"), ("min – max", "right"), ("wall clock", "right"),
                      ("goal", "left")):
        t.add_column(col, justify=just)  # type: ignore[arg-type]

    def row(label: str, path: str, unit: str = "", wall: str | None = None) -> None:
        t.add_row(label, fmt(lookup(out, path), unit), rng(path), fmt(lookup(out, wall), unit) if wall else "",
                  status(path))

    row("pipeline, in process", "pipeline_fps", " fps", "pipeline_fps_wall")
    row("  ... without encoding between stages", "pipeline_fps_no_wire", " fps", "pipeline_fps_no_wire_wall")
    row("  ... background without ICP (--no-icp)", "pipeline_fps_no_icp", " fps", "pipeline_fps_no_icp_wall")
    for s in ("decode", "background", "classifier", "tracker"):
        row(f"  stage {s}", f"stage_fps.{s}", " fps", f"stage_fps_wall.{s}")
    row("  background without ICP", "background_fps_no_icp", " fps", "background_fps_no_icp_wall")
    row("  ICP registration, median (ms)", "background_icp_median_ms")
    for b in sorted(GEOMETRIES):
        if f"pipeline_fps_{b}" in out:
            row(f"pipeline, {b} beams ({GEOMETRIES[b][2]:g} Hz scans)", f"pipeline_fps_{b}", " fps",
                f"pipeline_fps_{b}_wall")
            t.add_row("  stage background / classifier / tracker",
                      " / ".join(fmt(lookup(out, f"stage_fps_{b}.{s}")) for s in ("background", "classifier",
                                                                                  "tracker")), "", "", "")
    if "pipeline_fps_suite" in out:
        row(f"pipeline, procedural suite (median of {len(out['pipeline_fps_suite']['by_seed'])} scenes)",
            "pipeline_fps_suite.median", " fps")
    t.add_row("simulator", fmt(out["sim_fps"], " fps"), "", fmt(out["sim_fps_wall"], " fps"), "")
    row("decode alone (541 readings), telegrams/s", "decode_telegrams_per_s")
    for key, label in (("latency_ms", "distributed"), ("latency_ms_busy_core", "distributed, a core busy")):
        if key in out and "frames" in out[key]:
            lat = out[key]
            t.add_row(f"{label}: latency p50", "", rng(f"{key}.p50"), fmt(lat["p50"], " ms"), "")
            t.add_row(f"{label}: latency p99 (max)", "", rng(f"{key}.p99"),
                      f"{fmt(lat['p99'], ' ms')} ({fmt(lat['max'])})", status(f"{key}.p99"))
    row("CPU share of the services (of one core)", "cpu_share")
    internals = out.get("service_internals") or {}
    for n, v in internals.items():
        t.add_row(f"  {n}: handler p99 / queue wait p99 / gc max", "",
                  "", f"{fmt(v['handler_p99_ms'])} / {fmt(v['queue_wait_p99_ms'])} / {fmt(v['gc_pause_max_ms'])} ms",
                  "")
    for h, v in (out.get("latency_hops_ms") or {}).items():
        t.add_row(f"  hop {h}, p50 / p99", "", "", f"{fmt(v['p50'])} / {fmt(v['p99'])} ms", "")
    wide = out.get(f"distributed_{WIDE}")
    if wide:
        t.add_row(f"distributed, {WIDE} beams at {wide['rate_hz']:g} Hz: p50 / p99, answered",
                  fmt(wide["real_time"]), rng(f"distributed_{WIDE}.p99"),
                  f"{fmt(wide['p50'])} / {fmt(wide['p99'])} ms, {wide['received']}/{wide['frames']}",
                  status(f"distributed_{WIDE}.real_time"))
    if "rss_mb" in out:
        t.add_row(f"resident memory after {out['rss_after_s']:.0f} s (MB)",
                  " / ".join(f"{n} {v:.0f}" for n, v in out["rss_mb"].items()), "", "", status("rss_mb_max"))
    for n in ("1", "10", "50", "200"):
        if n in out["tracker_hz"]:
            row(f"tracker, {n} targets in clutter", f"tracker_hz.{n}", " upd/s")
    for k, label in (("stonesoup_jpda", "Stone Soup JPDA ÷ artrack, 10 targets"),
                     ("stonesoup_jpda_ehm_10", "Stone Soup JPDAwithEHM ÷ artrack, 10 targets"),
                     ("stonesoup_jpda_ehm_50", "Stone Soup JPDAwithEHM ÷ artrack, 50 targets"),
                     ("filterpy_imm", "filterpy IMM ÷ artrack"), ("artlib_fuzzyart", "artlib FuzzyART ÷ artrack"),
                     ("filterpy_imm_10_targets", "  filterpy IMM ÷ artrack, 10 targets (batched)")):
        row(label, f"peers.{k}", "×")
    console = Console(width=140)
    console.print(t)
    console.print(f"{m['cpu']}, {m['cores']} cores, Python {m['python']}, numpy {m['numpy']}, commit {m['commit']};"
                  f" load average {m['load_avg_start']} at start, by run {m['load_avg_runs']}, "
                  f"{m['load_avg_distributed_end'] or m['load_avg_inprocess_end']} at end. In-process values: per "
                  "CPU-second of the bench process." + (f" Figure: {out['figure']}" if out.get("figure") else ""),
                  highlight=False)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object (DESIGN §7) as the last line")
    p.add_argument("--quick", action="store_true", help="short runs (for tests: the figures mean little)")
    p.add_argument("--scenario", default=SCENARIO, help="scenario for the pipeline figures (default: paper)")
    p.add_argument("--frames", type=int, default=None, metavar="N",
                   help="pipeline frames (default: the whole scenario; --quick: 80)")
    p.add_argument("--runs", type=int, default=None, metavar="N",
                   help="runs of every figure (default 3): the median is reported, with min / max")
    p.add_argument("--latency-s", type=float, default=None, metavar="S",
                   help="seconds of each distributed latency window at 12.5 Hz (default 30; --quick: 1)")
    p.add_argument("--no-distributed", action="store_true", help="skip the distributed part")
    p.add_argument("--busy-core", nargs="?", const="pinned", choices=("pinned", "free"), default=None,
                   help="also measure the distributed latency with another process busy on one core "
                        "(pinned to the last CPU, the default, or left to the scheduler: free)")
    p.add_argument("--soak-s", type=float, default=None, metavar="S",
                   help="a long distributed run of S seconds for each service's resident memory")
    p.add_argument("--long", action="store_true", help="the long run of 10 minutes (--soak-s 600)")
    p.add_argument("--figure", type=Path, default=None, metavar="PNG",
                   help="write the growth figure (time per frame against beams and targets) to PNG")
    p.add_argument("--seed", type=int, default=0)
    add_params_arguments(p)


def config_from_args(args: argparse.Namespace) -> BenchConfig:
    cfg = BenchConfig.quick_config() if args.quick else BenchConfig()
    cfg = replace(cfg, scenario=args.scenario, seed=args.seed, distributed=not args.no_distributed,
                  params=params_from_args(args), busy_core=args.busy_core, figure=args.figure)
    if args.frames is not None:
        cfg = replace(cfg, pipeline_frames=args.frames)
    if args.runs is not None:
        if args.runs < 1:
            raise SystemExit("artrack bench: --runs must be at least 1")
        cfg = replace(cfg, runs=args.runs)
    if args.latency_s is not None:
        cfg = replace(cfg, latency_s=args.latency_s)
    soak = 600.0 if args.long else args.soak_s
    if soak is not None:
        cfg = replace(cfg, soak_s=float(soak))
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
