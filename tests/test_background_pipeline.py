"""The background stage (schema messages in and out): a synthetic room with a known robot path, bad input,
odometry pairing, the occlusion freeze from Verified, and the figures measured on real recordings and the
static-world simulation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common import schema
from common.config import Params
from common.geometry import compose, relative, wrap_angle
from services.background.attenuation import beam_bearings
from services.background.pipeline import BackgroundStage
from tests.conftest import need_data

N, AMIN, INC = 361, -math.pi / 2, math.pi / 360
ROOM = (-2.0, 10.0, -3.0, 4.0)  # xmin, xmax, ymin, ymax
PILLARS = [(3.0, 2.0, 0.3), (6.0, -1.5, 0.4), (8.0, 2.5, 0.25)]
NO_ICP = Params().with_overrides({"background.registration.enabled": False})  # odometry alone


def cast(pose: np.ndarray, discs: list[tuple[float, float, float]], n: int = N, amin: float = AMIN,
         inc: float = INC, sigma: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
    """Ranges from laser ``pose`` inside ROOM with disc obstacles; beyond 9.6 m: no return (NaN)."""
    a = pose[2] + beam_bearings(n, amin, inc)
    dx, dy = np.cos(a), np.sin(a)
    x0, y0 = pose[0], pose[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(dx > 0, (ROOM[1] - x0) / dx, (ROOM[0] - x0) / dx)
        ty = np.where(dy > 0, (ROOM[3] - y0) / dy, (ROOM[2] - y0) / dy)
    t = np.fmin(np.where(tx > 0, tx, np.inf), np.where(ty > 0, ty, np.inf))
    for cx, cy, rad in discs:
        ox, oy = x0 - cx, y0 - cy
        b = dx * ox + dy * oy
        disc = b * b - (ox * ox + oy * oy - rad * rad)
        with np.errstate(invalid="ignore"):
            hit = -b - np.sqrt(disc)
        t = np.where((disc >= 0) & (hit > 0) & (hit < t), hit, t)
    if sigma and rng is not None:
        t = t + rng.normal(0.0, sigma, n)
    return np.where(t <= 9.6, t, np.nan).astype(np.float32)


def scan_msg(seq: int, ranges: np.ndarray, odom: np.ndarray | None = None, stamp: float | None = None,
             amin: float = AMIN, inc: float = INC) -> schema.Scan:
    return schema.Scan(robot="r", seq=seq, stamp=seq * 0.08 if stamp is None else stamp, ranges=ranges,
                       angle_min=amin, angle_increment=inc, range_max=9.6, odom=odom)


def odom_msg(seq: int, stamp: float, pose: np.ndarray) -> schema.Odom:
    return schema.Odom(robot="r", seq=seq, stamp=stamp, x=float(pose[0]), y=float(pose[1]),
                       theta=float(pose[2]))


def drive(stage: BackgroundStage, frames: int, *, person_from: int | None = None, scale: float = 1.0,
          seed: int = 4, verify: bool = False, jump: tuple[int, np.ndarray] | None = None
          ) -> tuple[list[schema.Moving], list[np.ndarray]]:
    """The robot drives a curve at 0.3 m/s, 12.5 Hz; odometry is ``scale`` times the true motion. With
    ``verify``, a stand-in tracker verifies the moving beams of each scan as one occluding target. With
    ``jump`` (k, offset), the odometry's frame jumps by ``offset`` from scan k on (a base restart)."""
    rng = np.random.default_rng(seed)
    true = np.array([0.0, 0.0, 0.0])
    odom = true.copy()
    out, truths = [], []
    for k in range(frames):
        if k:
            step = np.array([0.024, 0.0, math.radians(0.6)])
            true = compose(true, step)
            odom = compose(odom, np.array([step[0] * scale, 0.0, step[2]]))
        discs = list(PILLARS)
        if person_from is not None and k >= person_from:
            discs.append((4.5, -0.5 + 0.05 * (k - person_from), 0.15))
        reported = compose(jump[1], odom) if jump is not None and k >= jump[0] else odom
        out.append(stage.on_scan(scan_msg(k, cast(true, discs, sigma=0.01, rng=rng), odom=reported)))
        truths.append(true)
        b = out[-1].beams
        if verify and b.size:
            stage.on_verified(schema.Verified(robot="r", seq=k, stamp=out[-1].stamp, scan_seq=k,
                                              clusters=np.zeros(1, np.int32), track_ids=np.ones(1, np.int32),
                                              occluded=np.array([[b.min(), b.max()]], np.int32)))
    return out, truths


