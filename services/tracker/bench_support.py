"""Reusable timing of the tracker for `artrack bench` (DESIGN §7): updates/s against the number of targets
in clutter, and the ratio against Stone Soup's JPDA trackers (brute-force ``JPDA`` and ``JPDAwithEHM``;
Kalman filter, CV model) on the same detections. Pure apart from the clock (CPU time of the calling thread,
so other load on the machine does not count); no assertions.

Scene: ``n_targets`` targets at 0.5–1.5 m/s in a square of 16 m² per target (so tracks meet and groups
form), bouncing off its border and turning now and then; each detected with P_D = 0.9 with 0.05 m noise;
Poisson clutter of density 0.02 per m² (≈ 0.3 false clusters per target and scan); 12.5 Hz.
"""

from __future__ import annotations

import datetime
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common import schema
from common.config import Params

F64 = NDArray[np.float64]

RATE_HZ = 12.5
AREA_PER_TARGET_M2 = 16.0
CLUTTER_DENSITY = 0.02
P_DETECT = 0.9
SIGMA_Z = 0.05


def _clock() -> float:
    """CPU seconds of this thread: what the work costs, whatever else the machine runs."""
    return time.thread_time()


@dataclass
class Scene:
    """Detections of every frame: stamps (F,), per frame an (m, 2) array, and the true positions."""

    stamps: F64
    detections: list[F64]
    truth: list[F64]
    side: float


def make_scene(n_targets: int, frames: int, seed: int) -> Scene:
    rng = np.random.default_rng(seed)
    side = float(np.sqrt(AREA_PER_TARGET_M2 * max(n_targets, 1)))
    dt = 1.0 / RATE_HZ
    pos = rng.uniform(0.0, side, (n_targets, 2))
    heading = rng.uniform(-np.pi, np.pi, n_targets)
    speed = rng.uniform(0.5, 1.5, n_targets)
    turn = np.zeros(n_targets)
    dets, truth = [], []
    for _ in range(frames):
        change = rng.random(n_targets) < 0.02
        turn = np.where(change, rng.choice([-0.6, 0.0, 0.0, 0.6], n_targets), turn)
        heading = heading + turn * dt
        pos = pos + dt * speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)
        for axis in (0, 1):  # bounce off the border
            out = (pos[:, axis] < 0.0) | (pos[:, axis] > side)
            pos[:, axis] = np.clip(pos[:, axis], 0.0, side)
            heading = np.where(out, np.pi - heading if axis == 0 else -heading, heading)
        seen = rng.random(n_targets) < P_DETECT
        z = pos[seen] + rng.normal(0.0, SIGMA_Z, (int(seen.sum()), 2))
        n_clutter = rng.poisson(CLUTTER_DENSITY * side * side)
        clutter = rng.uniform(0.0, side, (n_clutter, 2))
        frame = np.concatenate([z, clutter])
        dets.append(frame[rng.permutation(frame.shape[0])])
        truth.append(pos.copy())
    return Scene(np.arange(frames, dtype=np.float64) * dt, dets, truth, side)


def clusters_messages(scene: Scene) -> list[schema.Clusters]:
    """The scene as Clusters messages (centres of gravity only; no categories, immature votes)."""
    out = []
    for k, z in enumerate(scene.detections):
        q = z.shape[0]
        out.append(schema.Clusters(
            robot="bench", seq=k, stamp=float(scene.stamps[k]), scan_seq=k, pose=np.zeros(3), points=z.copy(),
            offsets=np.arange(q + 1, dtype=np.int32), cog=z, features=np.zeros((q, 14)),
            category=np.full(q, -1, np.int32), dominant=np.zeros(q, bool),
            beam_span=np.zeros((q, 2), np.int32), votes=np.zeros(0)))
    return out


def tracker_params() -> Params:
    """The parameter tree with the tracker matched to the bench scene (its clutter density, P_D and noise)."""
    return Params().with_overrides({"tracker.imm.sigma_z": SIGMA_Z, "tracker.jpda.p_detect": P_DETECT,
                                    "tracker.jpda.clutter_density": CLUTTER_DENSITY})


def run_artrack(msgs: list[schema.Clusters]) -> tuple[float, int]:
    """Seconds spent in ``on_clusters`` over all messages, and confirmed tracks at the end."""
    from services.tracker.pipeline import TrackerStage

    stage = TrackerStage(tracker_params())
    t0 = _clock()
    confirmed = 0
    for m in msgs:
        out = stage.on_clusters(m)
        if out is not None:  # the bench's frames are in order: none is dropped
            confirmed = int(out[0].confirmed.sum())
    elapsed = _clock() - t0
    return elapsed, confirmed


def tracker_updates_per_s(n_targets: int, frames: int = 300, seed: int = 0, repeats: int = 3) -> float:
    """Frames per second of ``TrackerStage.on_clusters`` with ``n_targets`` targets in clutter (best of
    ``repeats`` runs over the same ``frames`` frames, each from a fresh tracker)."""
    msgs = clusters_messages(make_scene(n_targets, frames, seed))
    best = min(run_artrack(msgs)[0] for _ in range(max(repeats, 1)))
    return frames / best


