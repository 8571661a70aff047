"""Augmented scenarios: simulated targets ray-cast into the scans of a real recording (pure: numpy in and
out; reading the recording is the caller's).

Per scan k (stamp t_k, ``t = t_k − t_0`` the time of the scenario) the targets of ``services.sim.world``
(:class:`Targets`: legged people with their gait, robots, discs, and any kind added there) are placed at t
and cast along the scan's own beams (``angle_min + i·angle_increment``, any count and sign) from the
laser pose of that scan in the world frame (:class:`RecordingWorld`: registered offline, or the fixed
pose of a stationary scanner). Per beam the range is the nearer of the real one and the target's (plus
Gaussian noise of ``range_sigma_m``, drawn for every beam of every scan from one Generator seeded by the
scenario seed, so the same file and seed give the same scans byte for byte); a target beyond the
recording's ``range_max`` is not seen; a beam with no real return takes the target's range. So a target
occludes the real background exactly, beam by beam, and everything else of the scan stays as recorded.

Truth per scan: the injected targets (ids 1, 2, … in file order, kinds, poses x, y, heading and sizes of
:class:`services.sim.world.TargetTruth`, world frame), the recording's own people as targets of kind
``"unknown"`` (ids from ``UNKNOWN_ID_BASE``, heading and size 0), the laser pose, and ``beam_hit`` over all
beams: −1 no return, 0 the static world (a real beam), k > 0 injected target k, ``UNKNOWN_BEAM`` (−2) a
real beam on the recording's own people (not scored).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common.geometry import transform_points
from services.driver.recordings import ScanRecord
from services.sim.raycast import RayCaster
from services.sim.recording_world import OccupancyGrid, RecordingWorld
from services.sim.scenario import UNKNOWN_KIND, Scenario, ScenarioError, TargetSpec
from services.sim.world import Targets

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
I32 = NDArray[np.int32]
I64 = NDArray[np.int64]

#: ``beam_hit`` of a real beam on the recording's own people: excluded from the false-moving rate.
UNKNOWN_BEAM = -2
#: Ids of the recording's own people start here (injected targets are 1, 2, …).
UNKNOWN_ID_BASE = 100_000


def scans_within(scans: Sequence[ScanRecord], duration_s: float) -> list[ScanRecord]:
    """The scans stamped less than ``duration_s`` after the first."""
    if not scans:
        return []
    t0 = scans[0].stamp
    return [s for s in scans if s.stamp - t0 < duration_s]


# --------------------------------------------------------------------------- target paths


def clearance(spec: TargetSpec) -> float:
    """How far a target's outline reaches from its path (m): person ``leg_separation / 2 + leg_radius``,
    robot half its diagonal (it may turn on the spot), disc its radius."""
    if spec.kind == "disc":
        return spec.radius
    if spec.kind == "robot":
        return 0.5 * math.hypot(*spec.size)
    if spec.kind == "person":
        return 0.5 * spec.size[1] + spec.size[0]
    return 0.5 * max(spec.size)


def path_segments(spec: TargetSpec) -> list[tuple[int, int]]:
    """Waypoint index pairs of the segments a target walks (a loop of three or more closes back)."""
    n = len(spec.waypoints)
    segs = [(j, j + 1) for j in range(n - 1)]
    if spec.loop and n > 2:
        segs.append((n - 1, 0))
    return segs or [(0, 0)]


def check_paths(targets: Sequence[TargetSpec], grid: OccupancyGrid, source: str) -> None:
    """Raise :class:`ScenarioError` for the first target whose path comes closer to an occupied cell of
    the recording than its :func:`clearance`, or leaves the cells the recording's beams observed; the
    message names the target, the waypoint segment and where."""
    step = 0.5 * grid.resolution
    for i, spec in enumerate(targets):
        need = clearance(spec)
        for a, b in path_segments(spec):
            p, q = np.asarray(spec.waypoints[a], float), np.asarray(spec.waypoints[b], float)
            n = max(2, int(math.ceil(float(np.hypot(*(q - p))) / step)) + 1)
            pts = p + np.linspace(0.0, 1.0, n)[:, None] * (q - p)
            where = f"targets[{i}].waypoints[{a}]→[{b}]" if a != b else f"targets[{i}].waypoints[{a}]"
            span = f"({p[0]:g}, {p[1]:g}) → ({q[0]:g}, {q[1]:g})" if a != b else f"({p[0]:g}, {p[1]:g})"
            d = grid.distance_to_occupied(pts)
            bad = np.flatnonzero(d < need)
            if len(bad):
                x, y = pts[bad[0]]
                raise ScenarioError(f"{source}: {where}: the {spec.kind}'s path {span} runs into occupied cells "
                                    f"of the recording at ({x:.2f}, {y:.2f}) (clearance {need:.2f} m, nearest "
                                    f"occupied {d[bad[0]]:.2f} m)")
            unseen = np.flatnonzero(~grid.observed_at(pts))
            if len(unseen):
                x, y = pts[unseen[0]]
                raise ScenarioError(f"{source}: {where}: the {spec.kind}'s path {span} leaves the space the "
                                    f"recording observed at ({x:.2f}, {y:.2f})")


# --------------------------------------------------------------------------- one scan


def inject_targets(ranges: F32, target_ranges: F64, owner: I32, range_max: float) -> tuple[F32, I32]:
    """Each beam the nearer of the real range (NaN: no return) and the target's (inf: none; beyond
    ``range_max``: not seen). Returns the ranges and ``beam_hit`` (−1 none, 0 real, k target k)."""
    real = np.asarray(ranges)
    wins = (owner > 0) & (target_ranges <= range_max) & ~(real <= target_ranges)  # NaN real: the target wins
    out = np.where(wins, target_ranges.astype(np.float32), real).astype(np.float32)
    hit = np.where(wins, owner, np.where(np.isfinite(real), 0, -1)).astype(np.int32)
    return out, hit


@dataclass(frozen=True)
class AugmentedFrame:
    """One augmented scan: ``index`` its row in the recording, the ranges to feed the pipeline, the laser
    pose in the world frame, and the truth (see the module docstring)."""

    index: int
    stamp: float
    ranges: F32
    beam_hit: I32
    pose: F64
    ids: I64
    kinds: list[str]
    poses: F64  # (t, 3) world frame
    sizes: F64  # (t, 2)


def augment_frames(scenario: Scenario, scans: Sequence[ScanRecord], world: RecordingWorld,
                   unknown_ids: Sequence[I64]) -> Iterator[AugmentedFrame]:
    """The augmented scans of ``scenario`` (its world a recording): ``scans`` the recorded scans used,
    ``world`` their offline world, ``unknown_ids[k]`` the ids of ``world.people[k]``."""
    targets = Targets(scenario.targets)
    rng = np.random.default_rng(scenario.seed)
    sigma = scenario.world.range_sigma_m
    casters: dict[tuple[int, float, float], RayCaster] = {}
    t0 = scans[0].stamp if scans else 0.0
    for k, s in enumerate(scans):
        real = world.ranges[k]
        n = len(real)
        geometry = (n, s.angle_min, s.angle_increment)
        caster = casters.get(geometry)
        if caster is None:
            caster = casters[geometry] = RayCaster(s.angle_min + s.angle_increment * np.arange(n))
        truth, shapes = targets.at(s.stamp - t0)
        pose = world.poses[k]
        noise = sigma * rng.standard_normal(n)  # drawn every scan: one pattern whatever is in view
        if len(shapes.segments) or len(shapes.circles):
            target_ranges, owner = caster.cast(pose, shapes)
        else:
            target_ranges, owner = np.full(n, np.inf), np.full(n, -1, np.int32)
        ranges, hit = inject_targets(real, target_ranges + noise, owner, s.range_max)
        hit[world.people_beams[k] & (hit == 0)] = UNKNOWN_BEAM
        people = transform_points(pose, world.people[k])
        m = len(people)
        yield AugmentedFrame(
            index=int(s.index), stamp=float(s.stamp), ranges=ranges, beam_hit=hit, pose=pose.copy(),
            ids=np.concatenate([truth.ids, np.asarray(unknown_ids[k], np.int64)]),
            kinds=[*truth.kinds, *[UNKNOWN_KIND] * m],
            poses=np.concatenate([truth.poses, np.column_stack([people, np.zeros(m)])]),
            sizes=np.concatenate([truth.sizes, np.zeros((m, 2))]),
        )



def recording_arrays(scans: Sequence[ScanRecord], frames: Sequence[AugmentedFrame]) -> dict[str, np.ndarray]:
    """The augmented scans as a recording in the ``.npz`` format of ``data/README.md`` (what the driver
    replays, in process and through the real processes alike): ranges, beam geometry and stamps as recorded,
    and the recorded laser odometry as base odometry at the scan stamps with the laser at the base's origin.
    Raises ``ValueError`` when the scans do not share one beam geometry (an npz holds one)."""
    geometry = {(len(s.ranges), s.angle_min, s.angle_increment, s.range_max) for s in scans}
    if len(geometry) != 1:
        raise ValueError(f"an augmented recording needs one beam geometry for all its scans; this one has "
                         f"{len(geometry)}")
    s0 = scans[0]
    out: dict[str, np.ndarray] = {
        "ranges": np.stack([f.ranges for f in frames]).astype(np.float32),
        "angle_min": np.array(s0.angle_min), "angle_increment": np.array(s0.angle_increment),
        "range_max": np.array(s0.range_max), "stamp": np.array([s.stamp for s in scans], dtype=np.float64),
    }
    if all(s.odom is not None for s in scans):
        vw = [s.velocity if s.velocity is not None else (0.0, 0.0) for s in scans]
        out["odom_stamp"] = out["stamp"].copy()
        out["odom_x_y_yaw_v_w"] = np.array([[*np.asarray(s.odom, float), v, w]
                                            for s, (v, w) in zip(scans, vw, strict=True)])
        out["base_to_laser_x_y_yaw"] = np.zeros(3)
    return out
