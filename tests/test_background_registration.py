"""Frame-to-frame registration with kiss-icp on real scans (mit-csail.clf.gz): a known rigid offset is
recovered within 2 cm and 0.5°, a poor match falls back to the initial guess and says so."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.config import RegistrationParams
from common.geometry import compose, matrix_to_pose, pose_to_matrix, relative
from services.background.attenuation import beam_bearings, returns_mask
from services.background.registration import FrameRegistration
from tests.conftest import need_data


def _mit_scans():
    from services.driver.recordings import read_recording

    return read_recording(need_data("mit-csail.clf.gz")).scans


def _points(rec) -> np.ndarray:
    r = np.asarray(rec.ranges, dtype=float)
    ok = returns_mask(r, 9.6)
    a = beam_bearings(r.shape[0], rec.angle_min, rec.angle_increment)[ok]
    return np.stack([r[ok] * np.cos(a), r[ok] * np.sin(a)], axis=-1)


def _in_current_frame(points_prev: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Points of the previous frame as seen from a laser whose pose in that frame is ``delta``."""
    c, s = math.cos(delta[2]), math.sin(delta[2])
    return (points_prev - delta[:2]) @ np.array([[c, -s], [s, c]])


@pytest.fixture(scope="module")
def scans():
    return _mit_scans()


def test_pose_matrix_round_trip():
    p = np.array([0.3, -1.2, 2.9])
    np.testing.assert_allclose(matrix_to_pose(pose_to_matrix(p)), p, atol=1e-12)


@pytest.mark.parametrize("index", [200, 900, 1500])
def test_known_offset_recovered_within_2cm_and_half_degree(scans, index: int):
    prev = _points(scans[index])
    true = np.array([0.15, -0.08, math.radians(3.0)])
    cur = _in_current_frame(prev, true)
    reg = FrameRegistration()
    reg.set_reference(prev)
    guess = compose(true, np.array([0.05, -0.04, math.radians(1.5)]))  # odometry 6 cm and 1.5° off
    res = reg.register(cur, guess)
    assert res.icp_used and not res.fallback
    err = relative(true, res.delta)
    assert math.hypot(err[0], err[1]) < 0.02
    assert abs(math.degrees(err[2])) < 0.5
    assert res.inliers > 0.95 and res.residual < 0.01


def test_known_offset_on_a_resampled_scan(scans):
    """The same scene seen from the offset pose as a real scanner would sample it (eq. 3 re-binning with
    occlusion), plus 1 cm range noise: different points, same recovered motion."""
    from services.background.attenuation import propagate_background, rebin_by_bearing

    rec = scans[700]
    r = np.asarray(rec.ranges, dtype=float)
    n = r.shape[0]
    ok = returns_mask(r, 9.6)
    b = beam_bearings(n, rec.angle_min, rec.angle_increment)
    true = np.array([0.10, 0.05, math.radians(-2.0)])
    moved = propagate_background(r[ok], b[ok], true)
    seen, _ = rebin_by_bearing(moved, n, rec.angle_min, rec.angle_increment, connect_m=0.3)
    seen = seen + np.random.default_rng(5).normal(0.0, 0.01, n)
    sel = np.isfinite(seen)
    cur = np.stack([seen[sel] * np.cos(b[sel]), seen[sel] * np.sin(b[sel])], axis=-1)
    reg = FrameRegistration()
    reg.set_reference(_points(rec))
    res = reg.register(cur, np.zeros(3))
    assert res.icp_used
    err = relative(true, res.delta)
    assert math.hypot(err[0], err[1]) < 0.02 and abs(math.degrees(err[2])) < 0.5


def test_two_consecutive_real_scans_of_a_standing_robot(scans):
    # the log starts with the robot at rest (identical odometry): the true motion is zero
    assert np.allclose(scans[0].odom, scans[1].odom)
    reg = FrameRegistration()
    reg.set_reference(_points(scans[0]))
    res = reg.register(_points(scans[1]), relative(scans[0].odom, scans[1].odom))
    assert res.icp_used
    assert math.hypot(res.delta[0], res.delta[1]) < 0.02 and abs(math.degrees(res.delta[2])) < 0.5


def test_consecutive_driving_scans_agree_with_odometry(scans):
    """Over a stretch of driving, ICP changes the odometry motion by centimetres, not decimetres."""
    reg = FrameRegistration()
    reg.set_reference(_points(scans[300]))
    corrections = []
    for k in range(301, 341):
        guess = relative(scans[k - 1].odom, scans[k].odom)
        res = reg.register(_points(scans[k]), guess)
        if res.icp_used:
            c = relative(guess, res.delta)
            corrections.append(math.hypot(c[0], c[1]))
    assert len(corrections) >= 35
    assert float(np.median(corrections)) < 0.05


