"""What `artrack eval` can run on, each read into the same per-frame form (:class:`SourceFrame`).

- a scenario (``.toml`` or a bundled name such as ``paper``): the simulator's S300 telegram bytes are
  decoded and turned into scans exactly as the driver does (scan clock: ``stamp = scan_number / rate_hz``,
  the beams of the scenario's scanner); for the other scanner models the simulator's scan is the ``Scan``
  message (``Simulator.scan_message``, the same clock). Each scan is preceded by the odometry messages
  delivered before it (one of the same stamp by default; late or at another rate: 0, 1 or several);
  ground truth in the world frame;
- an augmented scenario (a scenario whose ``[world] recording`` is a real recording; kind ``"augment"``):
  the recording read by the driver's reader, its offline world (``services/sim/recording_world.py``), the
  targets ray-cast into its scans (``services/sim/augment.py``); each scan as the driver would publish the
  recording (its own stamps, beam geometry and odometry, the odometry first), with the truth in the world
  frame of the offline trajectory, ``true_pose`` the registered (or fixed) laser pose of the scan, so
  that the scoring transform ``true_pose ⊕ (est_pose⁻¹ ⊕ p)`` is exact; the recording's own people are
  targets of kind ``"unknown"``;
- a recording in the format of ``data/README.md`` (``.npz``) or a CARMEN log (``.clf``, ``.log``, gzipped
  or not), through the driver's reader; labels (``gt_*`` person tracks, ``legs_*`` leg centroids) in the
  laser frame of their scan; ``gt_unique_people`` as an extra; and the offline world of the scans (their
  registered trajectory and occupancy grid) for ``static_tracks_per_min``;
- an own recording (``.mcap``, written by ``artrack record``): channel topic = key expression, payload =
  the message bytes. The recorded scans and odometry are run again; recorded truth scores them. With
  ``recorded=True`` the recorded pipeline output is scored as it is.

Reading files is I/O, so this is glue, not a pure module; it holds no algorithm.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import keys, schema
from common.config import ScannerParams
from common.errors import InputError
from common.geometry import transform_points
from services.eval.scoring import FrameTargets, StaticWorld, chain_ids

F64 = NDArray[np.float64]

RECORDING_SUFFIXES = (".npz", ".clf", ".clf.gz", ".log", ".log.gz")


@dataclass
class SourceFrame:
    """One frame of a source: the scan (and separate odometry) to feed the pipeline, and what is known
    to be true about it."""

    frame: int
    stamp: float
    scan: schema.Scan
    #: the odometry messages delivered before this scan, in order (as the background receives them)
    odom: list[schema.Odom] = field(default_factory=list)
    truth: schema.Truth | None = None
    targets: FrameTargets | None = None  # labels in the frame of the ground truth
    true_pose: F64 | None = None  # true laser pose in the world (scenarios)
    beam_hit: NDArray[np.int32] | None = None
    #: Pipeline output recorded with the frame (own recordings scored as recorded).
    recorded: dict[str, schema.Message] = field(default_factory=dict)


@dataclass
class Source:
    kind: str  # "scenario" | "augment" | "recording" | "mcap"
    name: str
    path: Path
    rate_hz: float
    n_frames: int
    frames: list[SourceFrame]
    has_static_truth: bool = False  # beam_hit known: static false-moving rate
    labels: str = ""  # "world", "gt", "legs", "" (none)
    extra: dict[str, Any] = field(default_factory=dict)
    scenario: Any = None
    #: what the source says of its scanner, over the preset and under the user's parameters (a scenario's
    #: own [scanner]); see :func:`services.eval.run.evaluate`
    params_base: dict[str, Any] = field(default_factory=dict)
    #: the recording's occupied cells and the laser poses in their frame (static tracks), when known
    static_world: StaticWorld | None = None

    def frame_of_stamp(self) -> dict[float, int]:
        return {f.stamp: f.frame for f in self.frames}


def source_kind(source: str) -> str:
    s = source.lower()
    if s.endswith(".toml") or ("/" not in s and "." not in s):
        return "scenario"
    if s.endswith(RECORDING_SUFFIXES):
        return "recording"
    if s.endswith(".mcap"):
        return "mcap"
    raise InputError(f"{source}: unknown source type (want .toml, a bundled scenario name, "
                     f"{', '.join(RECORDING_SUFFIXES)} or .mcap)")


def open_source(source: str, *, robot: str, max_frames: int | None = None, recorded: bool = False,
                limits: Any = None) -> Source:
    """The frames of ``source``; files are read within ``limits`` (the parameter tree's; default its
    defaults) and a bad one raises an ``InputError`` (one line)."""
    kind = source_kind(source)
    if kind == "scenario":
        return scenario_source(source, robot=robot, max_frames=max_frames, limits=limits)
    if kind == "recording":
        return recording_source(source, robot=robot, max_frames=max_frames, limits=limits)
    return mcap_source(source, robot=robot, max_frames=max_frames, recorded=recorded, limits=limits)


# --------------------------------------------------------------------------- scenarios


def targets_from_truth(frame: int, truth: schema.Truth) -> FrameTargets:
    return FrameTargets(frame, float(truth.stamp), np.asarray(truth.ids, np.int64), list(truth.kinds),
                        np.asarray(truth.poses, float).reshape(-1, 3)[:, :2].copy())


def scenario_scanner(sc: Any) -> dict[str, Any]:
    """The ``scanner`` table of the parameter tree for a scenario's simulated scanner: an S300 (its
    telegrams span 270°, of which ``fov_deg`` is used), or another model whose scan is all it sees."""
    s = sc.scanner
    fov = s.fov_deg if s.has_telegram else s.span_deg
    return {"scanner": {"model": s.model, "rate_hz": s.rate_hz, "span_deg": s.span_deg, "fov_deg": fov,
                        "resolution_deg": s.resolution_deg, "max_range_m": s.max_range_m,
                        "range_sigma_m": s.range_sigma_m}}


def scenario_source(source: str, *, robot: str, max_frames: int | None = None, limits: Any = None) -> Source:
    from services.driver.beams import telegram_to_scan
    from services.driver.s300 import TelegramDecoder
    from services.sim.scenario import load_scenario
    from services.sim.simulator import Simulator, odom_messages, truth_message

    sc = load_scenario(source, limits)
    if sc.world.recording:
        return augment_source(sc, source, robot=robot, max_frames=max_frames, limits=limits)
    rate = float(sc.scanner.rate_hz)
    base = scenario_scanner(sc)
    cfg = ScannerParams(**base["scanner"])
    decoder = TelegramDecoder()
    frames: list[SourceFrame] = []
    seq = 0
    sim = Simulator(sc)
    for f in sim.frames():
        if max_frames is not None and len(frames) >= max_frames:
            break
        if sim.has_telegram:
            # the driver's scan clock: stamped by the scanner's own scan number
            scans = [telegram_to_scan(tel, cfg, robot=robot, seq=seq, stamp=tel.scan / rate)
                     for tel in decoder.feed(f.telegram)]
        else:
            scans = [sim.scan_message(f, robot, seq)]
        for scan in scans:
            truth = truth_message(f, robot, seq)
            frames.append(SourceFrame(
                frame=int(f.index), stamp=float(scan.stamp), scan=scan, odom=odom_messages(f, robot), truth=truth,
                targets=targets_from_truth(int(f.index), truth),
                true_pose=np.asarray(truth.observer, float), beam_hit=np.asarray(truth.beam_hit, np.int32),
            ))
            seq += 1
    p = Path(source)
    return Source("scenario", sc.name, p, rate, len(frames), frames, has_static_truth=True, labels="world",
                  scenario=sc, params_base=base)


# --------------------------------------------------------------------------- recordings (npz, CARMEN)


def _offline_world(scans: list[Any], rec: Any, *, pose: Any = None, traffic: str = "keep") -> tuple[Any, float]:
    """The offline world of ``scans`` (timed: registration and grid): for an augmented scenario the scans
    within its ``duration_s`` (the whole file unless it is cut short), for a recording the scans run.
    Registration is causal, so these poses are those of the whole file's. The per-beam background of a
    stationary scanner is always that of the whole file."""
    import time

    from services.sim.recording_world import beam_background, offline_world

    odom = np.array([s.odom for s in scans]) if scans and all(s.odom is not None for s in scans) else None
    t0 = time.perf_counter()
    background = None
    if pose is not None and len({len(s.ranges) for s in rec.scans}) == 1:
        background = beam_background(np.stack([s.ranges for s in rec.scans]))
    world = offline_world(scans, odom, rec.labels, pose=None if pose is None else np.array(
        [pose[0], pose[1], np.radians(pose[2])]), traffic=traffic, background=background)
    return world, time.perf_counter() - t0


def _offline_extra(world: Any, seconds: float) -> dict[str, Any]:
    return {"offline_world": {"seconds": seconds, "scans": int(len(world.poses)),
                              "refused_scans": int(world.refused.sum()),
                              "occupied_cells": int(world.grid.occupied.sum()),
                              "resolution_m": float(world.grid.resolution)}}


def augment_source(sc: Any, source: str, *, robot: str, max_frames: int | None = None,
                   limits: Any = None) -> Source:
    """An augmented scenario: the targets of ``sc`` ray-cast into the scans of its recording. The augmented
    scans are written as an npz recording and read back by the driver's reader, as ``--distributed`` has
    the driver replay them (``extra["augmented_npz"]``), so that both runs see the same bytes."""
    import io
    import tempfile

    from services.driver.recordings import read_recording, record_to_odom, record_to_scan
    from services.sim.augment import (
        UNKNOWN_ID_BASE,
        augment_frames,
        check_paths,
        recording_arrays,
        scans_within,
    )

    rec = read_recording(sc.world.recording, limits)
    scans = scans_within(rec.scans, sc.duration_s)  # the scenario's world: its paths are checked against it
    if not scans:
        raise ValueError(f"{source}: the recording {sc.world.recording} has no scan within duration_s")
    world, seconds = _offline_world(scans, rec, pose=sc.world.pose, traffic=sc.world.traffic)
    check_paths(sc.targets, world.grid, source)
    if max_frames is not None:  # fewer frames to run, the same world
        scans = scans[:max_frames]
    people = chain_ids([(k, s.stamp, transform_points(world.poses[k], world.people[k]))
                        for k, s in enumerate(scans)])
    unknown_ids = [t.ids + UNKNOWN_ID_BASE - 1 for t in people]
    augmented = list(augment_frames(sc, scans, world, unknown_ids))
    buffer = io.BytesIO()
    np.savez(buffer, **recording_arrays(scans, augmented))  # type: ignore[arg-type]  # (allow_pickle is not a key)
    with tempfile.TemporaryDirectory(prefix="artrack-augment-") as tmp:
        npz = Path(tmp) / "augmented.npz"
        npz.write_bytes(buffer.getvalue())
        replayed = read_recording(npz).scans
    frames: list[SourceFrame] = []
    n_odom = 0
    for k, (r, a) in enumerate(zip(replayed, augmented, strict=True)):
        scan = record_to_scan(r, robot=robot, seq=k)
        odom = record_to_odom(r, robot=robot, seq=n_odom)
        n_odom += odom is not None
        truth = schema.Truth(robot=robot, seq=k, stamp=float(scan.stamp), scan_seq=k, ids=a.ids.astype(np.int32),
                             kinds=list(a.kinds), poses=a.poses, sizes=a.sizes, observer=a.pose, beam_hit=a.beam_hit)
        frames.append(SourceFrame(frame=a.index, stamp=float(scan.stamp), scan=scan,
                                  odom=[] if odom is None else [odom], truth=truth,
                                  targets=FrameTargets(a.index, float(scan.stamp), a.ids, list(a.kinds),
                                                       a.poses[:, :2].copy()),
                                  true_pose=a.pose, beam_hit=a.beam_hit))
    stamps = np.array([f.stamp for f in frames])
    rate = float(1.0 / np.median(np.diff(stamps))) if len(stamps) > 1 else 10.0
    extra = {"recording": sc.world.recording, "augmented_npz": buffer.getvalue(), **_offline_extra(world, seconds)}
    return Source("augment", sc.name, Path(source), rate, len(frames), frames, has_static_truth=True,
                  labels="world", extra=extra, scenario=sc, static_world=StaticWorld(world.grid, None))


def _npz_labels(path: Path, frames: list[SourceFrame]) -> tuple[str, dict[str, Any]]:
    """Attach labels of an npz recording to its frames (frame = row of ``ranges``)."""
    if not path.name.endswith(".npz"):
        return "", {}
    by_frame = {f.frame: f for f in frames}
    extra: dict[str, Any] = {}
    with np.load(path, allow_pickle=False) as z:
        if "gt_unique_people" in z.files:
            extra["gt_unique_people"] = int(z["gt_unique_people"])
        if {"gt_scan_index", "gt_id", "gt_xy"} <= set(z.files):
            idx, ids, xy = z["gt_scan_index"], z["gt_id"], np.asarray(z["gt_xy"], float)
            for row in np.unique(idx):
                f = by_frame.get(int(row))
                if f is not None:
                    sel = idx == row
                    f.targets = FrameTargets(f.frame, f.stamp, np.asarray(ids[sel], np.int64),
                                             ["person"] * int(sel.sum()), xy[sel])
            return "gt", extra
        if {"legs_scan_index", "legs_xy", "annotated_scan"} <= set(z.files):
            idx, xy, annotated = z["legs_scan_index"], np.asarray(z["legs_xy"], float), z["annotated_scan"]
            rows = [(f.frame, f.stamp, xy[idx == f.frame]) for f in frames
                    if f.frame < len(annotated) and bool(annotated[f.frame])]
            for t in chain_ids(rows):
                by_frame[t.frame].targets = t
            return "legs", extra
    return "", extra


def recording_source(source: str, *, robot: str, max_frames: int | None = None, limits: Any = None) -> Source:
    from services.driver.recordings import read_recording, record_to_odom, record_to_scan

    path = Path(source)
    rec = read_recording(path, limits)
    frames: list[SourceFrame] = []
    n_odom = 0
    for k, r in enumerate(rec.scans):
        if max_frames is not None and k >= max_frames:
            break
        # as the driver publishes it: the odometry (when the file has it) first, then the scan
        scan = record_to_scan(r, robot=robot, seq=k)
        odom = record_to_odom(r, robot=robot, seq=n_odom)
        n_odom += odom is not None
        frames.append(SourceFrame(frame=int(r.index), stamp=float(scan.stamp), scan=scan,
                                  odom=[] if odom is None else [odom]))
    labels, extra = _npz_labels(path, frames)
    stamps = np.array([f.stamp for f in frames])
    rate = float(1.0 / np.median(np.diff(stamps))) if len(stamps) > 1 else 10.0
    name = path.name.split(".")[0]
    world, seconds = _offline_world(rec.scans[:len(frames)], rec)
    extra.update(_offline_extra(world, seconds))
    static = StaticWorld(world.grid, {f.frame: world.poses[k] for k, f in enumerate(frames)})
    return Source("recording", name, path, rate, len(frames), frames, labels=labels, extra=extra,
                  static_world=static)


# --------------------------------------------------------------------------- own recordings (MCAP)


def read_mcap(path: Path, robot: str | None = None) -> Iterator[tuple[str, schema.Message]]:
    """(``node/topic``, message) of every artrack message of one robot in an MCAP file, in log order;
    the robot is ``robot`` or, when None, that of the first scan recorded. Other payloads are skipped."""
    from services.observe.record import iter_mcap

    if robot is None:
        robot = _first_scan_robot(path)
    for sch, channel, message in iter_mcap(path):
        name = sch.name if sch is not None else ""
        mtype = name.removeprefix("artrack.")
        cls = schema.MESSAGE_TYPES.get(mtype)
        if cls is None:
            continue
        try:
            _, who, node, topic = keys.split(channel.topic)
            if robot is not None and who != robot:
                continue
            msg = schema.decode(message.data, cls)
        except (schema.SchemaError, ValueError):
            continue
        yield f"{node}/{topic}", msg


def _first_scan_robot(path: Path) -> str | None:
    from services.observe.record import iter_mcap

    for _, channel, _ in iter_mcap(path):
        parts = channel.topic.split("/")
        if len(parts) == 4 and parts[2:] == list(keys.SCAN):
            return parts[1]
    return None


def mcap_source(source: str, *, robot: str, max_frames: int | None = None, recorded: bool = False,
                limits: Any = None) -> Source:
    """Frames of an own recording, keyed by the stamp of each scan (every stage stamps its output with
    the stamp of the scan it came from)."""
    path = Path(source)
    scans: list[schema.Scan] = []
    odoms: dict[float, schema.Odom] = {}
    by_stamp: dict[str, dict[float, schema.Message]] = {}
    for topic, msg in read_mcap(path, robot=None):
        if topic == "driver/scan" and isinstance(msg, schema.Scan):
            scans.append(msg)
            if limits is not None and len(scans) > limits.max_frames:
                from services.observe.record import McapError

                raise McapError(f"{path}: more scans than the bound limits.max_frames = {limits.max_frames}")
        elif topic == "base/odom" and isinstance(msg, schema.Odom):
            odoms[float(msg.stamp)] = msg
        else:
            by_stamp.setdefault(topic, {})[float(msg.stamp)] = msg
    if not scans:
        from services.observe.record import McapError

        raise McapError(f"{path}: no artrack scans in this MCAP file")
    truths = by_stamp.get("sim/truth", {})
    frames: list[SourceFrame] = []
    for k, scan in enumerate(scans):
        if max_frames is not None and k >= max_frames:
            break
        st = float(scan.stamp)
        t = truths.get(st)
        tr = t if isinstance(t, schema.Truth) else None
        frame = int(tr.scan_seq) if tr is not None else k  # a simulated run: the simulator's frame
        od = odoms.get(st)
        sf = SourceFrame(frame=frame, stamp=st, scan=scan, odom=[] if od is None else [od], truth=tr,
                         targets=targets_from_truth(frame, tr) if tr is not None else None,
                         true_pose=np.asarray(tr.observer, float) if tr is not None else None,
                         beam_hit=np.asarray(tr.beam_hit, np.int32) if tr is not None else None)
        if recorded:
            for topic in ("background/moving", "classifier/clusters", "tracker/tracks", "tracker/verified"):
                m = by_stamp.get(topic, {}).get(st)
                if m is not None:
                    sf.recorded[topic] = m
        frames.append(sf)
    stamps = np.array([f.stamp for f in frames])
    rate = float(1.0 / np.median(np.diff(stamps))) if len(stamps) > 1 else ScannerParams().rate_hz
    has_truth = any(f.truth is not None for f in frames)
    return Source("mcap", path.stem, path, rate, len(frames), frames, has_static_truth=has_truth,
                  labels="world" if has_truth else "")
