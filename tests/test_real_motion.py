"""Confirmed false tracks on a real moving robot (issue 20): the first 300 scans of ``mit-csail.clf.gz``
(a SICK LMS on a robot with odometry on every scan, driving and turning through offices, few people).
docs/evaluation.md, "False tracks on the moving real recordings", has what each confirmed false track was:
depth edges (wall ends, door frames) and thin furniture legs, seen mostly while the robot turns."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from common.config import FreeSpaceParams
from services.background.attenuation import bearing_margin_bins, observed_free
from services.eval.chain import Chain
from services.eval.run import source_params
from services.eval.sources import open_source
from tests.conftest import need_data, recording_steps

FRAMES = 300
TURNING_DEG_S = 10.0
BACKGROUND_FIX = ("background.free_space.stable_sigma_max_turn_deg=0.5", "background.free_space.bearing_margin_deg=1")
CONFIRMATION_FIX = ("background.pose_uncertainty.measured=true", "tracker.management.pose_error_sigmas=3")  # default
MEMORY_FIX = ("background.static_memory.enabled=true",)  # default
WITHOUT = ("background.pose_uncertainty.measured=false", "tracker.management.pose_error_sigmas=0",
           "background.static_memory.enabled=false",
           "classifier.clustering.min_object_beams=1")  # none of the fixes (one-beam clusters kept, too)


@functools.lru_cache(maxsize=4)
def _run(sets: tuple[str, ...]) -> tuple[dict[int, tuple[float, float]], float]:
    """Confirmed tracks of the first FRAMES scans → (the robot's mean turn rate from the track's birth to its
    confirmation in °/s, 0), and the moving beams a scan."""
    born: dict[int, tuple[float, float]] = {}
    confirmed: dict[int, tuple[float, float]] = {}
    moving = scans = 0
    heading = 0.0
    last = None
    for f, out in recording_steps("mit-csail.clf.gz", sets, FRAMES):
        scans += 1
        moving += int(np.asarray(out.moving.moving).sum())
        theta = float(out.moving.pose[2])
        heading += 0.0 if last is None else math.remainder(theta - last, 2 * math.pi)
        last = theta
        for tid, c in zip(out.tracks.ids, out.tracks.confirmed, strict=True):
            born.setdefault(int(tid), (f.stamp, heading))
            if c and int(tid) not in confirmed:
                t0, h0 = born[int(tid)]
                confirmed[int(tid)] = (math.degrees(abs(heading - h0)) / max(f.stamp - t0, 1e-9), 0.0)
    return confirmed, moving / scans


def test_observed_free_allows_a_bearing_margin_at_a_depth_edge() -> None:
    # a wall end at 2 m over bins 0–9, the far wall at 6 m beyond; a reading at 2 m on bin 10 (one bin past the
    # end, where the estimated rotation puts the end) was seen free by k-1 without a margin, not with one
    n, inc = 40, math.radians(0.5)
    bearings = -0.5 * n * inc + inc * np.arange(n)
    prev = np.where(np.arange(n) < 10, 2.0, 6.0)
    ranges = np.full(n, 6.0)
    ranges[10] = 2.0
    plain = observed_free(ranges, bearings, np.zeros(3), prev, bearings[0], inc, 0.4)
    margin = observed_free(ranges, bearings, np.zeros(3), prev, bearings[0], inc, 0.4, margin_bins=2)
    assert plain[10] and not margin[10]
    assert plain[20] == margin[20]  # far from the edge nothing changes (6 m is not nearer than 6 m − 0.4)
    cfg = FreeSpaceParams(bearing_margin_deg=1.0, bearing_margin_turn=0.5)
    assert bearing_margin_bins(cfg, 0.0, inc) == 2
    assert bearing_margin_bins(cfg, math.radians(4.0), inc) == 6  # 1° + 0.5 × 4° = 3° = 6 bins of 0.5°


@pytest.mark.parametrize("fix", [BACKGROUND_FIX, CONFIRMATION_FIX, MEMORY_FIX],
                         ids=["background", "confirmation", "static memory"])
def test_static_structure_seen_from_a_turning_robot_is_not_confirmed(fix: tuple[str, ...]) -> None:
    before, moving_before = _run(WITHOUT)
    after, moving_after = _run(WITHOUT + fix)
    turning_before = sum(rate >= TURNING_DEG_S for rate, _ in before.values())
    turning_after = sum(rate >= TURNING_DEG_S for rate, _ in after.values())
    print(f"{fix}: confirmed {len(before)} -> {len(after)}, while turning {turning_before} -> {turning_after}, "
          f"moving beams a scan {moving_before:.2f} -> {moving_after:.2f}")
    # measured: 9 (7 while turning) -> 3 (2) with the background fix, -> 2 (2) with the confirmation rule, -> 3 (3)
    # with the static memory; before
    # the registration's retry from the last motion (retry_from_velocity) 17 (14) -> 5 (4) and 5 (5)
    assert len(before) >= 8 and turning_before >= 6
    assert len(after) <= 4 and turning_after <= 3


def test_a_blind_constant_velocity_guess_has_no_measured_pose_error() -> None:
    # leigh_person_following (no odometry, ICP short of points in about half its scans): with the measured σ
    # (default) a frame whose motion is the damped last one carries σ unknown (zeros), so the confirmation
    # rule against pose error does not judge it; the constant-velocity model would give it 5 cm and more
    src = open_source(str(need_data("leigh_person_following_outdoor_1.npz")), robot="t", max_frames=150)

    def sigmas(sets: tuple[str, ...]) -> tuple[list[float], list[float]]:
        chain = Chain("t", source_params(src, sets=sets), through_wire=False)
        blind, icp = [], []
        for f in src.frames:
            out = chain.step(f.scan, f.odom)
            if out is not None and out.moving.seq > 0:
                (icp if out.moving.icp_used else blind).append(float(np.max(out.moving.pose_sigma)))
        return blind, icp

    # one-beam clusters kept: dropped (the default), fewer false tracks are verified, their bins not frozen, and
    # ICP has the points it lacked in all but one of these scans, so that there is no blind frame to look at
    kept = ("classifier.clustering.min_object_beams=1",)
    blind, icp = sigmas(kept)
    assert len(blind) >= 20 and max(blind) == 0.0
    assert len(icp) >= 20 and min(icp) >= 0.01  # the ICP model's floor, or what the frame measured
    blind_model, _ = sigmas((*kept, "background.pose_uncertainty.measured=false"))
    assert len(blind_model) >= 20 and min(blind_model) >= 0.05
