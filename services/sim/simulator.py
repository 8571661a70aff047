"""The fast in-process simulator: one :class:`SimFrame` per scan, no I/O and no real time.

Frame k is the world at ``stamp = k / rate_hz``. In order, per frame: the observer steps (k > 0), the
odometry integrates that step with noise, the targets are placed at t, every beam of the full S300 span
(270° at the scenario resolution, beam 0 at −135°, counter-clockwise) is cast from the laser pose, Gaussian
range noise is added, ranges beyond ``max_range_m`` become "no return" (0x1FFF, 81.91 m), and the words
are encoded as an S300 telegram (scan = telegram = k) with the driver's codec. One numpy Generator seeded
from the scenario seed draws, per frame, the odometry noise (2 normals) then the range noise (one normal
per beam), so the same seed gives a byte-identical telegram stream.

Truth per frame: the true laser pose, the targets present (ids from 1 in file order, kinds, poses
x, y, heading, sizes — see :class:`services.sim.world.TargetTruth`) and ``beam_hit`` over the central
``fov_deg`` beams (``central_slice``): -1 no return, 0 the static world, k > 0 target k.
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
from services.sim.raycast import RayCaster
from services.sim.scenario import S300_SPAN_DEG, Scenario
from services.sim.world import Observer, Odometry, Shapes, Targets, static_shapes

F64 = NDArray[np.float64]

#: S300 distance code for "no return" (bits 0–12 all set: 81.91 m).
NO_RETURN = 0x1FFF


@dataclass(frozen=True)
class SimFrame:
    index: int
    stamp: float
    words: NDArray[np.uint16]  # full span, range in cm (bits 0–12), NO_RETURN for none
    telegram: bytes  # S300 telegram of ``words`` (b"" when the simulator runs without telegrams)
    odom: F64  # noisy laser pose x, y, θ in the odometry frame
    odom_vw: tuple[float, float]  # noisy speed and turn rate over the last step
    true_pose: F64  # laser pose x, y, θ in the world frame
    ids: NDArray[np.int64]
    kinds: list[str]
    poses: F64  # (t, 3)
    sizes: F64  # (t, 2)
    beam_hit: NDArray[np.int32]  # over the central fov beams


class Simulator:
    """``Simulator(scenario).frames()`` yields the frames of the run; each call starts afresh (re-seeded),
    so two calls give identical streams."""

    def __init__(self, scenario: Scenario, *, telegrams: bool = True) -> None:
        self.scenario = scenario
        sc = scenario.scanner
        self.rate_hz = sc.rate_hz
        self.n_frames = round(scenario.duration_s * sc.rate_hz)
        self.n_span = sc.n_span
        self.angle_increment = math.radians(S300_SPAN_DEG / (self.n_span - 1))
        self.angle_min = -math.radians(S300_SPAN_DEG / 2.0)
        self.angles = self.angle_min + self.angle_increment * np.arange(self.n_span)
        self.fov = central_slice(self.n_span, S300_SPAN_DEG, sc.fov_deg)
        self.fov_angles = self.angles[self.fov]
        self.telegrams = telegrams
        self._caster = RayCaster(self.angles)
        self._static = static_shapes(scenario.world)
        self._targets = Targets(scenario.targets)

    def frames(self) -> Iterator[SimFrame]:
        sc = self.scenario
        rng = np.random.default_rng(sc.seed)
        dt = 1.0 / self.rate_hz
        observer = Observer(sc.observer, dt)
        odometry = Odometry(observer.pose, sc.observer.odom_noise, rng)
        sigma, max_range = sc.scanner.range_sigma_m, sc.scanner.max_range_m
        for k in range(self.n_frames):
            vw = (0.0, 0.0)
            if k > 0:
                d, dth = observer.step()
                dn, dthn = odometry.update(d, dth)
                vw = (dn / dt, dthn / dt)
            else:
                odometry.rng.standard_normal(2)  # keep one draw pattern per frame
            t = k / self.rate_hz
            truth, moving = self._targets.at(t)
            pose = observer.pose
            ranges, owner = self._caster.cast(pose, Shapes.concat([self._static, moving]))
            noisy = ranges + sigma * rng.standard_normal(self.n_span)
            no_return = ~(noisy <= max_range)  # also inf (nothing hit) and NaN
            words = np.where(no_return, NO_RETURN,
                             np.rint(np.clip(noisy, 0.0, max_range) * 100.0)).astype(np.uint16)
            owner = np.where(no_return, -1, owner).astype(np.int32)
            telegram = (encode_telegram(words, scan=k & 0xFFFFFFFF, telegram=k & 0xFFFF)
                        if self.telegrams else b"")
            yield SimFrame(index=k, stamp=k / self.rate_hz, words=words, telegram=telegram,
                           odom=odometry.pose.copy(), odom_vw=vw, true_pose=pose.copy(), ids=truth.ids,
                           kinds=truth.kinds, poses=truth.poses, sizes=truth.sizes,
                           beam_hit=owner[self.fov].copy())


def odom_message(frame: SimFrame, robot: str, seq: int) -> schema.Odom:
    x, y, th = (float(v) for v in frame.odom)
    return schema.Odom(robot=robot, seq=seq, stamp=frame.stamp, x=x, y=y, theta=th,
                       speed=float(frame.odom_vw[0]), turn_rate=float(frame.odom_vw[1]))


def truth_message(frame: SimFrame, robot: str, seq: int) -> schema.Truth:
    return schema.Truth(robot=robot, seq=seq, stamp=frame.stamp, scan_seq=frame.index,
                        ids=frame.ids.astype(np.int32), kinds=list(frame.kinds), poses=frame.poses,
                        sizes=frame.sizes, observer=frame.true_pose, beam_hit=frame.beam_hit)
