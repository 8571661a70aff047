"""Motion distortion of a scan (the beams of one scan are measured one after the other).

A scanner's mirror sweeps its span once per revolution, so the beams of one scan are measured over part of
the scan period while the robot moves: an S300 at 12.5 Hz measures its 270° over 60 ms, and while the
robot turns at 45°/s the first beam is taken from a laser heading 2.7° away from the last one's. Beam i is
measured ``τ_i = (n - 1 - i) · beam_time_s`` before the last beam, which the scan's pose belongs to; with
``scanner.upside_down`` the driver publishes the beams in the reverse of the order measured, so beam 0 is the
last measured and ``τ_i = i · beam_time_s``.

The background (eq. 2–6) keeps each bin's range as it was measured, so two consecutive scans share their
distortion while the robot's velocity stays the same: the motion from bin j of scan k-1 to the same bin of
scan k is the frame's Δ_k, taken τ_j earlier. Where the velocity changes (the robot starts, stops or
reverses a turn: the frames where most false moving beams of the real recordings appear), it is not: eq. 2
then moves each bin with its own motion (:func:`bin_motion`), Δ_k less τ_j times the change of velocity
since the frame before. Resampling the scan itself into "taken at once" beams instead is no good: eq. 3's
nearest-wins rebinning widens every near surface by a beam at its depth edges, in every frame.

The points of eq. 5 (the moving beams in the world frame) are each placed from the laser pose at its own
time (:func:`beam_poses`, constant velocity within the frame), so a target seen while the robot turns is
where it is, not up to τ · ω · range aside.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


def beam_time_s(angle_increment: float, rate_hz: float) -> float:
    """Time from one beam to the next of a mirror that turns once per scan period: |increment| / 2π of it."""
    return abs(float(angle_increment)) / (2.0 * math.pi) / float(rate_hz)


def beam_ages(n: int, beam_time: float, dt_s: float, reversed_order: bool = False) -> F64:
    """τ_i (n,): how long before the scan's last measured beam each beam was measured (at most the frame,
    ``dt_s``). The beams are published in the order measured, or with ``reversed_order`` (``scanner.upside_down``:
    the driver reverses the beam order, services/driver/beams.py) in the reverse of it, beam 0 measured last."""
    i = np.arange(n) if reversed_order else n - 1 - np.arange(n)
    return np.minimum(i * float(beam_time), max(float(dt_s), 0.0))


def bin_motion(delta: F64, dt_s: float, prev_delta: F64, prev_dt_s: float, tau: F64) -> F64:
    """eq. 2's motion for each bin (n, 3): the frame's Δ_k (pose of laser k in laser k-1 over ``dt_s``) taken
    τ_j earlier, ``Δ_k - τ_j (v_k - v_{k-1})`` with v the frame velocities (``prev_delta`` over
    ``prev_dt_s`` the frame before). The same Δ_k for every bin while the velocity does not change."""
    d = np.asarray(delta, dtype=np.float64)
    v = d / max(float(dt_s), 1e-9)
    v_prev = np.asarray(prev_delta, dtype=np.float64) / max(float(prev_dt_s), 1e-9)
    return d[None, :] - np.asarray(tau, dtype=np.float64)[:, None] * (v - v_prev)[None, :]


def beam_poses(delta: F64, dt_s: float, tau: F64) -> F64:
    """The laser pose (n, 3) at each beam's time in the laser frame of the scan's last beam, for the frame
    motion ``delta`` over ``dt_s`` at constant velocity: ``u_i = τ_i / dt`` of the frame's motion back along
    it."""
    u = np.clip(np.asarray(tau, dtype=np.float64) / max(float(dt_s), 1e-9), 0.0, 1.0)
    dx, dy, dth = float(delta[0]), float(delta[1]), float(delta[2])
    c, s = math.cos(dth), math.sin(dth)
    # the pose (1 - u)·Δ in laser k-1's frame, seen from laser k: R(θ)ᵀ((1 - u) t - t), heading -u·θ
    tx, ty = -u * dx, -u * dy
    return np.stack([c * tx + s * ty, -s * tx + c * ty, -u * dth], axis=-1)
