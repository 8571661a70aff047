"""Recorded sources (issue 3): the npz format, CARMEN logs, odometry, and clean errors on bad input."""

from __future__ import annotations

import gzip
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import schema
from services.driver import recordings
from services.driver.recordings import RecordingError, read_recording
from tests.conftest import need_data


def test_mit_csail_carmen_log() -> None:
    rec = read_recording(need_data("mit-csail.clf.gz"))
    assert len(rec.scans) == 1988 and rec.has_odom
    s0 = rec.scans[0]
    assert s0.ranges.dtype == np.float32 and s0.ranges.shape == (361,)
    assert math.isclose(s0.angle_min, -math.pi / 2) and math.isclose(s0.angle_increment, math.radians(0.5))
    assert s0.stamp == pytest.approx(1134864629.895182)
    assert s0.odom is not None
    np.testing.assert_allclose(s0.odom, np.array([576.536523, 0.106594, -2.255213]))
    assert np.isnan(s0.ranges[24])  # 81.91: the SICK's "no return"
    assert s0.ranges[0] == np.float32(1.40)
    stamps = np.array([s.stamp for s in rec.scans])
    assert np.all(np.diff(stamps) > 0)
    assert [s.index for s in rec.scans] == list(range(1988))


def test_npz_with_negative_increment_is_kept_as_stored() -> None:
    rec = read_recording(need_data("mir_legs_test_front.npz"))
    assert len(rec.scans) == 737 and not rec.has_odom
    s = rec.scans[0]
    assert s.ranges.shape == (541,)
    assert s.angle_min == pytest.approx(2.356194496154785) and s.angle_increment < 0
    assert set(rec.labels) == {"annotated_scan", "legs_scan_index", "legs_xy"}
    assert int(rec.labels["annotated_scan"].sum()) == 496
    raw = np.load(need_data("mir_legs_test_front.npz"))["ranges"]
    np.testing.assert_array_equal(np.isnan(s.ranges), ~np.isfinite(raw[0]) | (raw[0] <= 0))


def test_npz_people_count_label() -> None:
    rec = read_recording(need_data("tamu_example2.npz"))
    assert int(rec.labels["gt_unique_people"]) == 3


def _write_npz(path: Path, **extra: np.ndarray) -> None:
    n = 5
    base: dict[str, Any] = {"ranges": np.full((n, 4), 2.0, np.float32), "angle_min": np.float64(-0.5),
            "angle_increment": np.float64(0.25), "range_min": np.float64(0.0), "range_max": np.float64(8.0),
            "frame_id": np.str_("laser"), "stamp": np.arange(n) * 0.1 + 10.0, "bag_time": np.arange(n) * 0.1}
    base.update(extra)
    np.savez(path, **base)


def test_npz_odometry_is_interpolated_across_pi_and_composed_with_the_mounting(tmp_path: Path) -> None:
    # the base turns from +170° to −170° (through 180°) while moving along x; the laser sits 0.5 m ahead
    odom_t = np.array([9.9, 10.1, 10.3])
    odom = np.array([[0.0, 0.0, math.radians(170), 1.0, 0.2],
                     [0.2, 0.0, math.radians(-170), 1.0, 0.2],
                     [0.4, 0.0, math.radians(-150), 1.0, 0.4]])
    p = tmp_path / "odom.npz"
    _write_npz(p, odom_stamp=odom_t, odom_x_y_yaw_v_w=odom, base_to_laser_x_y_yaw=np.array([0.5, 0.0, 0.0]))
    rec = read_recording(p)
    s = rec.scans[0]  # stamp 10.0: halfway between the first two odometry samples
    yaw = math.pi  # the short way from 170° to −170°, not 0°
    assert s.odom is not None
    np.testing.assert_allclose(s.odom, [0.1 + 0.5 * math.cos(yaw), 0.5 * math.sin(yaw), -math.pi], atol=1e-9)
    assert rec.scans[2].odom is not None
    np.testing.assert_allclose(rec.scans[2].odom[2], math.radians(-160))  # stamp 10.2
    assert rec.scans[2].velocity == pytest.approx((1.0, 0.3))
    scan = recordings.record_to_scan(s, robot="r", seq=1)
    assert scan.odom is not None and np.array_equal(scan.odom, s.odom)
    odom_msg = recordings.record_to_odom(s, robot="r", seq=1)
    assert odom_msg is not None and odom_msg.stamp == scan.stamp == pytest.approx(10.0)
    schema.decode(schema.encode(scan), schema.Scan)
    schema.decode(schema.encode(odom_msg), schema.Odom)


def test_record_to_scan_without_odometry(tmp_path: Path) -> None:
    p = tmp_path / "plain.npz"
    _write_npz(p)
    rec = read_recording(p)
    scan = recordings.record_to_scan(rec.scans[2], robot="r", seq=2)
    assert scan.odom is None and scan.seq == 2 and scan.stamp == pytest.approx(10.2)
    assert recordings.record_to_odom(rec.scans[2], robot="r", seq=0) is None
    assert scan.range_max == 8.0 and scan.angle_increment == 0.25


