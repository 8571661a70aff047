"""The beams of a scan measured over its sweep (services/background/deskew.py, ``scanner.deskew``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common import schema
from common.config import Params
from common.geometry import relative
from services.background.attenuation import beam_bearings, moving_points, propagate_background
from services.background.deskew import beam_ages, beam_poses, beam_time_s, bin_motion
from services.background.pipeline import BackgroundStage
from services.driver.beams import beam_indices
from tests.test_sim_effects import ranges_of, scans

# test_sim_effects' S300 turning on the spot at 45°/s between two thin pillars 1 m to its right and left,
# all 541 beams used (the first measured 60 ms before the last)
TURNING = ("duration_s = 1.2\nseed = 1\n[scanner]\nrange_sigma_m = 0\nfov_deg = 270\n"
           "[effects]\ntime_skew = {}\n"
           "[world]\nboxes = [[0, -1, 0.06, 0.06, 0], [0, 1, 0.06, 0.06, 0]]\n"
           "walls = [[-6, -6, 6, -6], [6, -6, 6, 6], [6, 6, -6, 6], [-6, 6, -6, -6]]\n"
           "[observer]\nwaypoints = [[-2.0, 0.1]]\nmax_turn_dps = 45\n")
INC = math.radians(0.5)
ANGLE_MIN = -math.radians(135.0)


def test_beam_ages_and_poses_spread_the_frame_motion_back_from_the_last_beam() -> None:
    assert beam_time_s(INC, 12.5) == pytest.approx(0.08 / 720)
    tau = beam_ages(5, 0.01, 0.08)
    assert tau == pytest.approx([0.04, 0.03, 0.02, 0.01, 0.0])
    assert beam_ages(5, 0.03, 0.08)[0] == pytest.approx(0.08)  # never more than the frame
    delta = np.array([0.04, 0.0, math.radians(3.6)])
    q = beam_poses(delta, 0.08, tau)
    assert q[-1] == pytest.approx(np.zeros(3))
    assert q[:, 2] == pytest.approx(-np.array([0.5, 0.375, 0.25, 0.125, 0.0]) * math.radians(3.6))
    assert q[0] == pytest.approx(relative(delta, 0.5 * delta), abs=1e-4)  # half-way along the step


def test_eq2_moves_each_bin_with_its_own_motion_only_where_the_velocity_changed() -> None:
    tau = beam_ages(4, 0.02, 0.08)  # 60, 40, 20, 0 ms
    delta = np.array([0.0, 0.0, math.radians(3.6)])
    same = bin_motion(delta, 0.08, delta, 0.08, tau)
    assert same == pytest.approx(np.tile(delta, (4, 1)))
    # the robot starts turning: the first bin was measured 60 ms earlier, 3/4 of it still before the turn
    start = bin_motion(delta, 0.08, np.zeros(3), 0.08, tau)
    assert start[:, 2] == pytest.approx(math.radians(3.6) * np.array([0.25, 0.5, 0.75, 1.0]))
    # and eq. 2 with one motion per bin is eq. 2 with each bin's motion
    r = np.array([2.0, 3.0, 4.0, 5.0])
    b = beam_bearings(4, -0.1, 0.05)
    per_bin = propagate_background(r, b, start)
    for j in range(4):
        assert per_bin[j] == pytest.approx(propagate_background(r[j:j + 1], b[j:j + 1], start[j])[0])


def test_a_target_seen_while_turning_is_placed_from_the_pose_of_its_own_beams() -> None:
    sim, frames = scans(TURNING.format("true"))
    k = 4  # turning at the full 45°/s: 3.6° per scan
    r = ranges_of(sim, frames[k])
    n = r.shape[0]
    pose, delta = frames[k].true_pose, relative(frames[k - 1].true_pose, frames[k].true_pose)
    pillar = np.nan_to_num(r, nan=99.0) < 1.2
    right = pillar & (np.arange(n) < n // 2)  # measured 46 ms before the last beam
    b = beam_bearings(n, ANGLE_MIN, INC)
    at_once, _ = moving_points(r, b, right, pose)
    own, _ = moving_points(r, b, right, pose, beam_poses(delta, 0.08, beam_ages(n, beam_time_s(INC, 12.5), 0.08)))
    truth = np.array([0.0, -1.0])  # the pillar's centre; its near face is 3 cm nearer the laser
    off_at_once = np.hypot(*(at_once.mean(axis=0) - truth))
    off_own = np.hypot(*(own.mean(axis=0) - truth))
    assert off_at_once > 0.05 and off_own < 0.04, (off_at_once, off_own)  # 0.04 m of 2.7° at 1 m, and 0.03


def test_upside_down_beams_are_aged_in_the_order_they_were_measured() -> None:
    """``scanner.upside_down``: the driver publishes the 361 central readings of 541 in reverse, so published
    beam 0 is reading 450, the last measured, and beam 360 (reading 90) was measured 40 ms before it. The ages
    the background gives the beams are those of their readings, upside down or not (before: the ages of the
    upright scan, 40 ms wrong at both ends)."""
    for upside in (False, True):
        params = Params().with_overrides({"scanner.upside_down": upside, "scanner.deskew": True})
        idx, angle_min, inc = beam_indices(541, params.scanner)
        true = (idx.max() - idx) * beam_time_s(inc, 12.5)  # reading k is measured k beam times after reading 0
        assert true[-1 if upside else 0] == pytest.approx(0.040)
        stage = BackgroundStage(params)
        stage._dt = 0.08  # a previous scan one period before
        scan = schema.Scan(robot="r", seq=1, stamp=0.08, ranges=np.ones(idx.size, np.float32), angle_min=angle_min,
                           angle_increment=inc, range_max=30.0)
        timing = stage._timing(scan, idx.size)
        assert timing is not None
        assert np.abs(timing[1] - true).max() < 1e-12, (upside, timing[1][[0, -1]])
