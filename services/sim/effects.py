"""Real sensor and odometry effects of the simulator (issue 19 §3): pure functions over numpy arrays, no
I/O, no state. The simulator draws every random number from its one seeded Generator and hands the draws
in, so the same seed gives byte-identical scans (the draw order is documented in ``simulator``).

Sensor (``[effects]`` of a scenario):

- **range noise that grows with range**: σ(r) = ``range_sigma_m + range_sigma_per_m · r``
  (:func:`noisy_ranges`; the Hokuyo URG-04LX, for instance, is specified at 1 % of the range beyond 1 m);
- **mixed pixels**: a beam whose footprint (± half a beam step about its axis) straddles a depth edge
  returns a range between the two surfaces (:func:`straddling_beams`, :func:`mixed_ranges`);
- **dropouts**: each beam returns nothing with a fixed probability (:func:`dropouts`);
- **beam angle jitter**: each beam is measured at its nominal angle plus a Gaussian error but reported at
  the nominal angle (the simulator casts along the jittered direction);
- **time skew**: the mirror sweeps the span once per revolution, so the beams of one scan are measured over
  ``span / 360° · period`` while the robot moves; the scan is stamped when its last beam is measured, as a
  scanner that sends its telegram at the end of the sweep (:func:`beam_time_fractions`,
  :func:`poses_along_step`). The targets are placed at the scan stamp (their motion within one sweep,
  a few centimetres, is not modelled).

Odometry (``[observer]``): scale bias, heading drift while the base moves, wheel slip on turns
(:func:`odometry_increment`), and odometry sampled at its own rate and delivered late
(:func:`odometry_schedule`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
B = NDArray[np.bool_]
IP = NDArray[np.intp]

#: A mixed pixel lies at this fraction (drawn uniformly in [lo, hi]) of the way from the near to the far
#: surface: strictly between the two, never on either.
MIX_FRACTION = (0.05, 0.95)
#: Two stamps this close are the same instant (odometry schedules compare sums of floats).
STAMP_EPS_S = 1e-9


# --------------------------------------------------------------------------- scanner


def noisy_ranges(ranges: F64, normals: F64, sigma_m: float, sigma_per_m: float) -> F64:
    """Ranges plus Gaussian noise of standard deviation ``sigma_m + sigma_per_m · r`` (``normals`` are
    standard normal draws, one per beam). Beams that hit nothing (inf) stay inf."""
    if sigma_per_m == 0.0:
        return ranges + sigma_m * normals
    hit = np.isfinite(ranges)
    sigma = sigma_m + sigma_per_m * np.where(hit, ranges, 0.0)
    return np.where(hit, ranges + sigma * normals, ranges)


def dropouts(uniforms: F64, probability: float) -> B:
    """Beams that return nothing this scan: each with ``probability`` (``uniforms`` in [0, 1))."""
    return np.asarray(uniforms < probability)


def depth_edges(ranges: F64, min_jump_m: float) -> IP:
    """Indices i of the neighbouring beam pairs (i, i + 1) that both hit a surface and whose ranges differ
    by more than ``min_jump_m``: the depth edges of the scan."""
    r = np.asarray(ranges, dtype=float)
    both = np.isfinite(r[:-1]) & np.isfinite(r[1:])
    with np.errstate(invalid="ignore"):
        jump = np.abs(np.diff(r)) > min_jump_m
    return np.flatnonzero(both & jump)


def straddling_beams(ranges: F64, edges: IP, mid_ranges: F64) -> tuple[IP, F64, F64]:
    """For each depth edge (i, i + 1), the beam whose footprint holds the edge, and the near and far
    ranges of the two surfaces.

    ``mid_ranges`` are the ranges along the ray half-way between beams i and i + 1, the boundary of their
    two footprints: when it sees the near surface the edge lies between that boundary and the far beam's
    axis, inside the far beam's footprint, so the far beam straddles it; otherwise the near beam does."""
    a, b = ranges[edges], ranges[edges + 1]
    near, far = np.minimum(a, b), np.maximum(a, b)
    near_is_a = a <= b
    mid_sees_near = np.abs(mid_ranges - near) <= np.abs(mid_ranges - far)
    far_beam = np.where(near_is_a, edges + 1, edges)
    near_beam = np.where(near_is_a, edges, edges + 1)
    beam = np.where(mid_sees_near, far_beam, near_beam)
    return beam.astype(np.intp), near, far


def mixed_ranges(near: F64, far: F64, fraction_uniforms: F64) -> F64:
    """Mixed-pixel ranges: a fraction in ``MIX_FRACTION`` (from uniforms in [0, 1)) of the way from the
    near to the far surface, strictly between the two."""
    lo, hi = MIX_FRACTION
    return near + (lo + (hi - lo) * fraction_uniforms) * (far - near)


