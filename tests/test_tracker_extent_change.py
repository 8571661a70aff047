"""The change of a cluster's extent since the track's previous cluster in R (services/tracker/measurement.py):
σ²_tm with numbers, a walking person whose leg hides behind the other now and then (confirmed with the
change term in confirmation's d², not without it), and a target whose centre-of-gravity noise is the
model's, whose NIS is inside its two-sided band in most frames with that R and whose track keeps its
hits."""

from __future__ import annotations

import numpy as np

from common import schema
from common.config import MeasurementParams, Params
from services.tracker import measurement
from services.tracker.pipeline import TrackerStage
from tests.test_tracker_measurement import jittering_clutter

DT = 0.08
DEXTENT = "tracker.measurement.sigma_dextent"


def test_r_of_a_cluster_for_a_track_grows_with_the_change_of_its_extent() -> None:
    """σ²_tm = σ²_m + (sigma_dextent · |extent_m − extent_t|)²: a track whose last cluster was one leg
    (0.12 m) sees two legs (0.40 m) with σ² + 0.14², one leg with σ² alone; a track with no extent yet
    (NaN) gets no term."""
    cfg = MeasurementParams(per_cluster=True, sigma_floor=0.02, sigma_dextent=0.5)
    extent = np.array([0.40, 0.12])
    track_extent = np.array([0.12, 0.40, np.nan])
    change = measurement.extent_change_variance(extent, track_extent, cfg)
    np.testing.assert_allclose(change, [[0.14**2, 0.0], [0.0, 0.14**2], [0.0, 0.0]], rtol=1e-12, atol=1e-15)
    var = measurement.cog_variance(np.array([10.0, 4.0]), extent, np.array([3.0, 3.0]), cfg)
    np.testing.assert_allclose(np.sqrt(var[None, :] + change)[0], [np.hypot(0.02, 0.14), 0.02], rtol=1e-12)


def _clusters(k: int, points: np.ndarray, sizes: list[int]) -> schema.Clusters:
    q = len(sizes)
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int32)
    cog = np.stack([points[offsets[i]:offsets[i + 1]].mean(axis=0) for i in range(q)])
    return schema.Clusters(
        robot="t", seq=k, stamp=k * DT, scan_seq=k, pose=np.zeros(3), points=points, offsets=offsets, cog=cog,
        features=np.zeros((q, 14)), category=np.full(q, -1, np.int32), dominant=np.zeros(q, bool),
        beam_span=np.tile(np.array([[100, 110]], np.int32), (q, 1)), votes=np.zeros(0))


def leg(centre: np.ndarray, n: int = 4) -> np.ndarray:
    """n points across a leg (0.12 m wide, beam order along x) at ``centre``."""
    return centre + np.stack([np.linspace(-0.06, 0.06, n), np.zeros(n)], axis=1)


def swinging_legs(params: Params, frames: int = 60, seed: int = 3) -> tuple[int | None, float]:
    """A person walking across the laser's view at 0.5 m/s, 3 m away, legs 0.4 m apart along its path; in
    every other scan one leg (the front and the back one in turn) is hidden behind the other and the
    cluster is the other leg alone: its centre of gravity jumps 0.2 m and its extent falls from 0.52 to
    0.12 m.
    Returns the frame the track is confirmed in (None: never) and the mean confirmation d² of its hits."""
    rng = np.random.default_rng(seed)
    stage = TrackerStage(params)
    first: int | None = None
    for k in range(frames):
        body = np.array([-1.5 + 0.5 * k * DT, 3.0])
        back, front = leg(body - [0.2, 0.0]), leg(body + [0.2, 0.0])
        hide = k % 2 == 1  # every other scan, the front and the back leg in turn
        pts = (front if k % 4 == 1 else back) if hide else np.concatenate([back, front])
        pts = pts + rng.normal(0.0, 0.01, pts.shape)
        tracks, _ = stage.on_clusters(_clusters(k, pts, [pts.shape[0]]))
        if first is None and tracks.confirmed.any():
            first = k
    d2 = stage.tracks.d2[0]
    return first, float(np.nanmean(d2))


def test_a_person_whose_leg_hides_is_confirmed_with_the_change_term_and_not_without() -> None:
    """With R = σ_z² I alone the leg's jumps give a mean d² above max_mean_d2 = 2 and the person is never
    confirmed in 60 scans (measured: mean d² 5.4); with the change term (sigma_dextent 0.5) the jump is
    inside the R of that cluster for that track and it is confirmed as soon as it has moved (measured:
    frame 5, mean d² 0.76)."""
    never, d2_plain = swinging_legs(Params())
    first, d2_model = swinging_legs(Params().with_overrides({DEXTENT: 0.5}))
    assert never is None and d2_plain > 2.0, (never, d2_plain)
    assert first is not None and first <= 8 and d2_model < 1.2, (first, d2_model)


