"""Augmented scenarios (issue 19 §1): targets ray-cast into real recordings. Occlusion beam by beam, truth exact
in the laser frame, paths through walls refused, byte-for-byte determinism, the recording's own traffic, and the
scenario keys of a recording world. Real recordings from ../shared/data, cut short with duration_s."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from common.geometry import inverse, relative, transform_points
from services.driver.recordings import read_recording
from services.eval.sources import open_source
from services.sim.augment import UNKNOWN_BEAM, inject_targets, scans_within
from services.sim.recording_world import (
    RegistrationConfig,
    beam_background,
    register_trajectory,
    scan_points,
    traffic_mask,
)
from services.sim.scenario import ScenarioError, load_scenario, parse_scenario
from services.sim.world import Targets
from tests.conftest import need_data


def _scenario(tmp_path: Path, recording: Path, world: str, targets: str, *, duration: float = 3.0,
              seed: int = 1) -> Path:
    p = tmp_path / "aug.toml"
    p.write_text(f'name = "aug"\nduration_s = {duration}\nseed = {seed}\n[world]\nrecording = "{recording}"\n'
                 f"{world}\n{targets}\n")
    return p


def _circle_ranges(angles: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Range along each beam (laser frame) to a circle, worked out on its own: the beam at bearing a hits
    when its perpendicular distance d·|sin(a − φ)| is below r, at d·cos(a − φ) − √(r² − d² sin²(a − φ))."""
    d = float(np.hypot(*centre))
    off = angles - math.atan2(centre[1], centre[0])
    perp = d * np.abs(np.sin(off))
    out = np.full(len(angles), np.inf)
    hit = (perp < radius) & (np.cos(off) > 0)
    out[hit] = d * np.cos(off[hit]) - np.sqrt(radius**2 - perp[hit] ** 2)
    return out


# --------------------------------------------------------------------------- occlusion and truth


def test_inject_takes_the_nearer_range_beam_by_beam() -> None:
    real = np.array([2.0, 2.0, np.nan, 3.0, 1.0, 5.0], np.float32)
    target = np.array([1.5, np.inf, 4.0, 3.5, 0.8, 12.0])
    owner = np.array([1, -1, 2, 1, 3, 1], np.int32)
    out, hit = inject_targets(real, target, owner, range_max=10.0)
    # nearer target / no target / no real return / real nearer / target nearer / target beyond range_max
    np.testing.assert_array_equal(out, np.array([1.5, 2.0, 4.0, 3.0, 0.8, 5.0], np.float32))
    np.testing.assert_array_equal(hit, [1, 0, 2, 0, 3, 0])
    out, hit = inject_targets(np.array([np.nan], np.float32), np.array([np.inf]), np.array([-1], np.int32), 10.0)
    assert np.isnan(out[0]) and hit[0] == -1


@pytest.mark.parametrize(("name", "stand_at"), [("corridor_2008_robotlaser1.npz", (3.0, 0.4)),
                                                ("mir_legs_test_front.npz", (3.0, 2.6))])  # negative increment
def test_injected_person_occludes_the_real_background_exactly(tmp_path: Path, name: str,
                                                               stand_at: tuple[float, float]) -> None:
    rec_path = need_data(name)
    src_path = _scenario(tmp_path, rec_path, "pose = [0.0, 0.0, 0.0]\nrange_sigma_m = 0.0",
                         f'[[targets]]\nkind = "person"\nwaypoints = [[{stand_at[0]}, {stand_at[1]}], '
                         f"[{stand_at[0] + 1.0}, {stand_at[1]}]]\nspeed_mps = 0.8\n")
    src = open_source(str(src_path), robot="t")
    rec = read_recording(rec_path)
    scans = scans_within(rec.scans, 3.0)
    sc = load_scenario(src_path)
    targets = Targets(sc.targets)
    covered_any = 0
    for f, s in zip(src.frames, scans, strict=True):
        angles = s.angle_min + s.angle_increment * np.arange(len(s.ranges))
        _, shapes = targets.at(s.stamp - scans[0].stamp)
        # each leg on its own, by the closed form; the person's range is the nearer leg
        legs = np.min([_circle_ranges(angles, c[:2], c[2]) for c in shapes.circles], axis=0)
        covered = np.isfinite(legs) & (legs <= s.range_max)
        real = s.ranges.astype(float)
        out = f.scan.ranges
        expect = np.where(np.isfinite(real), np.minimum(real, legs), legs)
        np.testing.assert_allclose(out[covered], expect[covered], rtol=0, atol=1e-5)
        # the other beams are exactly as recorded (bit for bit, no return included)
        np.testing.assert_array_equal(out[~covered].view(np.uint32), s.ranges[~covered].view(np.uint32))
        takes = covered & ~(real <= legs)
        np.testing.assert_array_equal(f.beam_hit == 1, takes)
        covered_any += int(takes.sum())
    assert covered_any > 4 * len(scans)  # the person is in view all along, on several beams a scan


