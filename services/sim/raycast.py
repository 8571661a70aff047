"""Vectorised 2D ray casting: every beam against every segment and every circle at once (numpy arrays of
beams × shapes), the nearest hit wins, which is occlusion. Pure: no noise, no range limit (the simulator
adds those).

The rays start at the laser (origin of the laser frame, x forward, y left). Shapes are moved into the
laser frame once per scan so the beam directions (cos, sin) are computed once per geometry.

Ray ``t·d`` (|d| = 1) against segment ``a + u·e`` (e = b − a): with ``D = d × e``,
``t = (a × e) / D`` and ``u = (a × d) / D``; a hit needs t > 0 and 0 ≤ u ≤ 1 (parallel rays, D = 0,
never hit). Ray against circle (centre q, radius r): ``t_c = d·q``, ``h² = |q|² − t_c²``; a hit needs
``h² ≤ r²`` and gives ``t = t_c − √(r² − h²) > 0`` (a laser inside a circle does not see it).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.sim.world import Shapes

F64 = NDArray[np.float64]
I32 = NDArray[np.int32]

_EPS = 1e-9
#: Intersections are invalid from here on (m); any real hit is far nearer.
_FAR = 1e12


class RayCaster:
    """Beams at fixed laser-frame ``angles`` (rad); :meth:`cast` gives, per beam, the range to the nearest
    hit (inf: none) and its owner id (-1: none).

    Arrays are beams × shapes (each row one beam against every shape; the reduction runs along rows).
    Invalid intersections are pushed beyond ``_FAR`` arithmetically (``|t| + _FAR·invalid``) rather than
    with ``np.where``, and parallel rays get a unit denominator (then always invalid), so nothing is NaN.
    At a few dozen shapes the cost is the number of numpy calls, not their size, so segments and circles
    share one reduction.
    """

    def __init__(self, angles: ArrayLike) -> None:
        self.angles = np.asarray(angles, dtype=float)
        self.dx = np.cos(self.angles)[:, None]
        self.dy = np.sin(self.angles)[:, None]
        self._cols = np.arange(len(self.angles))

    def cast(self, pose: ArrayLike, shapes: Shapes) -> tuple[F64, I32]:
        p = np.asarray(pose, dtype=float)
        origin = p[:2]
        c, s = math.cos(float(p[2])), math.sin(float(p[2]))
        to_laser = np.array([[c, -s], [s, c]])  # row vectors: (P - origin) @ R(θ) = R(-θ)(P - origin)
        keys = []
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            if len(shapes.segments):
                loc = ((shapes.segments.reshape(-1, 2) - origin) @ to_laser).reshape(-1, 4).T
                ax, ay = loc[0], loc[1]
                ex, ey = loc[2] - ax, loc[3] - ay
                denom = self.dx * ey - self.dy * ex  # D = d × e, (n, m)
                parallel = denom == 0.0
                denom += parallel
                t = (ax * ey - ay * ex) / denom
                u = (ax * self.dy - ay * self.dx) / denom
                invalid = (t <= _EPS) | (np.abs(u - 0.5) > 0.5) | parallel
                key = np.abs(t)
                key += _FAR * invalid
                keys.append(key)
            if len(shapes.circles):
                q = ((shapes.circles[:, :2] - origin) @ to_laser).T
                qx, qy = q[0], q[1]
                tc = self.dx * qx + self.dy * qy  # (n, c)
                disc = tc * tc + (shapes.circles[:, 2] ** 2 - qx * qx - qy * qy)  # r² − h²
                t = tc - np.sqrt(np.abs(disc))
                key = np.abs(t)
                key += _FAR * ((disc < 0.0) | (t <= _EPS))
                keys.append(key)
        n = len(self.angles)
        if not keys:
            return np.full(n, np.inf), np.full(n, -1, dtype=np.int32)
        allkeys = keys[0] if len(keys) == 1 else np.concatenate(keys, axis=1)
        owners = np.concatenate([shapes.segment_owner, shapes.circle_owner]).astype(np.int32)
        j = np.argmin(allkeys, axis=1)
        r = allkeys[self._cols, j]
        hit = r < _FAR
        return np.where(hit, r, np.inf), np.where(hit, owners[j], -1).astype(np.int32)


def cast_rays(pose: ArrayLike, angles: ArrayLike, shapes: Shapes) -> tuple[F64, I32]:
    """One-off cast from laser pose (x, y, θ) along laser-frame ``angles``: (ranges, owners)."""
    return RayCaster(angles).cast(pose, shapes)


def cast_beams(origins: ArrayLike, headings: ArrayLike, shapes: Shapes) -> tuple[F64, I32]:
    """Beams that each start at their own point and point their own way, in the world frame: ``origins``
    (n, 2) and world ``headings`` (n,) rad — a scan whose beams are measured from different poses (time
    skew) or along jittered directions. Same maths and outputs as :meth:`RayCaster.cast`, with the ray
    origin per row instead of one laser position."""
    o = np.asarray(origins, dtype=float).reshape(-1, 2)
    h = np.asarray(headings, dtype=float).reshape(-1)
    n = len(h)
    dx, dy = np.cos(h)[:, None], np.sin(h)[:, None]
    ox, oy = o[:, 0:1], o[:, 1:2]
    keys = []
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if len(shapes.segments):
            sg = shapes.segments
            ax, ay = sg[:, 0] - ox, sg[:, 1] - oy  # (n, m): segment start relative to each beam's origin
            ex, ey = sg[:, 2] - sg[:, 0], sg[:, 3] - sg[:, 1]
            denom = dx * ey - dy * ex
            parallel = denom == 0.0
            denom = denom + parallel
            t = (ax * ey - ay * ex) / denom
            u = (ax * dy - ay * dx) / denom
            key = np.abs(t) + _FAR * ((t <= _EPS) | (np.abs(u - 0.5) > 0.5) | parallel)
            keys.append(key)
        if len(shapes.circles):
            qx, qy = shapes.circles[:, 0] - ox, shapes.circles[:, 1] - oy
            tc = dx * qx + dy * qy
            disc = tc * tc + (shapes.circles[:, 2] ** 2 - qx * qx - qy * qy)
            t = tc - np.sqrt(np.abs(disc))
            keys.append(np.abs(t) + _FAR * ((disc < 0.0) | (t <= _EPS)))
    if not keys:
        return np.full(n, np.inf), np.full(n, -1, dtype=np.int32)
    allkeys = keys[0] if len(keys) == 1 else np.concatenate(keys, axis=1)
    owners = np.concatenate([shapes.segment_owner, shapes.circle_owner]).astype(np.int32)
    j = np.argmin(allkeys, axis=1)
    r = allkeys[np.arange(n), j]
    hit = r < _FAR
    return np.where(hit, r, np.inf), np.where(hit, owners[j], -1).astype(np.int32)
