"""Veiling points (mixed pixels) before background attenuation: services/background/scan_filters.py."""

from __future__ import annotations

import math

import numpy as np

from common import schema
from common.config import Params
from services.background.pipeline import BackgroundStage
from services.background.scan_filters import attached_returns, veiling_points

INC = math.radians(0.5)


def test_a_wall_seen_head_on_has_no_veiling_point() -> None:
    # a wall 4 m ahead, perpendicular to the middle beam: θ ≈ 90° at the middle, 90° − bearing elsewhere
    b = (np.arange(121) - 60) * INC
    assert not veiling_points(4.0 / np.cos(b), INC, 10.0).any()


def test_the_point_strung_between_two_surfaces_is_veiling_and_the_edges_are_not() -> None:
    r = np.array([3.0, 3.0, 3.0, 4.2, 6.0, 6.0, 6.0])  # near surface, a mixed pixel, far surface
    veil = veiling_points(r, INC, 10.0)
    # the mixed pixel is the farther of its pair with the near edge; the far surface's first point is the
    # farther of its pair with the mixed pixel (an edge point behind a depth jump, as ScanShadowsFilter has it)
    assert veil.tolist() == [False, False, False, True, True, False, False]
    # the angle: θ at the pair (3.0, 4.2) is atan2(4.2 sin Δφ, 3.0 − 4.2 cos Δφ) ≈ 178.3°, beyond 180° − 10°
    theta = math.degrees(math.atan2(4.2 * math.sin(INC), 3.0 - 4.2 * math.cos(INC)))
    assert 170.0 < theta < 180.0


def test_no_returns_are_never_veiling_and_do_not_make_their_neighbours_veiling() -> None:
    r = np.array([3.0, np.nan, 6.0, 6.0, np.nan, np.nan])
    assert not veiling_points(r, INC, 10.0).any()


def test_a_wider_window_finds_a_two_beam_veil() -> None:
    r = np.array([3.0, 3.0, 3.6, 3.62, 6.0, 6.0])
    assert not veiling_points(r, INC, 10.0, window=1)[3]  # 3.6 → 3.62 looks like a surface at one beam
    assert veiling_points(r, INC, 10.0, window=2)[3]  # but not against the near edge two beams away


def _edge_scans(n_scans: int, seed: int) -> list[np.ndarray]:
    """A standing scanner: a near wall at 3 m on one half, a far wall at 6 m on the other; the beam at the
    depth edge is a mixed pixel in every other scan, 30–95 % of the way from the near to the far wall."""
    rng = np.random.default_rng(seed)
    scans = []
    for _ in range(n_scans):
        r = np.where(np.arange(361) < 180, 3.0, 6.0)
        if rng.random() < 0.5:
            r[180] = 3.0 + rng.uniform(0.3, 0.95) * 3.0
        scans.append(r.astype(np.float32))
    return scans


def test_mixed_pixels_at_a_depth_edge_are_not_moving() -> None:
    """Without the filter, the mixed pixel is nearer than the far wall the background holds for its beam and
    is moving in about every other scan; with it, nothing in the static scene moves."""

    def moving(enabled: bool) -> int:
        params = Params().with_overrides({"background.registration.enabled": False,
                                          "background.veil.enabled": enabled})
        stage = BackgroundStage(params)
        total = 0
        for k, r in enumerate(_edge_scans(60, seed=3)):
            m = stage.on_scan(schema.Scan(robot="r", seq=k, stamp=0.08 * k, ranges=r, angle_min=-math.pi / 2,
                                          angle_increment=INC, range_max=9.6, odom=np.zeros(3)))
            total += int(m.moving.sum())
        return total

    assert moving(False) >= 10
    assert moving(True) == 0


# --------------------------------------------------------------------------- returns attached to the robot


def test_a_beam_whose_range_stays_is_attached_and_one_that_changes_is_not() -> None:
    recent = np.array([[0.12, 2.0, 0.70, np.nan], [0.12, 2.3, 0.71, np.nan], [0.13, 2.6, 0.70, np.nan]])
    now = np.array([0.12, 2.9, 0.70, 0.5])
    # beam 0 (0.12 m, within 3 cm in all three), beam 2 (0.70 m, within 1 cm); beam 1 changes; beam 3 is new
    assert attached_returns(recent, now, 0.03, 0.9, 1.5).tolist() == [True, False, True, False]
    assert attached_returns(recent, now, 0.03, 0.9, 0.5).tolist() == [True, False, False, False]  # near only
    assert not attached_returns(np.zeros((0, 4)), now, 0.03, 0.9, 1.5).any()


def _moving_on_the_robot_body(attached: bool) -> tuple[int, int]:
    """leigh_negative_2_left_scan (a robot driving round a lab, no odometry: ICP alone), its scans 100–199:
    the moving beams on the robot's own body (beams 0–16, a part of the base 0.12 m from the laser, in
    every scan), and all moving beams."""
    from services.driver.recordings import read_recording, record_to_scan
    from tests.conftest import need_data

    rec = read_recording(need_data("leigh_negative_2_left_scan.npz"))
    params = Params.model_validate({"scanner": {"max_range_m": 11.0},
                                    "background": {"attached": {"enabled": attached}}})
    stage = BackgroundStage(params)
    body = total = 0
    for k, s in enumerate(rec.scans[100:200]):
        out = stage.on_scan(record_to_scan(s, robot="r", seq=k))
        assert out is not None
        body += int(out.moving[:17].sum())
        total += int(out.moving.sum())
    return body, total