# --------------------------------------------------------------------------- behaviour


def test_first_scan_initialises_the_map_and_nothing_moves():
    m = BackgroundStage().on_scan(scan_msg(0, cast(np.zeros(3), PILLARS)))
    assert m.diagnostics["reset"] == "first_scan" and not m.moving.any()
    assert m.points.shape == (0, 2) and m.beams.shape == (0,)
    assert m.scan_seq == 0 and m.ranges.shape == (N,) and m.angle_increment == INC
    schema.decode(schema.encode(m), schema.Moving)  # a valid wire message


def test_static_room_while_driving_has_few_moving_beams():
    for icp in (True, False):
        moving, _ = drive(BackgroundStage(Params().with_overrides({"background.registration.enabled": icp})), 80)
        total = sum(int(m.moving.sum()) for m in moving)
        # measured 0.6 % (ICP) and 0.3 % (odometry alone, which is exact here), all at the pillars' edges
        assert total <= 0.01 * 80 * N, (icp, total)


def test_person_in_free_space_is_moving_in_absolute_coordinates():
    # verified by the (stand-in) tracker, so its bins keep their weights: it is never absorbed
    moving, truths = drive(BackgroundStage(), 40, person_from=20, verify=True)
    assert sum(int(m.moving.sum()) for m in moving[:20]) <= 0.01 * 20 * N
    seen = 0
    for k in range(21, 40):
        m = moving[k]
        centre = np.array([4.5, -0.5 + 0.05 * (k - 20)])
        # eq. 5 points are in the absolute (odometry) frame: on the person's front surface
        d = np.linalg.norm(m.points - centre, axis=1)
        seen += int((d < 0.35).sum() >= 3)
        assert np.all((d < 0.35) | (d > 1.0)), (k, d)  # nothing in between: the rest are pillar edges
        np.testing.assert_array_equal(np.flatnonzero(m.moving), m.beams)
    assert seen >= 17
    # unverified, it occupies the same bins long enough for their weights to fall to 1: absorbed (eq. 6)
    unverified, _ = drive(BackgroundStage(), 40, person_from=20)

    def on_person(k: int) -> int:
        centre = np.array([4.5, -0.5 + 0.05 * (k - 20)])
        return int((np.linalg.norm(unverified[k].points - centre, axis=1) < 0.35).sum())

    assert on_person(25) >= 3 and on_person(39) <= 2


def test_pose_is_odometry_corrected_by_icp():
    """Odometry that over-reports translation by 10 %: the ICP-corrected pose stays near the truth."""
    moving, truths = drive(BackgroundStage(), 60, scale=1.1)
    err = np.linalg.norm(moving[-1].pose[:2] - truths[-1][:2])
    odom_err = 0.1 * 0.024 * 59
    assert err < 0.4 * odom_err
    assert sum(m.icp_used for m in moving[1:]) >= 55
    # without ICP, Moving.pose is the odometry chain itself
    plain, _ = drive(BackgroundStage(NO_ICP), 60, scale=1.1)
    assert np.linalg.norm(plain[-1].pose[:2] - truths[-1][:2]) == pytest.approx(odom_err, rel=0.1)