def mix_pixels(ranges: F64, edges: IP, mid_ranges: F64, uniforms: F64, probability: float) -> tuple[F64, B]:
    """The scan with mixed pixels: each beam that straddles a depth edge becomes a mixed pixel with
    ``probability``. ``uniforms`` (2, n) in [0, 1): row 0 decides which straddling beams mix, row 1 where
    between the surfaces they land. A beam straddling two edges (a one-beam-wide object) takes the last
    one. Returns the ranges and which beams were mixed."""
    out = np.array(ranges, dtype=float)
    mixed = np.zeros(len(out), bool)
    if len(edges) == 0 or probability <= 0.0:
        return out, mixed
    beam, near, far = straddling_beams(out, edges, mid_ranges)
    take = uniforms[0, beam] < probability
    beam, near, far = beam[take], near[take], far[take]
    out[beam] = mixed_ranges(near, far, uniforms[1, beam])
    mixed[beam] = True
    return out, mixed


def beam_time_fractions(n: int, span_deg: float) -> F64:
    """When each beam of a scan is measured, as a fraction of the scan period before the scan stamp
    (0 for the last beam, ``span / 360°`` for the first): the mirror sweeps 360° per period, beam 0 first."""
    if n <= 1:
        return np.zeros(max(n, 0))
    return (span_deg / 360.0) * (1.0 - np.arange(n) / (n - 1))


def poses_along_step(start: F64, d: float, dth: float, fractions: F64) -> F64:
    """Poses (k, 3) reached after ``fractions`` (k,) in [0, 1] of a unicycle step of distance ``d`` and turn
    ``dth`` from ``start``, as :func:`services.sim.world.integrate` moves (the mid-step heading)."""
    f = np.asarray(fractions, dtype=float)
    mid = start[2] + 0.5 * f * dth
    th = (start[2] + f * dth + math.pi) % (2.0 * math.pi) - math.pi
    return np.stack([start[0] + f * d * np.cos(mid), start[1] + f * d * np.sin(mid), th], axis=1)


def skewed_poses(previous: F64, current: F64, d: float, dth: float, before_stamp: F64) -> F64:
    """The laser pose (n, 3) at each beam's measuring time, ``before_stamp`` (n,) fractions of the period
    before the scan stamp: along the step from ``previous`` (one period earlier) to ``current`` by (d, dθ)."""
    return poses_along_step(previous, d, dth, 1.0 - np.asarray(before_stamp, dtype=float))


# --------------------------------------------------------------------------- odometry


def odometry_increment(d: float, dth: float, dt: float, normals: tuple[float, float],
                       noise: tuple[float, float], scale: float = 1.0, drift_rps: float = 0.0,
                       slip: float = 0.0) -> tuple[float, float]:
    """The increment (d, dθ) the odometry reports for a true step (d, dθ) over ``dt`` seconds.

    Fractional noise as before (``normals`` two standard normal draws): distance noise of standard
    deviation ``noise[0] · |d|``, heading noise ``noise[1] · (|dθ| + |d| · 1 rad/m)``. Then the systematic
    errors of a real base: the distance is scaled by ``scale`` (a wrong wheel radius), turns are
    over-reported by ``1 + slip`` (the wheels slip, so the encoders turn further than the robot), and the
    heading drifts by ``drift_rps · dt`` whenever the base moves (d or dθ not zero)."""
    n_t, n_r = normals
    sigma_t, sigma_r = noise
    d_odom = d + sigma_t * abs(d) * n_t
    dth_odom = dth + sigma_r * (abs(dth) + abs(d)) * n_r
    if scale != 1.0:
        d_odom *= scale
    if slip != 0.0:
        dth_odom += slip * dth
    if drift_rps != 0.0 and (d != 0.0 or dth != 0.0):
        dth_odom += drift_rps * dt
    return d_odom, dth_odom


def odometry_schedule(n_frames: int, scan_rate_hz: float, odom_rate_hz: float,
                      latency_s: float) -> list[list[tuple[float, int, float]]]:
    """Which odometry samples arrive with each scan.

    Sample j is the odometry pose at ``stamp_j = j / odom_rate_hz``; it arrives ``latency_s`` later and is
    delivered just before the first scan k (stamp ``k / scan_rate_hz``) at or after its arrival. Returns, per
    scan, the samples (stamp, step k' whose interval (t_{k'-1}, t_{k'}] holds the stamp (0 at t = 0),
    fraction of that step) in stamp order. At the scan rate without latency: one sample per scan, at its
    own stamp (fraction 1)."""
    out: list[list[tuple[float, int, float]]] = [[] for _ in range(n_frames)]
    if n_frames <= 0:
        return out
    dt = 1.0 / scan_rate_hz
    last_scan = (n_frames - 1) * dt
    j = 0
    while True:
        stamp = j / odom_rate_hz
        arrival = stamp + latency_s
        if arrival > last_scan + STAMP_EPS_S:
            break
        k = max(0, math.ceil(arrival * scan_rate_hz - STAMP_EPS_S * scan_rate_hz))
        step = max(0, math.ceil(stamp * scan_rate_hz - STAMP_EPS_S * scan_rate_hz))
        fraction = 1.0 if step == 0 else min(1.0, max(0.0, (stamp - (step - 1) * dt) / dt))
        if abs(fraction - 1.0) < STAMP_EPS_S * scan_rate_hz:
            fraction = 1.0
        out[min(k, n_frames - 1)].append((stamp, step, fraction))
        j += 1
    return out
