"""Beam selection and mounting: which readings of a telegram become the published scan (pure).

S300 convention: the n readings of a telegram are spread evenly over ``span_deg`` (270° for the
S300), beam 0 at −span/2 (the scanner's right), counter-clockwise, increment span/(n−1)
(0.5° for 541 readings). The paper uses the central 180°: 361 beams at 0.5° (§8 of DESIGN), and ranges
beyond 9.6 m are treated as no return.

Mounting (the ``scanner`` table of the parameter tree, common/config.py):

- ``mount_yaw_deg`` is added to every beam angle, so the published scan is expressed in a frame whose x
  axis is the robot's forward direction.
- ``upside_down``: a scanner mounted upside down sees the world mirrored (a beam at +θ in its own frame
  points at −θ in the robot's). The driver reverses the beam order, so the published increment stays
  positive: published beam j is reading k−1−j of the selection, at angle −angle_max + j·increment.
- ``mount_x_m`` / ``mount_y_m`` are the laser's position on the base. A scan cannot carry them (all beams
  start at the laser), so they are not applied here; :func:`laser_pose_on_base` gives the pose for the
  stage that composes odometry with the mounting.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from common import schema
from common.config import ScannerParams
from services.driver.s300 import S300Telegram


def laser_pose_on_base(cfg: ScannerParams) -> NDArray[np.float64]:
    """The fixed pose (x, y, θ) of the laser on the base."""
    return np.array([cfg.mount_x_m, cfg.mount_y_m, math.radians(cfg.mount_yaw_deg)])


def central_slice(n: int, scanner_fov_deg: float, fov_deg: float) -> slice:
    """Indices of the central ``fov_deg`` of n readings spread over ``scanner_fov_deg``.

    ``central_slice(541, 270, 180) == slice(90, 451)``: the 361 central beams at 0.5°."""
    if n <= 1 or fov_deg >= scanner_fov_deg:
        return slice(0, max(n, 0))
    increment = scanner_fov_deg / (n - 1)
    k = min(n, int(round(fov_deg / increment)) + 1)
    start = (n - k) // 2
    return slice(start, start + k)


def beam_indices(n: int, cfg: ScannerParams) -> tuple[NDArray[np.intp], float, float]:
    """Reading indices of the published beams in published order, with angle_min and angle_increment
    (radians) of the published scan."""
    sl = central_slice(n, cfg.span_deg, cfg.fov_deg)
    idx = np.arange(n, dtype=np.intp)[sl]
    increment = math.radians(cfg.span_deg) / (n - 1) if n > 1 else 0.0
    angle_min = -math.radians(cfg.span_deg) / 2.0 + sl.start * increment
    if cfg.upside_down:
        angle_max = angle_min + (idx.size - 1) * increment
        idx = idx[::-1]
        angle_min = -angle_max
    return idx, angle_min + math.radians(cfg.mount_yaw_deg), increment


def select_beams(ranges_m: NDArray[np.floating], cfg: ScannerParams) -> tuple[NDArray[np.float32], float, float]:
    """The published ranges (float32; NaN = no return, including 0, NaN/inf and anything beyond
    ``max_range_m``), angle_min and angle_increment (radians)."""
    r = np.asarray(ranges_m, dtype=np.float64)
    idx, angle_min, increment = beam_indices(int(r.shape[0]), cfg)
    return _no_return_to_nan(r[idx], cfg.max_range_m), angle_min, increment


def _no_return_to_nan(r: NDArray[np.float64], max_range_m: float) -> NDArray[np.float32]:
    valid = np.isfinite(r) & (r > 0.0) & (r <= max_range_m)
    return np.where(valid, r, np.nan).astype(np.float32)


def telegram_to_scan(tel: S300Telegram, cfg: ScannerParams, *, robot: str, seq: int,
                     stamp: float) -> schema.Scan:
    """One telegram as a ``Scan`` message. A standby telegram (all readings 0x4004) has no returns."""
    idx, angle_min, increment = beam_indices(tel.n, cfg)
    ranges = _no_return_to_nan(tel.ranges_m[idx], cfg.max_range_m)
    if tel.standby:
        ranges[:] = np.nan
    return schema.Scan(robot=robot, seq=seq, stamp=float(stamp), ranges=ranges, angle_min=angle_min,
                       angle_increment=increment, range_max=float(cfg.max_range_m), flags=tel.flags[idx],
                       status=tel.status, scan_number=tel.scan, telegram=tel.telegram, source="s300")