def test_an_odometry_jump_is_not_taken_as_the_robots_motion():
    """The base restarts at scan 40 and its odometry frame jumps by (−3 m, 1 m, 29°): that step, faster than
    ``registration.odometry_max_speed_mps``, is registered as a scan without odometry (ICP from the last
    motion), and the scans after it see what they saw without the jump. With the bound off (and ICP's retry
    from the last motion off) the jump was the robot's motion for one scan: ICP's correction check fell back
    to it, and the room went moving."""
    offset = np.array([-3.0, 1.0, 0.5])

    def moving_after(params: Params, jump: tuple[int, np.ndarray] | None) -> tuple[int, int]:
        stage = BackgroundStage(params)
        moving, _ = drive(stage, 80, jump=jump)
        return sum(int(m.moving.sum()) for m in moving[40:]), stage.odometry_jumps

    off = {"background.registration.odometry_max_speed_mps": 0.0, "background.registration.odometry_max_turn_dps": 0.0}
    clean, _ = moving_after(Params(), None)
    bounded, jumps = moving_after(Params(), (40, offset))
    unbounded, _ = moving_after(Params().with_overrides(off | {"background.registration.retry_from_velocity": False}),
                                (40, offset))
    # without the bound, ICP's retry from the last motion (on by default) catches the jump as well
    retried, _ = moving_after(Params().with_overrides(off), (40, offset))
    assert jumps == 1
    assert bounded <= clean + 5, (bounded, clean)
    assert unbounded > 10 * max(clean, 10), (unbounded, clean)
    assert retried <= clean + 5, (retried, clean)


def test_nan_and_inf_ranges_are_no_return():
    stage = BackgroundStage()
    base = cast(np.zeros(3), PILLARS)
    stage.on_scan(scan_msg(0, base))
    bad = base.copy()
    bad[10:40] = np.nan
    bad[50:60] = np.inf
    bad[70:75] = -1.0
    for k in range(1, 5):
        m = stage.on_scan(scan_msg(k, bad))
        assert not m.moving.any()
        assert np.isnan(m.ranges[10:40]).all()  # the scan is passed on unchanged


def test_a_short_range_scanner_no_return_is_free_to_its_own_range_max():
    """A 5.6 m scanner (URG-04LX, the leigh recording) under the tree's default 9.6 m limit: a no return is free
    space to the scan's ``range_max``, so walls coming into range as the robot drives are not moving (with the
    tree's 9.6 m they were nearer than free-to-9.6 m: 13.99 of 15.0 moving beams a scan on gen-00019)."""
    stage = BackgroundStage(NO_ICP)
    moving = 0
    for k in range(40):  # straight at the far wall (x = 10 m) at 0.4 m/s, 10 Hz: it comes into range at frame 21
        pose = np.array([3.6 + 0.04 * k, 0.0, 0.0])
        r = cast(pose, [])
        r = np.where(r < 5.6, r, np.nan).astype(np.float32)
        m = stage.on_scan(schema.Scan(robot="r", seq=k, stamp=0.1 * k, ranges=r, angle_min=AMIN,
                                      angle_increment=INC, range_max=5.6, odom=pose))
        moving += int(m.moving.sum())
    assert moving == 0, moving
    assert stage.map is not None and stage.map.max_range_m == 5.6


def test_geometry_change_resets_the_map():
    stage = BackgroundStage()
    stage.on_scan(scan_msg(0, cast(np.zeros(3), PILLARS)))
    stage.on_scan(scan_msg(1, cast(np.zeros(3), PILLARS)))
    m = stage.on_scan(scan_msg(2, cast(np.zeros(3), PILLARS, n=541, amin=-3 * math.pi / 4), amin=-3 * math.pi / 4))
    assert m.diagnostics["reset"] == "geometry" and m.diagnostics["resets"] == 1 and not m.moving.any()
    assert m.moving.shape == (541,)
    m = stage.on_scan(scan_msg(3, cast(np.zeros(3), PILLARS + [(2.0, 0.0, 0.2)], n=541,
                                       amin=-3 * math.pi / 4), amin=-3 * math.pi / 4))
    assert m.diagnostics["reset"] == "" and m.moving.sum() >= 3  # the new map works at once


