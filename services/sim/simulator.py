"""The fast in-process simulator: one :class:`SimFrame` per scan, no I/O and no real time.

Frame k is the world at ``stamp = k / rate_hz``. In order, per frame: the observer steps (k > 0), the
odometry integrates that step with noise and its systematic errors, the targets are placed at t, every
beam of the scan is cast from the laser pose (with ``[effects] time_skew`` from the pose at its own time,
with ``angle_jitter_deg`` along its jittered direction), beams that hit glass return nothing, beams
straddling a depth edge may become mixed pixels, range noise is added (growing with range if set), beams
drop out at the dropout rate, and ranges beyond ``max_range_m`` become "no return".

The S300 (``[scanner] model = "s300"``) scans the full 270° span (at the scenario resolution, beam 0 at
−135°, counter-clockwise); its words (cm; "no return" 0x1FFF, 81.91 m) are encoded as an S300 telegram
(scan = telegram = k) with the driver's codec. Other models scan their field of view, beams centred on
the x axis, and the frame carries the scan itself (:attr:`SimFrame.ranges`, metres to the millimetre,
NaN = no return; :meth:`Simulator.scan_message`).

One numpy Generator seeded from the scenario seed draws, per frame and in this order: the odometry noise
(2 normals), the range noise (one normal per beam), then only for the effects that are on: the angle
jitter (one normal per beam), the mixed pixels (2 uniforms per beam: whether a straddling beam mixes, and
where between the surfaces), the dropouts (one uniform per beam). So the same seed gives a byte-identical
stream, and a scenario without effects draws exactly what it drew before they existed.

Odometry: per frame, :attr:`SimFrame.odoms` are the odometry samples delivered just before that scan
(``effects.odometry_schedule``: at ``odom_rate_hz``, ``odom_latency_s`` late); by default one, at the
scan's own stamp. Samples between two frames lie along the odometry's step.

Truth per frame: the true laser pose (at the scan stamp: the last beam's pose under time skew), the
targets present (ids from 1 in file order, kinds, poses x, y, heading, sizes — see
:class:`services.sim.world.TargetTruth`) and ``beam_hit`` over the central ``fov_deg`` beams
(``central_slice``; every beam for models other than the S300): -1 no return, 0 the static world, k > 0
target k. A mixed pixel keeps the owner of the surface its axis hits.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common import schema
from services.driver.beams import central_slice
from services.driver.s300 import encode_telegram
from services.sim import effects
from services.sim.raycast import RayCaster, cast_beams
from services.sim.scenario import S300_SPAN_DEG, Scenario, ScenarioError
from services.sim.world import GLASS_OWNER, Observer, Odometry, Shapes, Targets, static_shapes

F64 = NDArray[np.float64]

#: S300 distance code for "no return" (bits 0–12 all set: 81.91 m).
NO_RETURN = 0x1FFF


@dataclass(frozen=True)
class OdomSample:
    """One odometry message: the j-th sample, its stamp, the odometry pose and (speed, turn rate)."""

    index: int
    stamp: float
    pose: F64
    vw: tuple[float, float]


@dataclass(frozen=True)
class SimFrame:
    index: int
    stamp: float
    words: NDArray[np.uint16]  # S300: full span, range in cm (bits 0–12), NO_RETURN for none; else empty
    telegram: bytes  # S300 telegram of ``words`` (b"" when the simulator runs without telegrams, or not an S300)
    odom: F64  # noisy laser pose x, y, θ in the odometry frame, at this scan's stamp
    odom_vw: tuple[float, float]  # noisy speed and turn rate over the last step
    true_pose: F64  # laser pose x, y, θ in the world frame
    ids: NDArray[np.int64]
    kinds: list[str]
    poses: F64  # (t, 3)
    sizes: F64  # (t, 2)
    beam_hit: NDArray[np.int32]  # over the central fov beams
    odoms: tuple[OdomSample, ...] = ()  # the odometry delivered just before this scan
    ranges: F64 | None = None  # models other than the S300: the scan (m, NaN = no return)


class Simulator:
    """``Simulator(scenario).frames()`` yields the frames of the run; each call starts afresh (re-seeded),
    so two calls give identical streams."""

    def __init__(self, scenario: Scenario, *, telegrams: bool = True) -> None:
        if scenario.world.recording:
            raise ScenarioError(f"{scenario.name}: its world is the recording {scenario.world.recording}; "
                                "`artrack eval` casts its targets into the real scans (services/sim/augment.py), "
                                "the simulator has no world of its own to scan")
        self.scenario = scenario
        sc = scenario.scanner
        self.rate_hz = sc.rate_hz
        self.n_frames = round(scenario.duration_s * sc.rate_hz)
        self.n_span = sc.n_span
        self.has_telegram = sc.has_telegram
        if sc.has_telegram:
            self.angle_increment = math.radians(S300_SPAN_DEG / (self.n_span - 1))
            self.angle_min = -math.radians(S300_SPAN_DEG / 2.0)
            self.fov = central_slice(self.n_span, S300_SPAN_DEG, sc.fov_deg)
        else:
            self.angle_increment = math.radians(sc.resolution_deg)
            self.angle_min = -0.5 * (self.n_span - 1) * self.angle_increment
            self.fov = slice(0, self.n_span)
        self.angles = self.angle_min + self.angle_increment * np.arange(self.n_span)
        self.fov_angles = self.angles[self.fov]
        self.telegrams = telegrams and sc.has_telegram
        self._caster = RayCaster(self.angles)
        self._static = static_shapes(scenario.world)
        self._targets = Targets(scenario.targets)

    def frames(self) -> Iterator[SimFrame]:
        sc = self.scenario
        obs, fx = sc.observer, sc.effects
        rng = np.random.default_rng(sc.seed)
        dt = 1.0 / self.rate_hz
        n = self.n_span
        observer = Observer(obs, dt)
        odometry = Odometry(observer.pose, obs.odom_noise, rng, dt=dt, scale=obs.odom_scale,
                            drift_dps=obs.odom_drift_dps, slip=obs.odom_slip)
        sigma, max_range = sc.scanner.range_sigma_m, sc.scanner.max_range_m
        schedule = None
        if obs.odom_rate_hz is not None or obs.odom_latency_s > 0.0:
            schedule = effects.odometry_schedule(self.n_frames, self.rate_hz, obs.odom_rate_hz or self.rate_hz,
                                                 obs.odom_latency_s)
        odom_poses: list[F64] = []  # odometry pose at each frame
        odom_steps: list[tuple[float, float, tuple[float, float]]] = []  # (d, dθ, (v, w)) of step k
        n_odom = 0
        skew = effects.beam_time_fractions(n, sc.scanner.span_deg) if fx.time_skew else None
        jitter_rad = math.radians(fx.angle_jitter_deg)
        previous = observer.pose.copy()
        for k in range(self.n_frames):
            vw = (0.0, 0.0)
            d = dth = dn = dthn = 0.0
            if k > 0:
                d, dth = observer.step()
                dn, dthn = odometry.update(d, dth)
                vw = (dn / dt, dthn / dt)
            else:
                odometry.rng.standard_normal(2)  # keep one draw pattern per frame
            normals = rng.standard_normal(n)
            jitter = rng.standard_normal(n) if fx.angle_jitter_deg > 0.0 else None
            mix_u = rng.random((2, n)) if fx.mixed_pixels > 0.0 else None
            drop_u = rng.random(n) if fx.dropouts > 0.0 else None
            t = k / self.rate_hz
            truth, moving = self._targets.at(t)
            pose = observer.pose
            shapes = Shapes.concat([self._static, moving])
            beam_poses: F64 | None = None
            if skew is None and jitter is None:
                ranges, owner = self._caster.cast(pose, shapes)
                headings = pose[2] + self.angles
            else:
                beam_poses = (effects.skewed_poses(previous, pose, d, dth, skew) if skew is not None
                              else np.broadcast_to(pose, (n, 3)))
                headings = beam_poses[:, 2] + self.angles
                if jitter is not None:
                    headings = headings + jitter_rad * jitter
                ranges, owner = cast_beams(beam_poses[:, :2], headings, shapes)
            if sc.world.glass:
                ranges, owner = _absorb(ranges, owner)
            if mix_u is not None:
                edges = effects.depth_edges(ranges, fx.mixed_pixel_jump_m)
                if len(edges):
                    origins = (np.broadcast_to(pose[:2], (len(edges), 2)) if beam_poses is None
                               else 0.5 * (beam_poses[edges, :2] + beam_poses[edges + 1, :2]))
                    gap = (headings[edges + 1] - headings[edges] + math.pi) % (2.0 * math.pi) - math.pi
                    mid, mid_owner = cast_beams(origins, headings[edges] + 0.5 * gap, shapes)
                    if sc.world.glass:
                        mid, _ = _absorb(mid, mid_owner)
                    ranges, _mixed = effects.mix_pixels(ranges, edges, mid, mix_u, fx.mixed_pixels)
            noisy = effects.noisy_ranges(ranges, normals, sigma, fx.range_sigma_per_m)
            if drop_u is not None:
                noisy = np.where(effects.dropouts(drop_u, fx.dropouts), np.inf, noisy)
            no_return = ~(noisy <= max_range)  # also inf (nothing hit) and NaN
            owner = np.where(no_return, -1, owner).astype(np.int32)
            if self.has_telegram:
                words = np.where(no_return, NO_RETURN,
                                 np.rint(np.clip(noisy, 0.0, max_range) * 100.0)).astype(np.uint16)
                telegram = (encode_telegram(words, scan=k & 0xFFFFFFFF, telegram=k & 0xFFFF)
                            if self.telegrams else b"")
                scan_ranges = None
            else:
                words, telegram = np.zeros(0, np.uint16), b""
                scan_ranges = np.where(no_return, np.nan, np.rint(np.clip(noisy, 0.0, max_range) * 1000.0) / 1000.0)
            stamp = k / self.rate_hz
            odoms: tuple[OdomSample, ...]
            if schedule is None:
                odoms = (OdomSample(k, stamp, odometry.pose.copy(), vw),)
            else:
                odom_poses.append(odometry.pose.copy())
                odom_steps.append((dn, dthn, vw))
                odoms = tuple(OdomSample(n_odom + i, st, _odom_pose(odom_poses, odom_steps, step, f),
                                         odom_steps[step][2])
                              for i, (st, step, f) in enumerate(schedule[k]))
                n_odom += len(odoms)
            yield SimFrame(index=k, stamp=stamp, words=words, telegram=telegram,
                           odom=odometry.pose.copy(), odom_vw=vw, true_pose=pose.copy(), ids=truth.ids,
                           kinds=truth.kinds, poses=truth.poses, sizes=truth.sizes,
                           beam_hit=owner[self.fov].copy(), odoms=odoms, ranges=scan_ranges)
            previous = pose.copy()

    def scan_message(self, frame: SimFrame, robot: str, seq: int) -> schema.Scan:
        """The scan of a frame of a model without telegram, as the driver of that scanner would publish it
        (stamped by the scan clock, ``k / rate_hz``)."""
        if frame.ranges is None:
            raise ValueError("an S300 frame carries a telegram; decode it with the driver's codec")
        return schema.Scan(robot=robot, seq=seq, stamp=frame.stamp, ranges=frame.ranges.astype(np.float32),
                           angle_min=float(self.angle_min), angle_increment=float(self.angle_increment),
                           range_max=float(self.scenario.scanner.max_range_m), scan_number=frame.index,
                           telegram=frame.index, source=self.scenario.scanner.model)


def _absorb(ranges: F64, owner: NDArray[np.int32]) -> tuple[F64, NDArray[np.int32]]:
    """Dark or glass surfaces return nothing: their beams become inf with no owner."""
    glass = owner == GLASS_OWNER
    return np.where(glass, np.inf, ranges), np.where(glass, -1, owner).astype(np.int32)


def _odom_pose(poses: list[F64], steps: list[tuple[float, float, tuple[float, float]]], step: int,
               fraction: float) -> F64:
    """The odometry pose ``fraction`` of the way through ``step`` (frame step − 1 to step)."""
    if step == 0 or fraction >= 1.0:
        return poses[step].copy()
    d, dth, _ = steps[step]
    return effects.poses_along_step(poses[step - 1], d, dth, np.array([fraction]))[0]


def odom_message(frame: SimFrame, robot: str, seq: int) -> schema.Odom:
    """The odometry at the frame's own stamp (what a base publishing with every scan would send)."""
    x, y, th = (float(v) for v in frame.odom)
    return schema.Odom(robot=robot, seq=seq, stamp=frame.stamp, x=x, y=y, theta=th,
                       speed=float(frame.odom_vw[0]), turn_rate=float(frame.odom_vw[1]))


def odom_messages(frame: SimFrame, robot: str) -> list[schema.Odom]:
    """The odometry messages delivered just before the frame's scan, in order (seq = sample index)."""
    return [schema.Odom(robot=robot, seq=o.index, stamp=o.stamp, x=float(o.pose[0]), y=float(o.pose[1]),
                        theta=float(o.pose[2]), speed=float(o.vw[0]), turn_rate=float(o.vw[1]))
            for o in frame.odoms]


def truth_message(frame: SimFrame, robot: str, seq: int) -> schema.Truth:
    return schema.Truth(robot=robot, seq=seq, stamp=frame.stamp, scan_seq=frame.index,
                        ids=frame.ids.astype(np.int32), kinds=list(frame.kinds), poses=frame.poses,
                        sizes=frame.sizes, observer=frame.true_pose, beam_hit=frame.beam_hit)