def test_the_robot_body_seen_by_a_real_moving_robot_is_not_moving() -> None:
    """The base's corner 0.12 m from the laser moves with it; the background propagates it as a world point
    and, without the filter, finds it in front of what the last scan saw free."""
    body_without, total_without = _moving_on_the_robot_body(False)
    body_with, total_with = _moving_on_the_robot_body(True)
    assert body_without >= 500, body_without  # 1005: about 10 a scan
    # 41 left: the first 20 scans (the filter's window) and the body's edge beam, which flickers between the
    # body and the room behind it
    assert body_with * 20 < body_without, body_with
    assert total_with < total_without


def _moving_on_the_body_edges(hold: bool) -> tuple[int, int]:
    """leigh_negative_2_left_scan, scans 40–299 (after the filter's first window): the moving beams on the
    edges of the robot's body, where a beam flickers between the body and the room beyond it (beams 12–16,
    the base 0.12 m away, on it in 75–99 % of the scans; beams 756–763, a part 0.72 m away, in 77–89 %), and
    all moving beams."""
    from services.driver.recordings import read_recording, record_to_scan
    from tests.conftest import need_data

    rec = read_recording(need_data("leigh_negative_2_left_scan.npz"))
    stage = BackgroundStage(Params.model_validate({"scanner": {"max_range_m": 11.0},
                                                   "background": {"attached": {"hold": hold}}}))
    edges = total = 0
    for k, s in enumerate(rec.scans[:300]):
        out = stage.on_scan(record_to_scan(s, robot="r", seq=k))
        assert out is not None
        if k >= 40:
            edges += int(out.moving[12:17].sum()) + int(out.moving[756:764].sum())
            total += int(out.moving.sum())
    return edges, total


def test_the_edge_of_the_robot_body_stays_attached_while_it_flickers() -> None:
    """Without ``attached.hold`` an edge beam loses its attached range the first time it sees past the body,
    and the next return on the body is nearer than the room it just saw: moving, and confirmed as a track
    beside the laser (13 of augment_leigh_negative_2's 40 false tracks sat 0.12 or 0.72 m from it)."""
    edges_without, total_without = _moving_on_the_body_edges(False)
    edges_with, total_with = _moving_on_the_body_edges(True)
    assert edges_without >= 300, edges_without  # 465 (scans 40–299)
    assert edges_with * 20 < edges_without, edges_with  # 6
    assert total_with < total_without


# --------------------------------------------------------------------------- grazing surfaces


def _grazing_cart_side(inc: float) -> tuple[np.ndarray, np.ndarray]:
    """A wall 6 m round the scanner and a cart's 0.9 m side from (2, 0), at 8° to the beams that hit it (a
    cart seen along its side, as on gen-00016's LMS1xx): the scan and the beams that hit the side."""
    n = 181
    phi = (np.arange(n) - 60) * inc
    r = np.full(n, 6.0)
    p0, d = np.array([2.0, 0.0]), np.array([math.cos(math.radians(8.0)), math.sin(math.radians(8.0))])
    u = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    # ray s·u = p0 + t·d: solve the 2×2 system per beam
    det = u[:, 1] * d[0] - u[:, 0] * d[1]
    with np.errstate(divide="ignore", invalid="ignore"):  # beam 92 is parallel to the side
        s = (p0[1] * d[0] - p0[0] * d[1]) / det
        t = (u[:, 0] * p0[1] - u[:, 1] * p0[0]) / det
    side = (t >= 0.0) & (t <= 0.9) & (s > 0)
    r[side] = s[side]
    return r, np.flatnonzero(side)


def test_a_cart_side_seen_at_a_grazing_angle_is_kept_as_a_surface() -> None:
    inc = math.radians(0.25)
    r, side = _grazing_cart_side(inc)
    assert side.size == 10, side.size  # 2.0 … 2.78 m
    plain = veiling_points(r, inc, 10.0)
    assert plain[side[1:]].all()  # every point but the nearest is "veiling" (θ = 8° < 10°): the side is lost
    kept = veiling_points(r, inc, 10.0, surface_min_points=4, surface_tolerance_m=0.03)
    assert not kept[side].any()  # one straight run of 9 points: a surface
    # the wall's first points beside the side are still the farther points of depth jumps
    assert kept[side[-1] + 1] and plain[side[-1] + 1] and kept[side[0] - 1]


def test_mixed_pixels_stay_veiling_with_the_grazing_surface_rule() -> None:
    r = np.array([3.0, 3.0, 3.0, 4.2, 6.0, 6.0, 6.0])
    assert veiling_points(r, INC, 10.0, surface_min_points=4, surface_tolerance_m=0.03).tolist() == \
        [False, False, False, True, True, False, False]
    # a run of six veiling points (window 2) that is not straight (mixed pixels at a ragged edge): all stay
    ragged = np.array([3.0, 3.0, 3.5, 4.6, 4.1, 5.3, 6.0, 6.0])
    assert veiling_points(ragged, INC, 10.0, window=2, surface_min_points=4, surface_tolerance_m=0.03).tolist() == \
        [False, False] + [True] * 6

    params = Params().with_overrides({"background.registration.enabled": False,
                                      "background.veil.surface_min_points": 4})
    stage = BackgroundStage(params)
    total = 0
    for k, scan in enumerate(_edge_scans(60, seed=3)):
        m = stage.on_scan(schema.Scan(robot="r", seq=k, stamp=0.08 * k, ranges=scan, angle_min=-math.pi / 2,
                                      angle_increment=INC, range_max=9.6, odom=np.zeros(3)))
        total += int(m.moving.sum())
    assert total == 0