def test_unusable_geometry_is_passed_on_without_touching_the_map():
    stage = BackgroundStage()
    stage.on_scan(scan_msg(0, cast(np.zeros(3), PILLARS)))
    for bad in (scan_msg(1, np.full(1, 3.0, np.float32)), scan_msg(2, cast(np.zeros(3), PILLARS), inc=0.0),
                scan_msg(3, cast(np.zeros(3), PILLARS), inc=float("nan"))):
        m = stage.on_scan(bad)
        assert m is not None and m.diagnostics["skipped"] == "unusable_geometry" and not m.moving.any()
        schema.decode(schema.encode(m), schema.Moving)
    m = stage.on_scan(scan_msg(4, cast(np.zeros(3), PILLARS + [(2.0, 0.0, 0.2)])))
    assert m is not None
    assert m.diagnostics["reset"] == "" and m.moving.sum() >= 3  # the map survived


def test_negative_increment_geometry_works():
    amin, inc = math.pi / 2, -INC
    stage = BackgroundStage()
    for k in range(5):
        stage.on_scan(scan_msg(k, cast(np.zeros(3), PILLARS, amin=amin, inc=inc), amin=amin, inc=inc))
    m = stage.on_scan(scan_msg(5, cast(np.zeros(3), PILLARS + [(2.0, 1.0, 0.2)], amin=amin, inc=inc),
                               amin=amin, inc=inc))
    assert m.moving.sum() >= 3
    assert np.all(np.linalg.norm(m.points - [2.0, 1.0], axis=1) < 0.25)


def test_time_going_back_resets_the_map():
    stage = BackgroundStage()
    r = cast(np.zeros(3), PILLARS)
    for k in range(3):
        stage.on_scan(scan_msg(k, r, stamp=10.0 + k))
    m = stage.on_scan(scan_msg(3, cast(np.zeros(3), PILLARS + [(2.0, 0.0, 0.2)]), stamp=5.0))
    assert m.diagnostics["reset"] == "time_backwards" and not m.moving.any()
    assert stage.resets == 1


def test_odometry_sources_scan_buffer_interpolation_and_icp_only():
    stage = BackgroundStage()
    poses = [np.array([0.1 * k, 0.0, 0.0]) for k in range(6)]
    rs = [cast(p, PILLARS) for p in poses]
    assert stage.on_scan(scan_msg(0, rs[0], odom=poses[0], stamp=0.0)).diagnostics["odom_source"] == "odom"
    stage.on_odom(odom_msg(0, 0.1, poses[1]))
    assert stage.on_scan(scan_msg(1, rs[1], stamp=0.1)).diagnostics["odom_source"] == "odom"
    stage.on_odom(odom_msg(1, 0.15, np.array([0.15, 0.0, 0.0])))
    stage.on_odom(odom_msg(2, 0.25, np.array([0.25, 0.0, 0.0])))
    m = stage.on_scan(scan_msg(2, rs[2], stamp=0.2))
    assert m.diagnostics["odom_source"] == "interpolated" and m.diagnostics["guess"] == "odom"
    assert m.pose[0] == pytest.approx(0.2, abs=0.02)
    m = stage.on_scan(scan_msg(3, rs[3], stamp=0.5))  # odometry stopped 0.25 s ago (> extrapolate_s): ICP alone
    assert m.diagnostics["odom_source"] == "icp_only" and m.diagnostics["guess"] == "constant_velocity"
    assert m.pose[0] == pytest.approx(0.3, abs=0.03)
    assert stage.odom_sources == {"odom": 2, "interpolated": 1, "icp_only": 1}


