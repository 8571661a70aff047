"""The centre-of-gravity noise per cluster (services/tracker/measurement.py): R with numbers, the IMM with a
given R against filterpy, and a target whose noise depends on its clusters' point count, where the NIS is
inside its band with R per cluster and not with the constant σ_z."""

from __future__ import annotations

import numpy as np

from common import schema
from common.config import IMMParams, MeasurementParams, Params
from services.tracker import imm, measurement
from services.tracker.pipeline import TrackerStage
from tests.test_tracker_imm import filterpy_imm, turning_truth

DT = 0.08
RATE = 1.0 / DT


def arc(centre: np.ndarray, n: int, laser: np.ndarray, radius: float = 0.1) -> np.ndarray:
    """n points on the front arc (±60°) of a disc at ``centre`` seen from ``laser``, in beam order."""
    facing = np.arctan2(*(laser - centre)[::-1])
    a = facing + np.linspace(-np.pi / 3, np.pi / 3, n)
    return centre + radius * np.stack([np.cos(a), np.sin(a)], axis=1)


def test_r_of_a_sparse_far_cluster_and_a_dense_near_one() -> None:
    """σ² = floor² + point² / n + (extent_k · extent)² + (range_k · range)², per cluster."""
    cfg = MeasurementParams(per_cluster=True, sigma_floor=0.02, sigma_point=0.11, sigma_extent=0.1, sigma_range=0.005)
    laser = np.array([1.0, 2.0])
    far = arc(laser + np.array([8.0, 0.0]), 3, laser)
    near = arc(laser + np.array([0.0, 2.0]), 20, laser)
    points = np.concatenate([far, near])
    offsets = np.array([0, 3, 23])
    cog = np.stack([far.mean(axis=0), near.mean(axis=0)])
    n, extent, rng = measurement.cluster_geometry(points, offsets, cog, laser)
    np.testing.assert_array_equal(n, [3.0, 20.0])
    np.testing.assert_allclose(extent, [0.1 * np.sqrt(3.0)] * 2, rtol=1e-12)  # chord of a 120° arc of r = 0.1
    np.testing.assert_allclose(rng, np.hypot(*(cog - laser).T), rtol=1e-12)
    assert 7.9 < rng[0] < 7.95 and 1.9 < rng[1] < 1.95  # the centre of gravity lies on the front arc
    var = measurement.cog_variance(n, extent, rng, cfg)
    want = 0.02**2 + 0.11**2 / n + (0.1 * extent) ** 2 + (0.005 * rng) ** 2
    np.testing.assert_allclose(var, want, rtol=1e-12)
    # 3 beams at 8 m: σ ≈ 0.079 m; 20 beams at 2 m: σ ≈ 0.037 m (the constant R: σ_z = 0.06 m for both)
    np.testing.assert_allclose(np.sqrt(var), [0.0794, 0.0374], atol=2e-4)


def test_the_pose_term_grows_with_range() -> None:
    """With ``pose``, σ_t² + (range · σ_θ)² of the scan's motion estimate is added: a 0.2° heading error moves
    a cluster at 8 m by 2.8 cm, one at 2 m by 0.7 cm."""
    cfg = MeasurementParams(per_cluster=True, sigma_floor=0.02, pose=True)
    sigma = np.array([0.01, np.radians(0.2)])
    var = measurement.cog_variance(np.array([10.0, 10.0]), np.zeros(2), np.array([8.0, 2.0]), cfg, sigma)
    np.testing.assert_allclose(var - 0.02**2, 0.01**2 + (np.array([8.0, 2.0]) * np.radians(0.2)) ** 2, rtol=1e-12)
    off = measurement.cog_variance(np.array([10.0]), np.zeros(1), np.array([8.0]),
                                   MeasurementParams(per_cluster=True, sigma_floor=0.02), sigma)
    np.testing.assert_allclose(off, [0.02**2], rtol=1e-12)


