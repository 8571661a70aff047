"""Registration of sparse scans without odometry (issue 20): an outdoor Hokuyo (245 beams over 86°, 5.6 m) that
sees a few posts and bushes, and the σ of the frames where ICP does not hold.

- the local map (``background.registration.local_map_points``): the reference holds the scans before it until
  it has that many points, so a sparse reference no longer refuses ICP;
- the constant-velocity guess's σ fitted on the run (``background.pose_uncertainty.guess_min_frames``): a
  frame left on that guess carries a σ that is of the size of its true error.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from common.config import Params
from common.geometry import relative, wrap_angle
from services.background.pipeline import BackgroundStage
from tests.conftest import need_data

SCENARIOS = Path(__file__).resolve().parents[1] / "services" / "sim" / "scenarios"


@pytest.fixture(scope="module")
def leigh_outdoor():
    from services.driver.recordings import read_recording, record_to_scan

    recs = read_recording(need_data("leigh_person_following_outdoor_1.npz")).scans[:600]
    return [record_to_scan(r, robot="t", seq=k) for k, r in enumerate(recs)]


def _fallbacks(scans, sets: dict) -> int:
    stage = BackgroundStage(Params().with_overrides(sets))
    for s in scans:
        stage.on_scan(s)
    return stage.icp_fallbacks


def test_a_local_map_holds_icp_on_a_sparse_outdoor_scan(leigh_outdoor):
    """The first 600 scans of the outdoor recording (no odometry; the background stage alone, so nothing is
    left out of the registration): 164 fall back from ICP frame to frame, 110 against a local map of at
    least 150 points (the scans have 53 returns at the median)."""
    frame_to_frame = _fallbacks(leigh_outdoor, {})
    local_map = _fallbacks(leigh_outdoor, {"background.registration.local_map_points": 150})
    assert frame_to_frame >= 150
    assert local_map <= 0.75 * frame_to_frame


def _sparse_lab_frames():
    """augment_leigh_negative_2 (a real robot driving about a lab, 768 beams, ICP alone, true poses from the
    recording's offline registration) cut to an outdoor Hokuyo's scan: its middle 245 beams (86°), 5.6 m,
    45 % of the returns dropped at random (seeded)."""
    from services.eval.sources import open_source

    need_data("leigh_negative_2_left_scan.npz")
    src = open_source(str(SCENARIOS / "augment_leigh_negative_2.toml"), robot="t")
    rng = np.random.default_rng(7)
    out = []
    for f in src.frames:
        r = np.asarray(f.scan.ranges, np.float32)
        k0 = (r.shape[0] - 245) // 2
        r = r[k0:k0 + 245].copy()
        r[r > 5.6] = np.nan
        r[rng.random(245) < 0.45] = np.nan
        scan = dataclasses.replace(f.scan, ranges=r, angle_min=f.scan.angle_min + k0 * f.scan.angle_increment,
                                   range_max=5.6)
        out.append((scan, np.asarray(f.true_pose, float)))
    return out


def _fallback_errors(frames, sets: dict) -> tuple[list[tuple[float, float]], list[tuple[float, float]]]:
    """(true error of Δ_k, its σ) of every frame left on the constant-velocity guess: translation m, rotation rad."""
    stage = BackgroundStage(Params().with_overrides(sets))
    errors, sigmas = [], []
    prev = None
    for scan, true_pose in frames:
        m = stage.on_scan(scan)
        if prev is not None and m.icp_fallback:
            est, true = relative(prev[0], np.asarray(m.pose)), relative(prev[1], true_pose)
            errors.append((math.hypot(est[0] - true[0], est[1] - true[1]), abs(float(wrap_angle(est[2] - true[2])))))
            sigmas.append((float(m.pose_sigma[0]), float(m.pose_sigma[1])))
        prev = (np.asarray(m.pose), true_pose)
    return errors, sigmas


def test_a_constant_velocity_frame_carries_a_sigma_of_the_size_of_its_error():
    """On the lab recording cut to an outdoor scan (47 frames fall back), the σ fitted on the run's ICP frames
    is close to the true error of the frames left on the guess: median error / σ 0.77 (translation) and 1.25
    (rotation); without the fit those frames carry no σ and the tracker cannot judge them."""
    frames = _sparse_lab_frames()
    errors, sigmas = _fallback_errors(frames, {})
    assert len(errors) >= 30 and not np.any(sigmas)  # the default: no σ
    errors, sigmas = _fallback_errors(frames, {"background.pose_uncertainty.guess_min_frames": 10})
    e, s = np.asarray(errors), np.asarray(sigmas)
    assert np.all(s > 0)
    ratio = np.median(e / s, axis=0)
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio


def _fast_icp_frames(scans, sets: dict, speed_mps: float) -> tuple[int, int]:
    """Frames whose accepted ICP motion is faster than ``speed_mps``, and frames refused as implausible."""
    stage = BackgroundStage(Params().with_overrides(sets))
    prev = None
    fast = refused = 0
    for s in scans:
        m = stage.on_scan(s)
        if prev is not None and m.icp_used:
            d = np.asarray(m.pose) - prev[0]
            fast += math.hypot(d[0], d[1]) > speed_mps * (s.stamp - prev[1])
        refused += m.diagnostics.get("icp_reason") == "implausible"
        prev = (np.asarray(m.pose), s.stamp)
    return fast, refused


def test_without_odometry_an_icp_motion_faster_than_the_robot_falls_back(leigh_outdoor):
    """The first 600 outdoor scans (a robot following a walking person): 88 accepted ICP motions are faster than
    2 m/s; with ``registration.max_speed_mps = 2`` none is, and those ICP results fall back as implausible."""
    fast, refused = _fast_icp_frames(leigh_outdoor, {}, 2.0)
    assert fast >= 50 and refused == 0
    fast, refused = _fast_icp_frames(leigh_outdoor, {"background.registration.max_speed_mps": 2.0}, 2.0)
    assert fast == 0 and refused >= 30
