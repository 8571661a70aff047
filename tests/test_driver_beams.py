"""Beam selection and mounting (issue 3): the paper's central 180°, 9.6 m, offsets and upside-down."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common import schema
from common.config import ScannerParams
from common.geometry import beam_angles
from services.driver import beams, s300


def test_central_slice_of_the_s300_is_the_361_central_beams() -> None:
    sl = beams.central_slice(541, 270.0, 180.0)
    assert (sl.start, sl.stop) == (90, 451)
    assert len(range(541)[sl]) == 361


@pytest.mark.parametrize(("n", "scanner_fov", "fov", "expected"), [
    (361, 180.0, 180.0, (0, 361)),     # already 180°: everything
    (381, 190.0, 180.0, (10, 371)),    # S3000 at 0.5°
    (761, 190.0, 180.0, (20, 741)),    # S3000 at 0.25°
    (541, 270.0, 270.0, (0, 541)),
    (541, 270.0, 90.0, (180, 361)),
    (541, 270.0, 400.0, (0, 541)),     # wider than the scanner: all of it
])
def test_central_slice_other_geometries(n: int, scanner_fov: float, fov: float, expected: tuple[int, int]) -> None:
    sl = beams.central_slice(n, scanner_fov, fov)
    assert (sl.start, sl.stop) == expected


def test_select_beams_angles_and_no_return() -> None:
    r = np.full(541, 5.0)
    r[90] = 0.0          # no echo (0 cm)
    r[91] = 9.6          # exactly the limit: kept
    r[92] = 9.61         # beyond 9.6 m: no return
    r[93] = np.nan
    r[94] = np.inf
    r[0] = 1.0           # outside the central 180°: not published
    ranges, angle_min, inc = beams.select_beams(r, ScannerParams())
    assert ranges.dtype == np.float32 and ranges.shape == (361,)
    assert math.isclose(angle_min, -math.pi / 2) and math.isclose(inc, math.radians(0.5))
    assert np.isnan(ranges[[0, 2, 3, 4]]).all()
    assert ranges[1] == np.float32(9.6)
    assert np.all(ranges[5:] == 5.0)
    assert int(np.isnan(ranges).sum()) == 4


def test_select_beams_configurable_max_range_and_fov() -> None:
    r = np.linspace(0.5, 20.0, 541)
    ranges, angle_min, inc = beams.select_beams(r, ScannerParams(fov_deg=270.0, max_range_m=30.0))
    assert ranges.shape == (541,) and not np.isnan(ranges).any()
    assert math.isclose(angle_min, -math.radians(135.0))


def _angles_of_finite(ranges: np.ndarray, angle_min: float, inc: float) -> np.ndarray:
    return beam_angles(len(ranges), angle_min, inc)[np.isfinite(ranges)]


def test_upside_down_mirrors_the_scan_and_keeps_a_positive_increment() -> None:
    r = np.full(541, np.nan)
    r[90 + 60] = 2.0  # a point at −60° in the scanner's own frame (to its right)
    up, a0, inc = beams.select_beams(r, ScannerParams())
    down, b0, inc2 = beams.select_beams(r, ScannerParams(upside_down=True))
    assert inc2 == inc > 0
    assert math.isclose(float(_angles_of_finite(up, a0, inc)[0]), math.radians(-60.0))
    # mounted upside down, the scanner's right is the robot's left
    assert math.isclose(float(_angles_of_finite(down, b0, inc2)[0]), math.radians(60.0))
    np.testing.assert_array_equal(down, up[::-1])


def test_mount_yaw_rotates_every_beam() -> None:
    r = np.full(541, 3.0)
    _, a0, _ = beams.select_beams(r, ScannerParams())
    _, a1, _ = beams.select_beams(r, ScannerParams(mount_yaw_deg=180.0))
    assert math.isclose(a1 - a0, math.pi)


def test_laser_pose_on_base() -> None:
    pose = beams.laser_pose_on_base(ScannerParams(mount_x_m=0.3, mount_y_m=-0.1, mount_yaw_deg=90.0))
    np.testing.assert_allclose(pose, [0.3, -0.1, math.pi / 2])


def test_telegram_to_scan_fills_the_message() -> None:
    words = np.full(541, 250, np.uint16)  # 2.5 m
    words[0:90] = 100
    words[100] = 0x2000 | 123  # reflector at 1.23 m
    words[101] = 0x4000 | 980  # 9.8 m in the warning field: beyond 9.6 m
    tel, = s300.decode_bytes(s300.encode_telegram(words, scan=77, telegram=5, status=3))[0]
    scan = beams.telegram_to_scan(tel, ScannerParams(), robot="r1", seq=4, stamp=6.16)
    assert (scan.robot, scan.seq, scan.stamp, scan.scan_number, scan.telegram, scan.status) == (
        "r1", 4, 6.16, 77, 5, 3)
    assert scan.ranges.shape == (361,) and scan.flags is not None and scan.flags.shape == (361,)
    assert scan.ranges[10] == np.float32(1.23) and scan.flags[10] == 1
    assert np.isnan(scan.ranges[11]) and scan.flags[11] == 2
    assert scan.range_max == pytest.approx(9.6)
    assert int(np.isnan(scan.ranges).sum()) == 1
    decoded = schema.decode(schema.encode(scan), schema.Scan)  # valid on the wire
    assert schema.messages_equal(decoded, scan)


def test_standby_telegram_publishes_no_returns() -> None:
    tel, = s300.decode_bytes(s300.encode_telegram(np.full(541, 0x4004, np.uint16)))[0]
    scan = beams.telegram_to_scan(tel, ScannerParams(), robot="r", seq=0, stamp=0.0)
    assert np.isnan(scan.ranges).all()