def test_truth_is_exact_in_the_laser_frame_of_a_moving_robot(tmp_path: Path) -> None:
    """A disc of radius r: every beam that hits it ends at distance r from its true centre, put into the
    laser frame of that scan through the registered pose (leigh_negative_2: a robot driving, ICP alone)."""
    rec_path = need_data("leigh_negative_2_left_scan.npz")
    src_path = _scenario(tmp_path, rec_path, "range_sigma_m = 0.0",
                         '[[targets]]\nkind = "disc"\nradius = 0.25\nwaypoints = [[1.2, 0.6], [4.0, 0.2]]\n'
                         "speed_mps = 1.0\n", duration=6.0)
    src = open_source(str(src_path), robot="t")
    hits = 0
    poses = np.array([f.true_pose for f in src.frames])
    assert np.ptp(poses[:, 1]) > 0.3  # the robot moves in this part of the file
    for f in src.frames:
        on = np.flatnonzero(f.beam_hit == 1)
        if not len(on):
            continue
        centre = transform_points(inverse(f.true_pose), f.targets.xy[f.targets.ids == 1])[0]
        a = f.scan.angle_min + f.scan.angle_increment * on
        ends = np.stack([f.scan.ranges[on] * np.cos(a), f.scan.ranges[on] * np.sin(a)], axis=1)
        np.testing.assert_allclose(np.hypot(*(ends - centre).T), 0.25, atol=2e-5)
        hits += len(on)
    assert hits > 100


def _overlap(points: list[np.ndarray], poses: np.ndarray) -> np.ndarray:
    """Per scan after the first: the fraction of its points within 0.1 m of the previous scan's, placed with
    the registered poses."""
    out = []
    for k in range(1, len(points)):
        d = relative(poses[k - 1], poses[k])
        c, s = math.cos(d[2]), math.sin(d[2])
        near, _ = cKDTree(points[k - 1]).query(points[k] @ np.array([[c, s], [-s, c]]) + d[:2])
        out.append(np.mean(near < 0.1))
    return np.array(out)


def test_the_offline_trajectory_follows_fast_turns_where_the_odometry_guess_is_off() -> None:
    """mit-csail's first 200 scans (fast turns at 4.7 Hz, where the log's odometry puts a turn a scan early):
    aligned to the local map from the odometry guess, some consecutive scans overlap by a third; aligned to
    the previous scan first, nearly every scan overlaps the one before by more than half."""
    rec = read_recording(need_data("mit-csail.clf.gz"), None)
    scans = rec.scans[:200]
    points = [scan_points(np.asarray(s.ranges, np.float32), s.angle_min, s.angle_increment,
                          np.ones(len(s.ranges), bool)) for s in scans]
    stamps = np.array([s.stamp for s in scans])
    odom = np.array([s.odom for s in scans])
    overlap = {f2f: _overlap(points, register_trajectory(points, stamps, odom, config=RegistrationConfig(
        frame_to_frame=f2f)).poses) for f2f in (False, True)}
    assert (overlap[False] < 0.5).sum() >= 12  # measured 17 of 199
    assert (overlap[True] < 0.5).sum() <= 6  # measured 4
    assert np.percentile(overlap[True], 5) > 0.7 > np.percentile(overlap[False], 5)  # measured 0.837, 0.264


def test_a_path_through_a_wall_is_refused(tmp_path: Path) -> None:
    rec_path = need_data("corridor_2008_robotlaser1.npz")
    through = _scenario(tmp_path, rec_path, "pose = [0.0, 0.0, 0.0]",
                        '[[targets]]\nwaypoints = [[4.0, 0.2], [6.0, 0.2], [6.0, 4.0]]\n')
    with pytest.raises(ScenarioError, match=r"aug\.toml: targets\[0\]\.waypoints\[1\]→\[2\]: the person's path "
                                            r"\(6, 0\.2\) → \(6, 4\) runs into occupied cells"):
        open_source(str(through), robot="t")
    unseen = _scenario(tmp_path, rec_path, "pose = [0.0, 0.0, 0.0]",
                       '[[targets]]\nwaypoints = [[2.0, 0.0]]\n[[targets]]\nkind = "disc"\n'
                       "waypoints = [[-3.0, 0.0], [-3.0, 1.0]]\n")
    with pytest.raises(ScenarioError, match=r"targets\[1\]\.waypoints\[0\]→\[1\]: the disc's path .* leaves the "
                                            r"space the recording observed"):
        open_source(str(unseen), robot="t")