def test_carmen_robotlaser1_rawlaser1_and_odom_lines(tmp_path: Path) -> None:
    r = " ".join(["1.5"] * 181)
    lines = [
        "# a comment",
        "ODOM 0.0 0.0 0.0 0.5 0.1 0.0 100.0 host 0.0",
        "ODOM 1.0 0.0 0.0 0.5 0.1 0.0 102.0 host 2.0",
        # type start fov res max acc rem n [r] m [rem] laser pose, robot pose, tv rv fwd side turn, stamp
        f"ROBOTLASER1 0 -1.5708 3.1416 0.017453 81.9 0.01 0 181 {r} 0 1.0 2.0 0.3 0.9 2.0 0.3 0.4 0.05 "
        "0.5 0.3 0.0 100.5 host 0.5",
        f"RAWLASER1 0 -1.5708 3.1416 0.017453 1.0 0.01 0 181 {r} 0 101.0 host 1.0",
        "SYNC whatever",
    ]
    p = tmp_path / "log.log.gz"
    with gzip.open(p, "wt") as f:
        f.write("\n".join(lines) + "\n")
    rec = read_recording(p)
    assert len(rec.scans) == 2
    robot, raw = rec.scans
    assert robot.odom is not None and np.allclose(robot.odom, [1.0, 2.0, 0.3])
    assert robot.velocity == pytest.approx((0.4, 0.05))
    assert robot.angle_increment == pytest.approx(0.017453) and robot.stamp == 100.5
    assert raw.odom is not None and np.allclose(raw.odom, [0.5, 0.0, 0.0])  # ODOM interpolated to 101.0
    assert np.isnan(raw.ranges).all()  # 1.5 m readings beyond this laser's 1.0 m maximum
    assert np.all(robot.ranges == np.float32(1.5))


@pytest.mark.parametrize(("name", "content", "message"), [
    ("x.txt", b"", "unknown recording type"),
    ("missing.npz", None, "no such file"),
    ("bad.npz", b"not a zip", "not a readable npz"),
    ("empty.clf", b"# nothing\n", "no FLASER"),
    ("short.clf", b"FLASER 361 1.0 2.0\n", "short.clf:1: malformed FLASER"),
    ("text.clf", b"FLASER 3 a b c 0 0 0 0 0 0 1.0 h 0\n", "malformed FLASER"),
    ("count.clf", b"FLASER -4 0 0 0 0 0 0 1 h 0\n", "implausible number"),
    ("bad.clf.gz", b"\x1f\x8b\x08\x00garbage", "cannot read"),
    ("rem.clf", b"RAWLASER1 0 -1.5708 3.1416 1.5708 8.0 0.01 0 3 1 1 1 -2 101.0 h 1.0\n",
     "rem.clf:1: .*negative remission"),
    ("raw.clf", b"RAWLASER1 0 -1.5708 3.1416 1.5708 8.0 0.01 0 3 1 1 1 2 0.5 0.5\n", "missing timestamp after"),
    ("robot.clf", b"ROBOTLASER1 0 -1.5708 3.1416 1.5708 8.0 0.01 0 3 1 1 1 0 1 2 0.3 h 1.0\n",
     "missing poses or timestamp after"),
])
def test_bad_input_raises_recording_error(tmp_path: Path, name: str, content: bytes | None, message: str) -> None:
    p = tmp_path / name
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(RecordingError, match=message):
        read_recording(p)


def test_npz_missing_or_malformed_arrays(tmp_path: Path) -> None:
    p = tmp_path / "noranges.npz"
    np.savez(p, angle_min=np.float64(0), angle_increment=np.float64(0.1))
    with pytest.raises(RecordingError, match="missing array 'ranges'"):
        read_recording(p)
    p = tmp_path / "flat.npz"
    np.savez(p, ranges=np.ones(10, np.float32), angle_min=np.float64(0), angle_increment=np.float64(0.1))
    with pytest.raises(RecordingError, match="ranges must be"):
        read_recording(p)
    p = tmp_path / "odom.npz"
    _write_npz(p, odom_stamp=np.arange(3.0), odom_x_y_yaw_v_w=np.zeros((3, 4)))
    with pytest.raises(RecordingError, match="odom_x_y_yaw_v_w"):
        read_recording(p)
    p = tmp_path / "obj.npz"
    np.savez(p, ranges=np.array([[1, "a"]], dtype=object), angle_min=np.float64(0),
             angle_increment=np.float64(0.1))
    with pytest.raises(RecordingError):
        read_recording(p)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(st.lists(st.sampled_from(["FLASER", "ROBOTLASER1", "RAWLASER1", "ODOM", "3", "361", "1.5", "nan", "-2",
                                 "x", "81.91", "#", "\n", "0", "1e400"]), max_size=60))
def test_arbitrary_carmen_text_raises_only_recording_error(tmp_path_factory: pytest.TempPathFactory,
                                                           tokens: list[str]) -> None:
    p = tmp_path_factory.mktemp("carmen") / "fuzz.clf"
    p.write_text(" ".join(tokens))
    try:
        rec = read_recording(p)
    except RecordingError:
        return
    assert rec.scans and all(s.ranges.dtype == np.float32 for s in rec.scans)


@settings(max_examples=50, deadline=None, derandomize=True)
@given(st.binary(max_size=600))
def test_arbitrary_bytes_as_npz_raise_only_recording_error(tmp_path_factory: pytest.TempPathFactory,
                                                           data: bytes) -> None:
    p = tmp_path_factory.mktemp("npz") / "fuzz.npz"
    p.write_bytes(b"PK\x03\x04" + data)
    with pytest.raises(RecordingError):
        read_recording(p)
