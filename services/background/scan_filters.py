"""Filters of the raw scan before background attenuation: added to the paper's method for real scanners.

Veiling points (mixed pixels). Where a beam's footprint falls on a depth edge, the scanner reports a range
between the near and the far surface: a point on neither, which no background holds and which flickers
from scan to scan, so eq. 4 finds it nearer than the far surface and calls it moving. The filter is the
one robotics users know from ROS ``laser_filters`` (``ScanShadowsFilter``): for beams i and j = i ± k
(k ≤ window) with ranges r_i, r_j, the line from point j to point i makes the angle

    θ = atan2(r_j sin(k Δφ), r_i − r_j cos(k Δφ))

with the beam of i (0 < θ < π). A surface seen head-on gives θ ≈ 90°; a point strung along the beam behind
or in front of its neighbour gives θ near 0 or π. Where θ < θ_min or θ > π − θ_min the farther point of
the pair is veiling (the nearer one is the edge of the near surface). A surface seen at less than θ_min
from grazing goes too: it is itself a source of spurious range jumps under motion.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
B = NDArray[np.bool_]


def veiling_points(ranges: F64, angle_increment: float, min_angle_deg: float, window: int = 1) -> B:
    """Beams (n,) whose point is veiling (module docstring); ``ranges`` with NaN for no return."""
    r = np.asarray(ranges, dtype=np.float64)
    n = r.shape[0]
    veil = np.zeros(n, dtype=bool)
    tan_min = math.tan(math.radians(min_angle_deg))
    for k in range(1, min(window, n - 1) + 1):
        ri, rj = r[:-k], r[k:]
        dphi = k * abs(angle_increment)
        # θ < θ_min or θ > π − θ_min  ⇔  |perp_y| < tan θ_min · |perp_x|  (perp_y ≥ 0 for r_j ≥ 0)
        perp_y = rj * math.sin(dphi)
        perp_x = ri - rj * math.cos(dphi)
        with np.errstate(invalid="ignore"):
            shadow = perp_y < tan_min * np.abs(perp_x)  # False where either range is NaN
        farther_i = ri > rj
        veil[:-k] |= shadow & farther_i
        veil[k:] |= shadow & ~farther_i
    return veil