def test_late_odometry_is_extrapolated_at_constant_velocity():
    """Odometry at 10 Hz, 50 ms late, for 12.5 Hz scans (gen- scenes: three quarters of the suite ran on ICP
    alone): with ``extrapolate_s`` a scan past the newest Odom takes the last two Odoms' motion carried on
    (here a constant twist: 0.5 m/s while turning at 20°/s), without it ICP alone."""
    from common.config import OdometryParams
    from services.background.pipeline import OdometryBuffer

    v, w = 0.5, math.radians(20.0)

    def pose(t: float) -> np.ndarray:  # the arc of a constant twist from the origin
        return np.array([v / w * math.sin(w * t), v / w * (1.0 - math.cos(w * t)), w * t])

    on, off = OdometryBuffer(OdometryParams(extrapolate_s=0.2)), OdometryBuffer(OdometryParams(extrapolate_s=0.0))
    for k in range(5):
        on.add(0.1 * k, pose(0.1 * k))
        off.add(0.1 * k, pose(0.1 * k))
    got, how = on.pose_at(0.45)
    assert how == "extrapolated"
    np.testing.assert_allclose(got, pose(0.45), atol=1e-3)  # first order in the twist: 0.05 s past
    assert off.pose_at(0.45) == (None, "icp_only")
    assert on.pose_at(0.65)[1] == "icp_only"  # 0.25 s past the newest: too far to carry on
    assert on.pose_at(0.25)[1] == "interpolated"  # inside the record nothing changes


def test_verified_occlusion_freezes_weights_on_the_next_scan():
    # freeze_hold_frames=1: the freeze of eq. 6 as printed, on the next scan only
    stage = BackgroundStage(NO_ICP.with_overrides({"background.verified.freeze_hold_frames": 1}))  # bins map one to one
    base = cast(np.zeros(3), PILLARS)
    for k in range(4):
        stage.on_scan(scan_msg(k, base))
    person = cast(np.zeros(3), PILLARS + [(2.0, 0.0, 0.25)])
    m = stage.on_scan(scan_msg(4, person))
    span = np.array([[int(m.beams.min()), int(m.beams.max())]], np.int32)
    assert stage.map is not None
    inner = slice(span[0, 0] + 1, span[0, 1])  # the edge bins may take a neighbour's weight in eq. 3
    w_before = stage.map.weight[inner].copy()
    # a Verified for an older scan is ignored; the one for scan 4 freezes the span on scan 5
    stage.on_verified(schema.Verified(robot="r", seq=0, stamp=0.0, scan_seq=3, clusters=np.zeros(1, np.int32),
                                      track_ids=np.zeros(1, np.int32), occluded=span))
    stage.on_verified(schema.Verified(robot="r", seq=1, stamp=0.0, scan_seq=4, clusters=np.zeros(1, np.int32),
                                      track_ids=np.zeros(1, np.int32), occluded=span))
    m5 = stage.on_scan(scan_msg(5, person))
    assert m5.diagnostics["frozen"] == span[0, 1] - span[0, 0] + 1
    np.testing.assert_array_equal(stage.map.weight[inner], w_before)
    m6 = stage.on_scan(scan_msg(6, person))  # no Verified for scan 5: weights fall again
    assert m6.diagnostics["frozen"] == 0
    assert np.all(stage.map.weight[inner] == w_before - 1)


def test_verified_occlusion_holds_for_freeze_hold_frames_and_follows_the_heading():
    """One Verified for scan 4 freezes scans 5, 6, 7 with freeze_hold_frames=3, then weights fall; the span is
    a bearing, so when the observer turns by 2 beams the frozen bins move by 2 beams the other way."""
    stage = BackgroundStage(NO_ICP.with_overrides({"background.verified.freeze_hold_frames": 3}))
    base = cast(np.zeros(3), PILLARS)
    for k in range(5):
        stage.on_scan(scan_msg(k, base, odom=np.zeros(3)))
    span = np.array([[100, 110]], np.int32)
    stage.on_verified(schema.Verified(robot="r", seq=0, stamp=0.0, scan_seq=4, clusters=np.zeros(1, np.int32),
                                      track_ids=np.zeros(1, np.int32), occluded=span))
    frozen = []
    for k in range(5, 9):
        turned = np.array([0.0, 0.0, 2 * INC if k >= 7 else 0.0])
        m = stage.on_scan(scan_msg(k, cast(turned, PILLARS), odom=turned))
        frozen.append(m.diagnostics["frozen"])
        if k == 7:
            first = int(np.flatnonzero(stage.map is not None and _last_frozen(stage, N))[0])
            assert first == span[0, 0] - 2  # the target's bearing is 2 beams lower in the turned scan
    assert frozen == [11, 11, 11, 0]


