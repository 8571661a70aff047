"""`artrack eval --distributed`: the same input through the real processes on loopback.

A router on a free port; the pipeline services (``artrack background``, ``artrack classifier --state-dir
TMP``, ``artrack tracker``); then the source: for a scenario ``artrack sim SCENARIO --lockstep --pty-link
TMP/pty`` with ``artrack driver --serial TMP/pty --clock scan`` reading it like a serial port (an S300
scenario; for other scanner models the sim publishes the scans itself: no pty, no driver), for a recording
``artrack driver --recording FILE --speed fast --lockstep``, for an augmented scenario the same with the
augmented scans written as an npz recording (the bytes the in-process run read back). This process
subscribes to moving, clusters, tracks, verified, truth and model, pairs them by the stamp of their scan
(every stage stamps its output with the stamp of the scan it came from) and logs them for the same scoring
as the in-process run. Every process gets the same parameter tree (``--params TMP/params.toml``, the
effective tree of the in-process run), so both runs give the same tracks under any parameters.
"""

from __future__ import annotations

import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from common import keys, schema
from common.config import Params
from common.launch import Launcher
from services.eval.scoring import RunLog
from services.eval.sources import Source, targets_from_truth

PIPELINE = ("background", "classifier", "tracker")
TOPICS: dict[tuple[str, str], type[schema.Message]] = {
    keys.MOVING: schema.Moving, keys.CLUSTERS: schema.Clusters, keys.TRACKS: schema.Tracks,
    keys.VERIFIED: schema.Verified, keys.TRUTH: schema.Truth, keys.MODEL: schema.Model,
}


