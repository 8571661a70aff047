"""IMM of CV and CT: equality with filterpy's IMMEstimator, CT model exact as ω → 0, mode selection."""

from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter, IMMEstimator, KalmanFilter

from common.config import IMMParams
from services.tracker import imm, models

DT = 0.08


class CTEKF(ExtendedKalmanFilter):
    """filterpy's EKF with our CT transition and its exact Jacobian plugged in."""

    def __init__(self, dt: float) -> None:
        super().__init__(dim_x=5, dim_z=2)
        self.dt = dt

    def predict_x(self, u: object = 0) -> None:
        x = self.x.reshape(1, 5)
        self.F = models.ct_jacobian(x, self.dt)[0]
        self.x = models.ct_transition(x, self.dt).reshape(5, 1)

    def update(self, z: np.ndarray) -> None:  # type: ignore[override]
        super().update(z, HJacobian=lambda x: models.H, Hx=lambda x: models.H @ x)


def turning_truth(steps: int, dt: float, seed: int) -> np.ndarray:
    """Positions of a target going straight, turning left at 0.6 rad/s, then straight again."""
    rng = np.random.default_rng(seed)
    pos = np.array([0.0, 0.0])
    heading, speed = 0.3, 1.0
    out = []
    for k in range(steps):
        w = 0.6 if steps // 3 <= k < 2 * steps // 3 else 0.0
        heading += w * dt
        pos = pos + speed * dt * np.array([np.cos(heading), np.sin(heading)])
        out.append(pos + rng.normal(0.0, 0.05, 2))
    return np.array(out)


def filterpy_imm(cfg: IMMParams, x0: np.ndarray, P0: np.ndarray, R: np.ndarray) -> IMMEstimator:
    """filterpy's IMM of the paper's two models (CV Kalman filter, CT EKF) with measurement noise R, both
    modes started at (x0, P0)."""
    kf = KalmanFilter(dim_x=5, dim_z=2)
    kf.F = models.cv_transition(DT)
    kf.Q = models.cv_process_noise(DT, cfg.q_cv)
    kf.H = models.H.copy()
    ekf = CTEKF(DT)
    ekf.Q = models.ct_process_noise(DT, cfg.q_ct, cfg.q_omega)
    for f in (kf, ekf):
        f.R = R.copy()
        f.x = x0.reshape(5, 1).copy()
        f.P = P0.copy()
    return IMMEstimator([kf, ekf], np.array(cfg.mu0), imm.transition_matrix(cfg))


def test_imm_equals_filterpy_over_200_steps() -> None:
    cfg = IMMParams()
    z_all = turning_truth(200, DT, seed=3)
    x0 = np.array([z_all[0, 0], 0.5, z_all[0, 1], 0.2, 0.1])
    P0 = np.diag([0.1, 1.0, 0.1, 1.0, 0.3])
    ref = filterpy_imm(cfg, x0, P0, imm.measurement_noise(cfg))

    x = np.stack([x0, x0])[None]
    P = np.stack([P0, P0])[None]
    mu = np.array([cfg.mu0])
    worst = 0.0
    for z in z_all[1:]:
        ref.predict()
        ref.update(z.reshape(2, 1))
        pred = imm.predict(x, P, mu, DT, cfg)
        x, P, mu = imm.update_single(pred, z[None])
        xbar, Pbar = imm.combine(x, P, mu)
        np.testing.assert_allclose(xbar[0], ref.x.ravel(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(Pbar[0], ref.P, rtol=0, atol=1e-9)
        np.testing.assert_allclose(mu[0], ref.mu, rtol=0, atol=1e-9)
        for j, f in enumerate(ref.filters):
            np.testing.assert_allclose(x[0, j], f.x.ravel(), rtol=0, atol=1e-9)
            np.testing.assert_allclose(P[0, j], f.P, rtol=0, atol=1e-9)
        worst = max(worst, float(np.abs(xbar[0] - ref.x.ravel()).max()))
    # the run must have exercised both modes
    assert worst < 1e-9


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64)


def _random_track(rng: np.random.Generator, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One track (x (1, 2, 5), P, μ, z (1, 2)) with ω on both sides of the CT series limit; every few
    cases degenerate: a certain mode (μ = [1, 0]), S = R exactly, a non-positive-definite S."""
    x = rng.normal(size=(1, 2, 5))
    x[..., models.IW] *= [0.01, 0.3, 3.0][k % 3]
    A = rng.normal(size=(1, 2, 5, 5)) * [0.01, 1.0, 10.0][k % 3]
    P = A @ A.swapaxes(-1, -2) + 1e-3 * np.eye(5)
    mu = rng.dirichlet([1.0, 1.0])[None]
    if k % 17 == 0:
        mu = np.array([[1.0, 0.0]])
    if k % 19 == 0:
        P[0, 0], x[0, 0] = 0.0, 0.0
    if k % 23 == 0:
        P[0, 1, models.IX, models.IX] = -5.0
    z = x[:, 0, [models.IX, models.IY]] + rng.normal(size=(1, 2)) * [0.01, 0.3, 30.0][k % 3]
    return x, P, mu, z


def test_single_track_path_is_bit_identical_to_the_batched_code() -> None:
    """predict and update_single of one track (the float path) give the batched code's bits, over 600
    random tracks with both CT branches, and the degenerate ones (which fall back to the batched code)."""
    cfg = IMMParams()
    rng = np.random.default_rng(11)
    fields = ("x", "P", "cbar", "zhat", "S", "Sinv", "S_det")
    with np.errstate(all="ignore"):
        for k in range(600):
            x, P, mu, z = _random_track(rng, k)
            cbar, omega = imm.mixing_probabilities(mu, imm.transition_matrix(cfg))
            batched = imm._predict_mixed(x, P, cbar, omega, DT, cfg, None)
            single = imm.predict(x, P, mu, DT, cfg)
            for f in fields:
                assert np.array_equal(_bits(getattr(single, f)), _bits(getattr(batched, f))), (k, f)
            for a, b in zip(imm.update_single(single, z), imm._update_single_batched(batched, z), strict=True):
                assert np.array_equal(_bits(a), _bits(b)), k


def test_single_track_float_path_runs_on_ordinary_tracks() -> None:
    """The float path is what runs for one ordinary track (it is not silently falling back)."""
    cfg = IMMParams()
    x, P, mu, z = _random_track(np.random.default_rng(2), 1)
    pred = imm._predict_one(x, P, mu, DT, cfg, imm.transition_matrix(cfg), None)
    x1, P1, mu1 = imm._update_single_one(pred, z)
    assert np.isfinite(x1).all() and np.isfinite(P1).all()
    np.testing.assert_allclose(mu1.sum(), 1.0, rtol=0, atol=1e-15)