def _last_frozen(stage: BackgroundStage, n: int) -> np.ndarray:
    """The frozen mask the stage would use for its next scan at its present heading (for the test above)."""
    stage._last_seq = stage._last_seq - 1 if stage._last_seq is not None else None  # the scan just taken
    mask = stage._frozen_mask(n, float(stage.pose[2]))
    stage._last_seq = stage._last_seq + 1 if stage._last_seq is not None else None
    return np.zeros(n, bool) if mask is None else mask


# --------------------------------------------------------------------------- measured on real data


def _run_recording(path: str, limit: int | None = None,
                   params: Params | None = None) -> list[schema.Moving]:
    from services.driver.recordings import read_recording, record_to_scan

    rec = read_recording(path)
    stage = BackgroundStage(params)
    return [stage.on_scan(record_to_scan(s, robot="r", seq=i)) for i, s in enumerate(rec.scans[:limit])]


def test_mit_csail_moving_points_per_frame():
    """A real robot with odometry and few people: eq. 4 with ICP marks few beams moving, and the recession
    cue adds at most about one beam a scan of static structure (measured 9.66 → 10.55; docstring of
    attenuation.py, "Receding targets")."""
    path = str(need_data("mit-csail.clf.gz"))
    eq4_only = Params().with_overrides({"background.recession.threshold_m": math.inf})
    eq4 = _run_recording(path, limit=500, params=eq4_only)
    out = _run_recording(path, limit=500)
    eq4_frame = np.array([m.beams.shape[0] for m in eq4])
    per_frame = np.array([m.beams.shape[0] for m in out])
    print(f"mit-csail: {eq4_frame.mean():.2f} moving points/frame (median {np.median(eq4_frame):.0f}) by eq. 4, "
          f"{per_frame.mean():.2f} with the recession cue; ICP fallbacks {sum(m.icp_fallback for m in out)}")
    assert {m.diagnostics["odom_source"] for m in out} == {"odom"}
    assert eq4_frame.mean() < 10.0 and np.median(eq4_frame) <= 5
    assert 0.0 < per_frame.mean() - eq4_frame.mean() < 1.5
    assert sum(m.icp_used for m in out) > 0.9 * len(out)


def test_corridor_people_come_out_as_moving():
    out = _run_recording(str(need_data("corridor_2008_robotlaser1.npz")))
    with_cluster = 0
    for m in out:
        b = m.beams
        runs = np.split(b, np.flatnonzero(np.diff(b) > 1) + 1) if b.size else []
        with_cluster += any(len(x) >= 3 for x in runs)
    frac = with_cluster / len(out)
    print(f"corridor: {frac:.1%} of scans have a moving cluster of >= 3 beams "
          f"({np.mean([m.beams.shape[0] for m in out]):.1f} moving points/frame)")
    assert frac > 0.6  # people are in 93 % of the scans


def test_static_world_simulation_false_moving_rate():
    simulator = pytest.importorskip("services.sim.simulator")
    from services.driver.beams import central_slice
    from services.sim.scenario import load_scenario

    path = "services/sim/scenarios/static.toml"
    sim = simulator.Simulator(load_scenario(path), telegrams=False)
    fov = central_slice(sim.n_span, 270.0, sim.scenario.scanner.fov_deg)
    stage = BackgroundStage()
    static = false = 0
    for frame in sim.frames():
        if frame.index >= 300:
            break
        words = frame.words[fov].astype(np.float64)
        ranges = np.where(words == simulator.NO_RETURN, np.nan, words / 100.0).astype(np.float32)
        stage.on_odom(schema.Odom(robot="r", seq=frame.index, stamp=frame.stamp, x=float(frame.odom[0]),
                                  y=float(frame.odom[1]), theta=float(wrap_angle(frame.odom[2]))))
        m = stage.on_scan(schema.Scan(robot="r", seq=frame.index, stamp=frame.stamp, ranges=ranges,
                                      angle_min=float(sim.angles[fov][0]), angle_increment=sim.angle_increment,
                                      range_max=9.6))
        hits_static = frame.beam_hit == 0
        static += int(hits_static.sum())
        false += int((m.moving & hits_static).sum())
    rate = false / static
    print(f"static world: {rate:.4%} of static-world beams marked moving")
    assert rate <= 0.005