def run_stonesoup(scene: Scene, frames: int, associator: str = "jpda") -> float:
    """Seconds per frame of Stone Soup's JPDA tracking loop (Kalman, CV): tracks started at the true
    positions of frame 0, then each frame associate (``JPDA`` brute force or ``JPDAwithEHM``) and update
    each track with the Gaussian-mixture reduction of its hypotheses, as in Stone Soup's JPDA tutorial.
    (No initiation or deletion: less work than artrack's frame, so the ratio is conservative.)"""
    from stonesoup.dataassociator.probability import JPDA, JPDAwithEHM
    from stonesoup.hypothesiser.probability import PDAHypothesiser
    from stonesoup.models.measurement.linear import LinearGaussian
    from stonesoup.models.transition.linear import CombinedLinearGaussianTransitionModel, ConstantVelocity
    from stonesoup.predictor.kalman import KalmanPredictor
    from stonesoup.types.detection import Clutter, Detection
    from stonesoup.types.hypothesis import SingleHypothesis
    from stonesoup.types.state import GaussianState
    from stonesoup.types.track import Track
    from stonesoup.types.update import GaussianStateUpdate
    from stonesoup.updater.kalman import KalmanUpdater

    t_origin = datetime.datetime(2026, 1, 1)
    transition = CombinedLinearGaussianTransitionModel([ConstantVelocity(0.25), ConstantVelocity(0.25)])
    measurement = LinearGaussian(ndim_state=4, mapping=(0, 2), noise_covar=SIGMA_Z**2 * np.eye(2))
    predictor, updater = KalmanPredictor(transition), KalmanUpdater(measurement)
    hyp = PDAHypothesiser(predictor=predictor, updater=updater, clutter_spatial_density=CLUTTER_DENSITY,
                          prob_detect=P_DETECT, prob_gate=0.99)
    data_associator = (JPDAwithEHM if associator == "ehm" else JPDA)(hypothesiser=hyp)
    tracks = set()
    for p in scene.truth[0]:
        tracks.add(Track([GaussianState(np.array([[p[0]], [0.0], [p[1]], [0.0]]),
                                        np.diag([SIGMA_Z**2, 1.0, SIGMA_Z**2, 1.0]), timestamp=t_origin)]))
    _ = Clutter  # detections are not labelled: the tracker cannot tell clutter from targets
    t_total = 0.0
    for k in range(1, frames):
        when = t_origin + datetime.timedelta(seconds=float(scene.stamps[k]))
        dets = {Detection(z.reshape(2, 1), timestamp=when, measurement_model=measurement)
                for z in scene.detections[k]}
        t0 = _clock()
        hypotheses = data_associator.associate(tracks, dets, when)
        for track in tracks:
            track_hyps = hypotheses[track]
            posterior_states, weights = [], []
            for h in track_hyps:
                weights.append(float(h.probability))
                posterior_states.append(h.prediction if not h else updater.update(h))
            w = np.asarray(weights)
            means = np.hstack([s.state_vector for s in posterior_states])
            mean = means @ w[:, None] / w.sum()
            covar = sum(wi * (s.covar + (s.state_vector - mean) @ (s.state_vector - mean).T)
                        for wi, s in zip(w / w.sum(), posterior_states, strict=True))
            track.append(GaussianStateUpdate(mean, covar, SingleHypothesis(track_hyps[0].prediction, None),
                                             timestamp=when))
        t_total += _clock() - t0
    return t_total / max(frames - 1, 1)


def stonesoup_ratio(n_targets: int = 10, frames: int = 60, seed: int = 0, associator: str = "jpda") -> float:
    """Stone Soup seconds per frame ÷ artrack seconds per frame on the same detections (higher is better)."""
    return stonesoup_ratios(n_targets, frames, seed, (associator,), repeats=3)[associator]


def stonesoup_ratios(n_targets: int, frames: int, seed: int = 0, associators: tuple[str, ...] = ("jpda", "ehm"),
                     repeats: int = 1) -> dict[str, float]:
    """:func:`stonesoup_ratio` for several Stone Soup associators (``"jpda"``: brute-force ``JPDA``,
    ``"ehm"``: ``JPDAwithEHM``) on one scene, artrack timed once (best of ``repeats``) for all of them."""
    scene = make_scene(n_targets, frames, seed)
    msgs = clusters_messages(scene)
    ours = min(run_artrack(msgs)[0] for _ in range(max(repeats, 1))) / frames
    return {a: run_stonesoup(scene, frames, a) / ours for a in associators}


def main() -> None:
    """``python -m services.tracker.bench_support``: the figures of issue 7 as one JSON object."""
    import json

    out: dict[str, object] = {"tracker_hz": {str(n): round(tracker_updates_per_s(n, 300, 0), 1)
                                             for n in (1, 10, 50, 200)}}
    r10 = stonesoup_ratios(10, 40, 0, ("jpda", "ehm"), repeats=3)
    out["stonesoup_jpda_ratio_10"] = round(r10["jpda"], 1)
    out["stonesoup_ehm_ratio_10"] = round(r10["ehm"], 1)
    out["stonesoup_ehm_ratio_50"] = round(stonesoup_ratios(50, 20, 0, ("ehm",), repeats=3)["ehm"], 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