class Collector:
    """Every pipeline message of one robot, by topic and stamp."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.by_topic: dict[tuple[str, str], dict[float, schema.Message]] = {t: {} for t in TOPICS}
        self.model: schema.Model | None = None
        self.invalid = 0
        self.last_tracks = time.monotonic()
        self.processing_s = 0.0

    def handler(self, topic: tuple[str, str]) -> Callable[[Any], None]:
        cls = TOPICS[topic]

        def on_sample(sample: Any) -> None:
            try:
                msg = schema.decode(sample.payload.to_bytes(), cls)
            except schema.SchemaError:
                self.invalid += 1
                return
            with self.lock:
                if isinstance(msg, schema.Model):
                    if self.model is None or msg.version >= self.model.version:
                        self.model = msg
                    return
                self.by_topic[topic][float(msg.stamp)] = msg
                if topic == keys.TRACKS:
                    self.last_tracks = time.monotonic()

        return on_sample

    def count(self, topic: tuple[str, str]) -> int:
        with self.lock:
            return len(self.by_topic[topic])


def run_distributed(src: Source, source: str, robot: str, log: RunLog, params: Params,
                    progress: Callable[[int], None] | None = None, timeout: float | None = None,
                    fleet: str = keys.DEFAULT_FLEET) -> RunLog:
    """Run ``src`` through the real processes and log what they publish."""
    collector = collect(src, source, robot, params, progress, timeout, fleet)
    log.processing_s = collector.processing_s
    _log_collected(src, collector, log)
    return log


def collect(src: Source, source: str, robot: str, params: Params, progress: Callable[[int], None] | None = None,
            timeout: float | None = None, fleet: str = keys.DEFAULT_FLEET) -> Collector:
    """Run ``src`` through the real processes, each with the parameter tree ``params``; every message they
    published, by topic and stamp."""
    from common.zconfig import ZenohSettings, open_session

    stall_s = timeout or 30.0
    tmp = Path(tempfile.mkdtemp(prefix="artrack-eval-"))
    procs = Launcher(tmp, env={"ARTRACK_ROBOT": robot, "ARTRACK_FLEET": fleet}, params=params)
    collector = Collector()
    session = None
    subs: list[Any] = []
    try:
        endpoint = procs.start_router()
        session = open_session(ZenohSettings(mode="client", connect=[endpoint]))
        subs = [session.declare_subscriber(keys.key(fleet, robot, *t), collector.handler(t)) for t in TOPICS]
        common = ["--robot", robot, "--fleet", fleet, "--connect", endpoint]
        procs.start("background", "background", *common)
        procs.start("classifier", "classifier", *common, "--state-dir", str(tmp / "classifier"))
        procs.start("tracker", "tracker", *common, "--state-dir", str(tmp / "tracker"))  # ids from 1, as in process
        procs.wait_alive(session, fleet, robot, PIPELINE)
        if src.kind == "scenario":
            pty = tmp / "pty"
            # lockstep: frame k+1 only after the Tracks of frame k; --speed: no real-time pacing on top
            sim_args = ["--lockstep", "--speed", "1000", "--pty-link", str(pty)]
            if src.n_frames < round(src.scenario.duration_s * src.rate_hz):
                sim_args += ["--duration", repr(src.n_frames / src.rate_hz)]
            procs.start("sim", "sim", source, *common, *sim_args)
            if src.scenario.scanner.has_telegram:  # else the sim publishes the scans itself
                procs.wait_path(pty)
                procs.start("driver", "driver", *common, "--serial", str(pty), "--clock", "scan")
        elif src.kind in ("recording", "augment"):
            recording = source
            if src.kind == "augment":  # the augmented scans, as the in-process run read them (sources.py)
                recording = str(tmp / "augmented.npz")
                Path(recording).write_bytes(src.extra["augmented_npz"])
            procs.start("driver", "driver", *common, "--recording", recording, "--speed", "fast", "--lockstep")
        else:
            raise ValueError("--distributed runs scenarios (augmented ones too) and recordings (.toml, .npz, "
                             "CARMEN), not own recordings; replay those with `artrack replay`")
        expected = src.n_frames
        done = 0
        collector.last_tracks = time.monotonic()
        t_start = time.monotonic()
        while done < expected:
            time.sleep(0.05)
            procs.check()
            n = collector.count(keys.TRACKS)
            if progress is not None and n > done:
                progress(n - done)
            done = n
            if time.monotonic() - collector.last_tracks > stall_s:
                raise TimeoutError(f"--distributed: {done}/{expected} frames of tracks after "
                                   f"{stall_s:.0f} s without progress; logs in {tmp}")
        collector.processing_s = time.monotonic() - t_start
        time.sleep(0.2)  # the last verified messages
        # The classifier publishes its model at most at 2 Hz, and saves it at shutdown: its file holds the
        # final model (after the last learning and forgetting), as the in-process run takes it.
        procs.stop("classifier")
        model_file = tmp / "classifier" / robot / "model.msgpack"
        if model_file.is_file():
            from services.classifier.model import decode_model_file

            try:
                collector.model = decode_model_file(model_file.read_bytes(), robot)[0]
            except ValueError:  # schema.SchemaError is one
                pass
    finally:
        for s in subs:
            try:
                s.undeclare()
            except Exception:
                pass
        procs.stop_all()
        if session is not None:
            session.close()
    shutil.rmtree(tmp, ignore_errors=True)  # kept (logs of every child) only when the run failed
    return collector


def _log_collected(src: Source, c: Collector, log: RunLog) -> None:
    by = c.by_topic
    for f in src.frames:
        tracks = by[keys.TRACKS].get(f.stamp)
        if tracks is None:
            continue
        truth = by[keys.TRUTH].get(f.stamp)
        targets, true_pose, beam_hit = f.targets, f.true_pose, f.beam_hit
        if isinstance(truth, schema.Truth):  # scored against what the simulator published
            targets = targets_from_truth(f.frame, truth)
            true_pose = np.asarray(truth.observer, float)
            beam_hit = np.asarray(truth.beam_hit, np.int32)
        log.add(f.frame, f.stamp, tracks=tracks, moving=by[keys.MOVING].get(f.stamp),
                clusters=by[keys.CLUSTERS].get(f.stamp), verified=by[keys.VERIFIED].get(f.stamp),
                targets=targets, true_pose=true_pose, beam_hit=beam_hit)
    if c.model is not None:  # the classifier's final model, as the in-process run takes it
        log.votes = np.asarray(c.model.votes, dtype=float)
        log.categories = int(np.asarray(c.model.weights).shape[0])