def test_same_seed_same_scans_byte_for_byte(tmp_path: Path) -> None:
    rec_path = need_data("leigh_negative_2_left_scan.npz")
    targets = ('[[targets]]\nwaypoints = [[1.2, 0.8], [4.0, 0.3]]\n[[targets]]\nkind = "robot"\n'
               "waypoints = [[0.8, -4.5], [2.5, -3.9]]\nspeed_mps = 0.4\n")

    def scans(seed: int) -> list[bytes]:
        p = _scenario(tmp_path, rec_path, "", targets, seed=seed, duration=6.0)
        return [f.scan.ranges.tobytes() + f.beam_hit.tobytes() for f in open_source(str(p), robot="t").frames]

    a, b, c = scans(4), scans(4), scans(5)
    assert a == b
    assert a != c  # the seed draws the range noise of the target beams


# --------------------------------------------------------------------------- the recording's own traffic


def test_traffic_removed_or_kept_as_unknown(tmp_path: Path) -> None:
    rec_path = need_data("corridor_2008_robotlaser1.npz")
    removed = open_source(str(_scenario(tmp_path, rec_path, 'pose = [0.0, 0.0, 0.0]\ntraffic = "remove"', "")),
                          robot="t")
    kept = open_source(str(_scenario(tmp_path, rec_path, 'pose = [0.0, 0.0, 0.0]\ntraffic = "keep"', "")),
                       robot="t")
    rec = read_recording(rec_path)
    raw = np.stack([s.ranges for s in rec.scans])
    background = beam_background(raw)  # over the whole file
    n = len(removed.frames)
    ranges_removed = np.stack([f.scan.ranges for f in removed.frames])
    ranges_kept = np.stack([f.scan.ranges for f in kept.frames])
    moving_raw = traffic_mask(raw[:n], background)
    assert moving_raw.sum() > 5 * n  # there is traffic in these 3 s
    np.testing.assert_array_equal(ranges_kept.view(np.uint32), raw[:n].view(np.uint32))  # nothing injected
    # removed: traffic readings replaced by background readings of the same beam, the rest untouched
    assert traffic_mask(ranges_removed, background).sum() < 0.05 * moving_raw.sum()
    np.testing.assert_array_equal(ranges_removed[~moving_raw], raw[:n][~moving_raw])
    assert all((f.beam_hit != UNKNOWN_BEAM).all() for f in removed.frames)
    # kept: the traffic beams are not scored, and its people are "unknown" targets
    hit = np.stack([f.beam_hit for f in kept.frames])
    assert (hit == UNKNOWN_BEAM).sum() > 0.8 * moving_raw.sum()
    kinds = [k for f in kept.frames for k in f.targets.kinds]
    assert kinds.count("unknown") >= 0.8 * n and set(kinds) == {"unknown"}


# --------------------------------------------------------------------------- the [world] keys


def test_recording_world_keys(tmp_path: Path) -> None:
    rec_path = need_data("tamu_example3.npz")
    (tmp_path / "sub").mkdir()
    rel = Path("..") / rec_path.relative_to(rec_path.parents[1])  # ../data/tamu_example3.npz
    # a relative path is looked up in the scenario's folder first: put a folder "data" beside "sub"
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / rec_path.name).symlink_to(rec_path)
    p = tmp_path / "sub" / "a.toml"
    p.write_text(f'[world]\nrecording = "{rel.as_posix()}"\npose = [1.0, 2.0, 90.0]\n')
    sc = load_scenario(p)
    assert Path(sc.world.recording) == (tmp_path / "data" / rec_path.name).resolve()
    assert sc.world.pose == (1.0, 2.0, 90.0) and sc.world.traffic == "keep" and sc.duration_s == 1e6
    bad = {
        "[scanner]\nrate_hz = 10\n": "[scanner]: a recording world takes the scanner from the recording",
        "[observer]\nstart = [0, 0, 0]\n": "[observer]: a recording world takes the observer",
        "walls = [[0, 0, 1, 0]]\n": "[world] walls: a recording is the whole static world",
        'traffic = "remove"\n': '[world] traffic: "remove" needs a stationary scanner',
        'traffic = "gone"\n': "[world] traffic: unknown value 'gone'",
        "range_sigma_m = -1\n": "[world] range_sigma_m: value -1 must be ≥ 0",
    }
    for extra, message in bad.items():
        text = f'[world]\nrecording = "{rec_path}"\n{extra}'  # a table after [world] ends it
        with pytest.raises(ScenarioError, match=message.replace("[", r"\[").replace("]", r"\]")):
            parse_scenario(text, source="s.toml")
    with pytest.raises(ScenarioError, match=r"s\.toml: \[world\] recording: no such file 'nope\.npz' \(looked in"):
        parse_scenario('[world]\nrecording = "nope.npz"\n', source="s.toml", base_dir=tmp_path)
    with pytest.raises(ScenarioError, match=r"\[world\] recording: 'x\.txt' is not a recording"):
        parse_scenario('[world]\nrecording = "x.txt"\n', source="s.toml")
    with pytest.raises(ScenarioError, match=r"\[world\] pose: applies only to a recording world"):
        parse_scenario("[world]\npose = [0, 0, 0]\n", source="s.toml")
