"""The pure stages chained in one process, frame by frame, in the order of docs/architecture.md
("The stage interface"); the distributed services call the same methods in the same order."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from common import schema
from common.config import Params
from services.eval.scoring import RunLog
from services.eval.sources import SourceFrame

M = TypeVar("M", bound=schema.Message)


@dataclass
class StepOutput:
    moving: schema.Moving
    clusters: schema.Clusters
    tracks: schema.Tracks
    verified: schema.Verified


class Chain:
    """Background attenuation → clustering, features, Fuzzy ART → JPDA-IMM tracker, with the tracker's
    verified clusters fed back to the classifier (learning) and the background (occluded bins)."""

    def __init__(self, robot: str, params: Params | None = None, *, through_wire: bool = True) -> None:
        self.through_wire = through_wire
        from services.background.pipeline import BackgroundStage
        from services.classifier.pipeline import ClassifierStage
        from services.tracker.pipeline import TrackerStage

        self.params = params or Params()
        self.background = BackgroundStage(self.params)
        self.classifier = ClassifierStage(self.params, robot=robot)
        self.tracker = TrackerStage(self.params)

    def step(self, scan: schema.Scan, odoms: Sequence[schema.Odom] = ()) -> StepOutput | None:
        """One scan, after the odometry messages that arrived before it (``odoms``, in order; only when
        odometry comes separately: sim, robot base). None for a duplicated or late scan, which every stage
        drops by its sequence number (common/scan_order.py)."""
        w = self.wire
        for odom in odoms:
            self.background.on_odom(w(odom))
        moving = self.background.on_scan(w(scan))
        if moving is None:
            return None
        moving = w(moving)
        clusters = self.classifier.on_moving(moving)
        if clusters is None:
            return None
        clusters = w(clusters)
        out = self.tracker.on_clusters(clusters)
        if out is None:
            return None
        tracks, verified = w(out[0]), w(out[1])
        self.classifier.on_verified(verified)  # learning happens on verified clusters only
        self.background.on_verified(verified)  # occluded bins keep their weights on scan k+1
        return StepOutput(moving, clusters, tracks, verified)

    def wire(self, msg: M) -> M:
        """Each message as the next process would receive it: encoded and decoded (dtypes, copies), so
        that the chain sees exactly what the distributed services see. Off: the objects as they are."""
        return schema.decode(schema.encode(msg), type(msg)) if self.through_wire else msg


def run_chain(frames: Iterable[SourceFrame], robot: str, log: RunLog, params: Params | None = None,
              progress: Callable[[int], None] | None = None) -> RunLog:
    """Run every frame through a fresh :class:`Chain` (with the parameter tree ``params``) and log it."""
    chain = Chain(robot, params)
    busy = 0.0
    for f in frames:
        t0 = time.perf_counter()
        out = chain.step(f.scan, f.odom)
        busy += time.perf_counter() - t0
        if out is None:  # a duplicated or late scan of the source, dropped
            continue
        log.add(f.frame, f.stamp, tracks=out.tracks, moving=out.moving, clusters=out.clusters,
                verified=out.verified, targets=f.targets, true_pose=f.true_pose, beam_hit=f.beam_hit)
        if progress is not None:
            progress(1)
    log.processing_s = busy
    take_final_model(chain, log)
    return log


def take_final_model(chain: Chain, log: RunLog) -> None:
    """The classifier's final model (votes, number of categories; Fig. 4) and its per-track category
    histograms (Fig. 3) replace what the log gathered from the messages."""
    model = chain.classifier.model()
    log.votes = np.asarray(model.votes, dtype=float)
    log.categories = int(np.asarray(model.weights).shape[0])
    log.histograms = chain.classifier.track_histograms()


def log_recorded(frames: Iterable[SourceFrame], log: RunLog) -> RunLog:
    """Log the pipeline output recorded with each frame, as it is (``--score-recorded``)."""
    for f in frames:
        tr = f.recorded.get("tracker/tracks")
        if not isinstance(tr, schema.Tracks):
            continue
        log.add(f.frame, f.stamp, tracks=tr, moving=f.recorded.get("background/moving"),
                clusters=f.recorded.get("classifier/clusters"), verified=f.recorded.get("tracker/verified"),
                targets=f.targets, true_pose=f.true_pose, beam_hit=f.beam_hit)
    return log