def test_the_change_term_does_not_excuse_clutter_whose_shape_does_not_change() -> None:
    """Single-point clutter that jitters (σ 0.12 m) keeps its extent: the change term adds nothing, and it
    is confirmed no more often than without it."""
    assert jittering_clutter(Params().with_overrides({DEXTENT: 0.5})) <= jittering_clutter(Params())


def model_noise_walk(params: Params, frames: int = 700, seed: int = 6) -> tuple[float, float, float]:
    """A target walking at 1 m/s whose cluster is either narrow (0.1 m) or wide (0.5 m), its extent changing
    in a fifth of the scans, with a centre of gravity drawn with the model's σ²_tm = 0.02² + (0.5 Δextent)²
    (white: σ 0.02 m for a steady shape, 0.20 m after a change); the fraction of frames whose time-averaged
    NIS lies in its two-sided 95 % band, its mean, and the fraction of frames its confirmed track had a hit."""
    rng = np.random.default_rng(seed)
    stage = TrackerStage(params)
    wide, last_extent = False, 0.1
    inside, values, hits = [], [], []
    for k in range(frames):
        if rng.random() < 0.2:
            wide = not wide
        extent = 0.5 if wide else 0.1
        body = np.array([2.0 + 1.0 * k * DT, 3.0])
        cog = body + rng.normal(0.0, np.hypot(0.02, 0.5 * abs(extent - last_extent)), 2)
        last_extent = extent
        pts = cog + np.stack([np.linspace(-extent / 2, extent / 2, 9), np.zeros(9)], axis=1)
        tracks, _ = stage.on_clusters(_clusters(k, pts, [9]))
        if k >= 100:
            hits.append(bool((stage.tracks.misses[stage.tracks.confirmed] == 0).all()))
        if k >= 100 and np.isfinite(tracks.nis):
            inside.append(tracks.nis_lower <= tracks.nis <= tracks.nis_upper)
            values.append(tracks.nis)
    assert len(inside) > 500  # confirmed all along
    return float(np.mean(inside)), float(np.mean(values)), float(np.mean(hits))


def test_nis_of_a_target_with_the_models_noise_is_in_band_and_its_track_keeps_its_hits() -> None:
    """R of this frame's cluster for this track (per_cluster, from_best, the change term): the NIS is inside
    its band in 87 % of frames (mean 1.75; the PDA's v̄ = β v shrinks the rare far jumps, so it is not 95 %)
    and the track has a hit in every frame; with the constant σ_z = 0.06 m the NIS is in band in 25 % (mean
    0.91: below for the steady shape); with the cluster's own R alone (0.02 m) the jumps after a change fall
    outside the gate (hits in 82 % of frames), so its NIS (87 %) only looks right."""
    base = {"tracker.imm.q_cv": 0.002, "tracker.imm.q_ct": 0.002}
    cluster = base | {"tracker.measurement.per_cluster": True, "tracker.measurement.sigma_floor": 0.02,
                      "tracker.measurement.from_best": True}
    fitted, fitted_mean, fitted_hits = model_noise_walk(Params().with_overrides(cluster | {DEXTENT: 0.5}))
    _, _, alone_hits = model_noise_walk(Params().with_overrides(cluster))
    constant, _, _ = model_noise_walk(Params().with_overrides(base))
    assert fitted > 0.8 and 1.5 < fitted_mean < 2.5 and fitted_hits > 0.99, (fitted, fitted_mean, fitted_hits)
    assert constant < 0.4, constant
    assert alone_hits < 0.9, alone_hits


def test_swing_only_excuses_a_change_that_reverses_the_previous_one() -> None:
    """``reverses``: a track that grew (+0.4 m) sees a shrink as a return and a further growth as none; a
    track whose previous change is unknown (NaN) or zero sees none. With ``swing_only`` the person whose leg
    hides every other scan (each change reverses the last) is still confirmed at its 5th scan."""
    extent = np.array([0.12, 0.9])
    track_extent, track_change = np.array([0.52, 0.52, 0.52]), np.array([0.4, np.nan, 0.0])
    np.testing.assert_array_equal(measurement.reverses(extent, track_extent, track_change),
                                  [[True, False], [False, False], [False, False]])
    first, d2 = swinging_legs(Params().with_overrides({DEXTENT: 0.5, "tracker.measurement.swing_only": True}))
    assert first is not None and first <= 8 and d2 < 1.2, (first, d2)