def test_poor_match_falls_back_to_the_guess(scans):
    reg = FrameRegistration()
    reg.set_reference(_points(scans[200]))
    rng = np.random.default_rng(1)
    junk = rng.uniform(-8.0, 8.0, size=(300, 2))
    guess = np.array([0.1, 0.0, 0.01])
    res = reg.register(junk, guess)
    assert res.fallback and not res.icp_used
    np.testing.assert_array_equal(res.delta, guess)
    assert res.inliers < 0.5 and res.reason


def test_too_few_points_fall_back(scans):
    reg = FrameRegistration()
    reg.set_reference(_points(scans[200])[:10])
    res = reg.register(_points(scans[201]), np.zeros(3))
    assert res.fallback and res.reason == "too_few_points"


def test_icp_disabled_passes_the_guess_through(scans):
    reg = FrameRegistration(RegistrationParams(enabled=False))
    reg.set_reference(_points(scans[200]))
    guess = np.array([0.2, 0.1, 0.05])
    res = reg.register(_points(scans[201]), guess)
    assert not res.icp_used and not res.fallback
    np.testing.assert_array_equal(res.delta, guess)


def _standing_robot_without_odometry(static_only_without_odometry: bool) -> tuple[int, float]:
    """tamu_example2 (a standing robot, 512 beams over 180°, 5.6 m, no odometry: ICP alone; people walk past
    it) through the in-process chain (the tracker's verified targets feed back to the background): the
    moving beams on beams 333–425 (a wall at 2.1–2.6 m whose range stays within 2 cm over the whole
    recording) and the sum of |Δθ| the background estimates (truly 0)."""
    from common.config import Params
    from services.driver.recordings import read_recording, record_to_scan
    from services.eval.chain import Chain

    rec = read_recording(need_data("tamu_example2.npz"))
    chain = Chain("r", Params.model_validate(
        {"background": {"registration": {"static_only_without_odometry": static_only_without_odometry}}}),
        through_wire=False)
    on_wall, turned = 0, 0.0
    for k, s in enumerate(rec.scans):
        out = chain.step(record_to_scan(s, robot="r", seq=k))
        assert out is not None
        on_wall += int(out.moving.moving[333:426].sum())
        turned += abs(float(chain.background._last_delta[2]))
    return on_wall, math.degrees(turned)


def test_people_walking_past_a_standing_robot_do_not_drag_its_registration():
    """Without odometry ICP alone holds the registration, and the people in both scans drag it: the
    standing robot "turns" and its wall moves. With the verified targets left out of the registration,
    a fourteenth of the wall's moving beams remain."""
    wall_all, turned_all = _standing_robot_without_odometry(False)
    wall_static, turned_static = _standing_robot_without_odometry(True)
    assert wall_all >= 3000, wall_all  # 6167
    assert wall_static * 5 < wall_all, (wall_static, wall_all)  # 444
    assert turned_static < 0.7 * turned_all, (turned_static, turned_all)  # 63° against 117°


def test_guess_inliers_from_the_icp_distances_equal_a_query_of_every_point() -> None:
    """``_guess_inliers`` looks up only the points the triangle inequality does not decide: its fraction is
    the straightforward one (every point moved by the guess and looked up, ``_inlier_stats``), on random
    surfaces, noise and motions from equal to far apart, with some points placed at the bound at the guess."""
    rng = np.random.default_rng(21)
    bound = RegistrationParams().inlier_distance_m
    fractions, near_bound, skipped = [], 0, 0
    for case in range(300):
        t = rng.uniform(0.0, 1.0, 300)
        corner = rng.uniform(-5.0, 5.0, 2)
        ref = np.concatenate([corner + np.stack([6.0 * t, 0.0 * t], 1), corner + np.stack([0.0 * t, 4.0 * t], 1)])
        reg = FrameRegistration()
        reg.set_reference(ref)
        pts = ref[rng.integers(0, ref.shape[0], 200)] + rng.normal(0.0, rng.choice([0.005, 0.03, 0.2]), (200, 2))
        icp = rng.normal(0.0, 0.05, 3)
        guess = icp + rng.normal(0.0, rng.choice([0.0, 1e-4, 0.01, 0.3]), 3) * np.array([1.0, 1.0, 0.2])
        if case % 3 == 0:  # 20 points at the bound (± rounding) from the wall x = corner_x, at the guess
            wall = ref[300:][(t > 0.15) & (t < 0.85)][:20]  # beside points of the wall, none nearer
            target = wall - np.stack([bound + rng.choice([-1e-12, 0.0, 1e-12], wall.shape[0]), 0.0 * wall[:, 0]], 1)
            c, s = math.cos(guess[2]), math.sin(guess[2])
            pts[rng.choice(200, wall.shape[0], replace=False)] = (target - guess[:2]) @ np.array([[c, -s], [s, c]])
            d_guess = reg._distances(pts @ np.array([[c, s], [-s, c]]) + guess[:2])
            near_bound += int(np.count_nonzero(np.abs(d_guess - bound) < 1e-9))
        c, s = math.cos(icp[2]), math.sin(icp[2])
        moved = pts @ np.array([[c, s], [-s, c]]) + icp[:2]
        d = reg._distances(moved)
        looked_up: list[int] = []
        reg._distances = lambda q, f=reg._distances, n=looked_up: n.append(q.shape[0]) or f(q)  # type: ignore[method-assign]
        fraction = reg._guess_inliers(pts, guess, moved, d)
        del reg._distances
        assert fraction == reg._inlier_stats(pts, guess)[0][0]
        fractions.append(fraction)
        skipped += 200 - sum(looked_up)
    assert near_bound > 500 and min(fractions) < 0.5 < max(fractions) == 1.0
    assert skipped > 300 * 200 * 0.2  # the lookups it saves