def test_imm_with_a_per_track_r_equals_filterpy() -> None:
    """imm.predict / update_single with R = var I of the track (T = 1) equal filterpy's IMM with that R."""
    cfg = IMMParams()
    var = np.array([0.031**2])
    z_all = turning_truth(150, DT, seed=5)
    x0 = np.array([z_all[0, 0], 0.5, z_all[0, 1], 0.2, 0.1])
    P0 = np.diag([0.1, 1.0, 0.1, 1.0, 0.3])
    ref = filterpy_imm(cfg, x0, P0, var[0] * np.eye(2))
    kf = ref.filters[0]
    x, P, mu = np.stack([x0, x0])[None], np.stack([P0, P0])[None], np.array([cfg.mu0])
    for z in z_all[1:]:
        ref.predict()
        ref.update(z.reshape(2, 1))
        pred = imm.predict(x, P, mu, DT, cfg, var)
        np.testing.assert_allclose(pred.S[0, 0], kf.S, rtol=0, atol=1e-12)
        x, P, mu = imm.update_single(pred, z[None])
        xbar, Pbar = imm.combine(x, P, mu)
        np.testing.assert_allclose(xbar[0], ref.x.ravel(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(Pbar[0], ref.P, rtol=0, atol=1e-9)
        np.testing.assert_allclose(mu[0], ref.mu, rtol=0, atol=1e-9)


def point_count_walk(params: Params, frames: int = 600, seed: int = 4) -> tuple[float, float]:
    """A target walking straight at 1 m/s whose clusters have 2 or 40 points at random, with the noise of the
    centre of gravity that the point count says (σ² = 0.015² + 0.25² / n: σ 0.178 m or 0.043 m); returns the
    fraction of frames with the time-averaged NIS inside its band, and its mean."""
    rng = np.random.default_rng(seed)
    stage = TrackerStage(params)
    laser = np.zeros(2)
    inside, values = [], []
    for k in range(frames):
        n = int(rng.choice([2, 40]))
        body = np.array([2.0 + 1.0 * k * DT, 3.0])
        cog = body + rng.normal(0.0, np.sqrt(0.015**2 + 0.25**2 / n), 2)
        pts = cog + np.stack([np.linspace(-0.1, 0.1, n), np.zeros(n)], axis=1)  # mean is cog
        msg = schema.Clusters(
            robot="t", seq=k, stamp=k * DT, scan_seq=k, pose=np.array([*laser, 0.0]), points=pts,
            offsets=np.array([0, n], dtype=np.int32), cog=cog[None], features=np.zeros((1, 14)),
            category=np.array([-1], np.int32), dominant=np.array([False]), beam_span=np.array([[100, 110]], np.int32),
            votes=np.zeros(0))
        tracks, _ = stage.on_clusters(msg)
        if k >= 100 and np.isfinite(tracks.nis):
            inside.append(tracks.nis_lower <= tracks.nis <= tracks.nis_upper)
            values.append(tracks.nis)
    assert len(inside) > 400  # the target was tracked (confirmed) all along
    return float(np.mean(inside)), float(np.mean(values))


def test_nis_is_in_band_with_r_per_cluster_and_not_with_a_constant_r() -> None:
    """With R from this frame's cluster the NIS is in band (measured: 87 % of frames, mean 1.64); with the
    constant σ_z = 0.06 m (38 %, mean 3.38) or with the R of the previous hit's cluster (43 %, 3.31) it is not."""
    base = {"tracker.imm.q_cv": 0.002, "tracker.imm.q_ct": 0.002}
    model = base | {"tracker.measurement.per_cluster": True, "tracker.measurement.sigma_floor": 0.015,
                    "tracker.measurement.sigma_point": 0.25}
    constant, constant_mean = point_count_walk(Params().with_overrides(base))
    latest, latest_mean = point_count_walk(Params().with_overrides(model))
    fitted, fitted_mean = point_count_walk(Params().with_overrides(model | {"tracker.measurement.from_best": True}))
    assert fitted > 0.8 and 1.5 < fitted_mean < 2.5, (fitted, fitted_mean)
    assert constant < 0.5 and constant_mean > 3.0, (constant, constant_mean)
    assert latest < 0.5 and latest_mean > 3.0, (latest, latest_mean)


def jittering_clutter(params: Params, frames: int = 600, seed: int = 2) -> int:
    """Distinct tracks confirmed on six static single-point clusters whose position jitters by σ = 0.12 m
    per axis every scan (sparse static structure seen through noise)."""
    rng = np.random.default_rng(seed)
    stage = TrackerStage(params)
    spots = rng.uniform(-5.0, 5.0, (6, 2))
    confirmed: set[int] = set()
    for k in range(frames):
        z = spots + rng.normal(0.0, 0.12, spots.shape)
        q = z.shape[0]
        msg = schema.Clusters(
            robot="t", seq=k, stamp=k * DT, scan_seq=k, pose=np.zeros(3), points=z.copy(),
            offsets=np.arange(q + 1, dtype=np.int32), cog=z, features=np.zeros((q, 14)),
            category=np.full(q, -1, np.int32), dominant=np.zeros(q, bool),
            beam_span=np.tile(np.array([[100, 110]], np.int32), (q, 1)), votes=np.zeros(0))
        tracks, _ = stage.on_clusters(msg)
        confirmed |= set(tracks.ids[tracks.confirmed].tolist())
    return len(confirmed)


def test_a_large_r_for_sparse_clusters_does_not_excuse_their_jumps_at_confirmation() -> None:
    """Confirmation's mean d² stays in units of imm.sigma_z: with σ = 0.17 m for a one-point cluster the
    jittering clutter is confirmed no more often than with the constant R (measured: 1 track against 9;
    with the filter's own d² it was 6)."""
    constant = jittering_clutter(Params())
    fitted = jittering_clutter(Params().with_overrides({
        "tracker.measurement.per_cluster": True, "tracker.measurement.sigma_floor": 0.02,
        "tracker.measurement.sigma_point": 0.17}))
    assert fitted <= 1 and fitted <= constant, (fitted, constant)