def test_relative_is_inverse_of_compose():  # the pose algebra the stage relies on
    a, b = np.array([1.0, 2.0, 0.3]), np.array([-0.5, 0.2, -1.0])
    np.testing.assert_allclose(relative(a, compose(a, b)), b, atol=1e-12)


def test_a_verified_target_that_travelled_keeps_its_free_range_through_a_lost_track():
    """The last free range through the stage (``Verified.travelled``): a person stands at (2, 0), verified for
    20 scans, then no Verified for 100 scans (8 s, its track lost). With ``free_range_frames = 125`` and a
    track that travelled 2 m its beams are still moving at the end; with 0.5 m of travel (below
    ``free_range_min_travel_m``, a false track on static structure hops within its extent) or with the
    option off (0: the default) it is absorbed, no beam moving after ~1.6 s."""
    base = cast(np.zeros(3), PILLARS)
    person = cast(np.zeros(3), PILLARS + [(2.0, 0.0, 0.25)])
    on_person = np.flatnonzero(np.isfinite(person) & ~(np.abs(person - base) <= 0.5))  # the wall is beyond 9.6 m
    out = {}
    for frames, travelled in ((125, 2.0), (125, 0.5), (0, 2.0)):
        stage = BackgroundStage(NO_ICP.with_overrides({"background.verified.free_range_frames": frames}))
        for k in range(4):
            stage.on_scan(scan_msg(k, base))
        for k in range(4, 24):
            m = stage.on_scan(scan_msg(k, person))
            span = np.array([[int(m.beams.min()) - 1, int(m.beams.max()) + 1]], np.int32)
            stage.on_verified(schema.Verified(robot="r", seq=k, stamp=m.stamp, scan_seq=k,
                                              clusters=np.zeros(1, np.int32), track_ids=np.ones(1, np.int32),
                                              occluded=span, travelled=np.array([travelled], np.float32)))
        inner = on_person[2:-2]  # an edge beam may keep a neighbour's weight in eq. 3
        counts = [int(stage.on_scan(scan_msg(k, person)).moving[inner].sum()) for k in range(24, 124)]
        out[(frames, travelled)] = counts
    n = on_person.size - 4
    assert n >= 10
    assert out[(125, 2.0)] == [n] * 100
    for key in ((125, 0.5), (0, 2.0)):
        assert out[key][:5] == [n] * 5 and out[key][30:] == [0] * 70


def _pose_at_searchsorted(buf, stamp: float):  # type: ignore[no-untyped-def]
    """OdometryBuffer.pose_at as it read the stamps before: np.searchsorted on their array, numpy scalars."""
    from services.background.pipeline import EXTRAPOLATION_BASELINE_S

    if math.isfinite(stamp):
        buf._paired = stamp
    if not buf._stamps:
        return None, "icp_only"
    t = np.asarray(buf._stamps)
    i = int(np.searchsorted(t, stamp))
    for j in (i - 1, i):
        if 0 <= j < len(t) and abs(t[j] - stamp) <= buf.config.match_s:
            return buf._poses[j].copy(), "odom"
    if 0 < i < len(t) and t[i] - t[i - 1] <= buf.config.max_gap_s:
        a, b = buf._poses[i - 1], buf._poses[i]
        f = (stamp - t[i - 1]) / (t[i] - t[i - 1])
        dth = float(wrap_angle(b[2] - a[2]))
        return np.array([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]),
                         float(wrap_angle(a[2] + f * dth))]), "interpolated"
    if i < len(t) or not stamp - t[-1] <= buf.config.extrapolate_s:
        return None, "icp_only"
    j = max(int(np.searchsorted(t, t[-1] - EXTRAPOLATION_BASELINE_S, side="right")) - 1, 0)
    if not 0.0 < t[-1] - t[j] <= buf.config.max_gap_s:
        return None, "icp_only"
    f = (stamp - t[-1]) / (t[-1] - t[j])
    return compose(buf._poses[-1], f * relative(buf._poses[j], buf._poses[-1])), "extrapolated"