def _overlap_with_previous(frames: list[tuple[object, object]]) -> list[tuple[bool, float]]:
    """Per scan after the first: whether ICP registered it, and the fraction of its points within 0.1 m of the
    previous scan's at the poses the background gave them."""
    from scipy.spatial import cKDTree

    out = []
    for (f0, o0), (f1, o1) in zip(frames[:-1], frames[1:], strict=True):
        d = relative(np.asarray(o0.moving.pose), np.asarray(o1.moving.pose))
        c, s = math.cos(d[2]), math.sin(d[2])
        near, _ = cKDTree(_points(f0.scan)).query(_points(f1.scan) @ np.array([[c, s], [-s, c]]) + d[:2])
        out.append((bool(o1.moving.icp_used), float(np.mean(near < 0.1))))
    return out


def test_a_turn_the_odometry_lumps_into_one_scan_is_registered_from_the_last_motion() -> None:
    """mit-csail's first 200 scans: in fast turns the log's odometry now and then puts two scans' turn into
    one (−46° where the scans say −22°). ICP from it corrects by more than ``max_correction_deg`` and falls
    back to that odometry motion, and the scan overlaps its predecessor by a third or less. Once more from
    the last motion (``retry_from_velocity``), ICP passes its checks there and every scan overlaps the one
    before by more than half."""
    from tests.conftest import recording_steps

    runs = {retry: _overlap_with_previous(list(recording_steps(
        "mit-csail.clf.gz", (f"background.registration.retry_from_velocity={str(retry).lower()}",), 200)))
        for retry in (False, True)}
    fallen = [ov for icp, ov in runs[False] if not icp]
    assert len(fallen) >= 4 and max(fallen) < 0.5  # measured 6 fallbacks, overlaps 0.09-0.36
    assert all(icp for icp, _ in runs[True])
    assert min(ov for _, ov in runs[True]) > 0.7  # measured 0.81


def test_densify_equals_the_interpolation_segment_by_segment() -> None:
    """densify's extra points (gathered by take) against the same interpolation written segment by segment in
    Python floats (p_i + k/(e_i + 1) · (p_{i+1} − p_i), k = 1 … e_i), bit for bit, on random scans with gaps."""
    from services.background.registration import densify

    rng = np.random.default_rng(19)
    for _ in range(100):
        m = int(rng.integers(0, 80))
        pts = np.cumsum(rng.normal(0.0, 0.1, (m, 2)) * rng.choice([0.2, 1.0, 8.0], (m, 1)), axis=0)
        got = densify(pts, 0.5, 0.03)
        extra = []
        for a, b in zip(pts[:-1].tolist(), pts[1:].tolist(), strict=False):
            dx, dy = b[0] - a[0], b[1] - a[1]
            gap = float(np.hypot(dx, dy))
            e = max(int(np.ceil(gap / 0.03)) - 1, 0) if gap < 0.5 else 0
            extra += [[a[0] + (k / (e + 1.0)) * dx, a[1] + (k / (e + 1.0)) * dy] for k in range(1, e + 1)]
        want = np.concatenate([pts, np.array(extra).reshape(-1, 2)]) if extra else pts
        assert got.tobytes() == np.asarray(want, dtype=float).reshape(-1, 2).tobytes()