def test_pose_at_by_bisect_equals_the_searchsorted_form() -> None:
    """The odometry pose of a scan stamp, found by bisect on the stamps' list, against np.searchsorted on their
    array (the form before) on random odometry streams and stamps: exact hits, gaps, interpolation,
    extrapolation, before the first, NaN and ±inf, stamps as float32 too; the same pose bit for bit, the same
    way found."""
    from common.config import OdometryParams
    from services.background.pipeline import OdometryBuffer

    rng = np.random.default_rng(8)
    ways = set()
    for _ in range(40):
        buf = OdometryBuffer(OdometryParams(extrapolate_s=0.2, max_gap_s=0.3, match_s=0.002))
        stamps = np.cumsum(rng.choice([0.02, 0.02, 0.05, 0.4], 60)) + rng.uniform(0, 100)
        for s in stamps:
            buf.add(float(s), rng.normal(0.0, [5.0, 5.0, 3.0]))
        probes = np.concatenate([stamps[rng.integers(0, 60, 10)],  # exact hits
                                 stamps[rng.integers(0, 60, 10)] + rng.uniform(-0.03, 0.03, 10),
                                 stamps[-1] + rng.uniform(0.0, 0.3, 5), [stamps[0] - 1.0, np.nan, np.inf, -np.inf]])
        for stamp in [*probes.tolist(), *probes[:6].astype(np.float32)]:
            got, how = buf.pose_at(stamp)
            want, how_then = _pose_at_searchsorted(buf, stamp)
            assert how == how_then
            assert (got is None and want is None) or got.tobytes() == want.tobytes()
            ways.add(how)
    assert ways == {"odom", "interpolated", "extrapolated", "icp_only"}


def test_tracked_of_by_comparisons_equals_the_isin_form() -> None:
    """The static memory's tracked positions of a Verified: the sure kinds by one comparison each, against
    np.isin of (RESUMING, PROVED, LOST), on random kinds and travels (and absent kinds or travels)."""
    stage = BackgroundStage(Params().with_overrides({"background.static_memory.track_min_travel_m": 0.5}))
    rng = np.random.default_rng(31)
    for trial in range(200):
        k = int(rng.integers(0, 20))
        xy = rng.normal(size=(k, 2))
        kind = rng.integers(0, 5, k).astype(np.int8)
        travel = (rng.random(k) * rng.choice([0.5, 4.0], k)).astype(np.float32)  # some below the 0.5 m
        msg = schema.Verified(robot="r", seq=0, stamp=0.0, scan_seq=0, clusters=np.zeros(0, np.int32),
                              track_ids=np.zeros(0, np.int32), occluded=np.zeros((0, 2), np.int32),
                              tracked=xy, tracked_kind=None if trial % 7 == 0 else kind,
                              tracked_travelled=None if trial % 5 == 0 else travel)
        kinds = kind if trial % 7 else np.full(k, schema.TRACK_TENTATIVE, np.int8)
        travels = travel.astype(np.float64) if trial % 5 else np.zeros(k)
        sure = np.isin(kinds, (schema.TRACK_RESUMING, schema.TRACK_PROVED, schema.TRACK_LOST))
        want = xy[sure | (travels >= stage.config.static_memory.track_min_travel_m)]
        got = stage._tracked_of(msg)
        assert got is not None and got.tobytes() == want.tobytes()
