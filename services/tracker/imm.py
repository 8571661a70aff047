"""Interacting Multiple Model estimator of CV and CT (paper section IV, after Bar-Shalom et al. 2001, §11.6),
batched over T tracks.

One cycle, with r = 2 modes (0: CV, 1: CT) and M[i, j] = P(mode j at k | mode i at k−1):

1. mixing: c̄_j = Σ_i M_ij μ_i,  ω_ij = M_ij μ_i / c̄_j                     (predicted mode probabilities)
2. mixed initial conditions: x0_j = Σ_i ω_ij x_i,  P0_j = Σ_i ω_ij [P_i + (x_i − x0_j)(x_i − x0_j)ᵀ]
3. mode-matched prediction: CV Kalman, CT EKF (:mod:`services.tracker.models`)
4. mode-matched update with the JPDA association probabilities (:func:`update_pda`, the IMM-JPDA coupling)
5. mode probability update μ_j ∝ c̄_j Λ_j and combination x̄ = Σ_j μ_j x_j, P̄ = Σ_j μ_j [P_j + (x_j − x̄)(x_j − x̄)ᵀ]

Shapes: x (T, r, 5), P (T, r, 5, 5), μ (T, r), measurements z (M, 2).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from common.config import IMMParams
from services.tracker import models

F64 = NDArray[np.float64]

N_MODES = 2
CV, CT = 0, 1
#: Smallest mode probability kept, so a mode can always come back (never bites in normal operation).
MU_FLOOR = 1e-300


def transition_matrix(cfg: IMMParams) -> F64:
    """M[i][j] = P(mode j at k | mode i at k−1) as an array (rows CV, CT). Read-only (cached)."""
    return _transition_matrix(tuple(tuple(float(v) for v in row) for row in cfg.transition))


@lru_cache(maxsize=64)
def _transition_matrix(rows: tuple[tuple[float, ...], ...]) -> F64:
    M = np.asarray(rows, dtype=float)
    M.flags.writeable = False
    return M


@lru_cache(maxsize=64)
def _constant_noise(sigma_z: float) -> F64:
    R = sigma_z**2 * np.eye(models.MEAS_DIM)
    R.flags.writeable = False
    return R


def measurement_noise(cfg: IMMParams, points: F64 | None = None) -> F64:
    """R of a centre-of-gravity measurement: σ_z² I (read-only, cached), or per track for its clusters of
    ``points`` (T,) points (T, 2, 2) with σ² = σ_z² + σ_point² / n (the mean of n scattered points)."""
    if points is None or cfg.sigma_z_point == 0.0:
        return _constant_noise(float(cfg.sigma_z))
    var = cfg.sigma_z**2 + cfg.sigma_z_point**2 / np.maximum(np.asarray(points, dtype=float), 1.0)
    return var[:, None, None] * np.eye(models.MEAS_DIM)[None]


@dataclass
class Prediction:
    """Mode-matched predictions of T tracks and their predicted measurements."""

    x: F64  # (T, r, 5)
    P: F64  # (T, r, 5, 5)
    cbar: F64  # (T, r) predicted mode probabilities
    zhat: F64  # (T, r, 2)
    S: F64  # (T, r, 2, 2)
    Sinv: F64  # (T, r, 2, 2)
    S_det: F64  # (T, r)


def mixing_probabilities(mu: F64, M: F64) -> tuple[F64, F64]:
    """c̄ (T, r) and ω (T, r, r) with ω[t, i, j] = M_ij μ_ti / c̄_tj (step 1)."""
    cbar = mu @ M
    omega = M[None, :, :] * mu[:, :, None] / cbar[:, None, :]
    return cbar, omega


def mixed_initial_conditions(x: F64, P: F64, omega: F64) -> tuple[F64, F64]:
    """x0 (T, r, 5), P0 (T, r, 5, 5) (step 2)."""
    T, r, d = x.shape
    wT = np.swapaxes(omega, 1, 2)  # (T, j, i)
    x0 = wT @ x
    P0 = (wT @ P.reshape(T, r, d * d)).reshape(T, r, d, d)
    dx = x[:, None, :, :] - x0[:, :, None, :]  # (T, j, i, 5)
    P0 += np.swapaxes(dx * wT[..., None], -1, -2) @ dx  # Σ_i ω_ij dx dxᵀ
    return x0, P0


def inv2(S: F64) -> tuple[F64, F64]:
    """Inverse and determinant of symmetric 2×2 matrices (..., 2, 2), closed form."""
    a, b, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
    det = a * d - b * b
    inv = np.empty_like(S)
    inv[..., 0, 0] = d / det
    inv[..., 1, 1] = a / det
    inv[..., 0, 1] = -b / det
    inv[..., 1, 0] = -b / det
    return inv, det


def predict_measurement(x: F64, P: F64, R: F64) -> tuple[F64, F64]:
    """ẑ = H x and S = H P Hᵀ + R for states (..., 5); H picks (x, y)."""
    xy = slice(models.IX, models.IY + 1, models.IY - models.IX)  # a view on (x, y): H is a selection
    zhat = x[..., xy]
    S = P[..., xy, xy] + R
    return zhat, S


def predict(x: F64, P: F64, mu: F64, dt: float, cfg: IMMParams, points: F64 | None = None) -> Prediction:
    """Steps 1–3 of the IMM cycle for all tracks at once (``points``: see :func:`measurement_noise`)."""
    cbar, omega = mixing_probabilities(mu, transition_matrix(cfg))
    x0, P0 = mixed_initial_conditions(x, P, omega)
    xp = np.empty_like(x0)
    Pp = np.empty_like(P0)
    xp[:, CV], Pp[:, CV] = models.cv_predict(x0[:, CV], P0[:, CV], dt, models.cv_process_noise(dt, cfg.q_cv))
    xp[:, CT], Pp[:, CT] = models.ct_predict(x0[:, CT], P0[:, CT], dt,
                                             models.ct_process_noise(dt, cfg.q_ct, cfg.q_omega))
    return with_measurement_prediction(xp, Pp, cbar, cfg, points)


def with_measurement_prediction(x: F64, P: F64, cbar: F64, cfg: IMMParams, points: F64 | None = None
                                ) -> Prediction:
    R = measurement_noise(cfg, points)
    zhat, S = predict_measurement(x, P, R if R.ndim == 2 else R[:, None])
    Sinv, det = inv2(S)
    return Prediction(x=x, P=P, cbar=cbar, zhat=zhat, S=S, Sinv=Sinv, S_det=det)


def innovations(pred: Prediction, z: F64) -> tuple[F64, F64, F64]:
    """Innovations v (T, r, M, 2), squared Mahalanobis distances d² (T, r, M) and Gaussian likelihoods
    N(z_m; ẑ_tj, S_tj) (T, r, M) of every measurement for every track and mode."""
    dx = z[None, None, :, 0] - pred.zhat[:, :, 0, None]  # contiguous (T, r, M) components
    dy = z[None, None, :, 1] - pred.zhat[:, :, 1, None]
    Si = pred.Sinv
    # d² = dx² S⁻¹₀₀ + 2 dx dy S⁻¹₀₁ + dy² S⁻¹₁₁, the same operations in the same order, in place (T·r·M
    # values each: a few temporaries fewer matter with hundreds of tracks and clusters)
    d2 = dx * dx
    d2 *= Si[:, :, None, 0, 0]
    t = 2.0 * dx
    t *= dy
    t *= Si[:, :, None, 0, 1]
    d2 += t
    np.multiply(dy, dy, out=t)
    t *= Si[:, :, None, 1, 1]
    d2 += t
    lik = np.multiply(d2, -0.5, out=t)
    np.exp(lik, out=lik)
    lik /= (2.0 * np.pi * np.sqrt(pred.S_det))[:, :, None]
    v = np.empty(dx.shape + (2,))  # np.stack([dx, dy], axis=-1) without its Python overhead
    v[..., 0] = dx
    v[..., 1] = dy
    return v, d2, lik


def mode_association_probabilities(beta: F64, cbar: F64, lik: F64) -> tuple[F64, F64]:
    """The IMM-JPDA coupling for mode probabilities and mode-conditioned association probabilities.

    ``beta`` (T, M+1) are the JPDA marginals of a track (column 0: no measurement of this track), computed
    with the mode-combined likelihood L_tm = Σ_j c̄_tj N_tjm. Given the association θ_m, the mode posterior
    is P(j | θ_m) = c̄_j N_jm / L_m (m ≥ 1) and P(j | θ_0) = c̄_j (a miss says nothing about the mode), so

        P(θ_m, j) = β_m c̄_j N_jm / L_m,  P(θ_0, j) = β_0 c̄_j,
        μ_j = Σ_m P(θ_m, j)            (the updated mode probability, step 5)
        β_m^j = P(θ_m, j) / μ_j        (the mode-conditioned marginals β_m^i of eq. 9 and 11)

    With one certain measurement (β_1 = 1) this is the IMM update μ_j ∝ c̄_j N_j. Returns μ (T, r) and
    β^j (T, r, M+1)."""
    L = (cbar[:, None, :] @ lik)[:, 0, :]
    ratio = np.divide(beta[:, None, 1:], L[:, None, :], out=np.zeros_like(lik), where=L[:, None, :] > 0)
    joint = np.empty((lik.shape[0], lik.shape[1], lik.shape[2] + 1))
    joint[:, :, 0] = beta[:, None, 0] * cbar
    joint[:, :, 1:] = cbar[:, :, None] * lik * ratio
    mu = np.maximum(joint.sum(axis=2), MU_FLOOR)
    mu = mu / mu.sum(axis=1, keepdims=True)
    beta_mode = joint / np.maximum(joint.sum(axis=2, keepdims=True), MU_FLOOR)
    return mu, beta_mode


def update_pda(pred: Prediction, v: F64, beta_mode: F64) -> tuple[F64, F64]:
    """Mode-matched PDA update (Bar-Shalom & Tse) of every mode with its own β^j (T, r, M+1) (step 4):

        v̄ = Σ_m β_m v_m,  K = P Hᵀ S⁻¹,  x⁺ = x + K v̄,
        P⁺ = P − (1 − β_0) K S Kᵀ + K [Σ_m β_m v_m v_mᵀ − v̄ v̄ᵀ] Kᵀ.
    """
    b = beta_mode[..., None, 1:]  # (T, r, 1, M): sums over m as batched matrix products
    vbar = (b @ v)[..., 0, :]
    spread = np.swapaxes(v, -1, -2) @ (beta_mode[..., 1:, None] * v) - vbar[..., :, None] * vbar[..., None, :]
    PHt = pred.P[..., :, models.IX:models.IY + 1:models.IY - models.IX]  # P Hᵀ (T, r, 5, 2)
    K = PHt @ pred.Sinv
    x = pred.x + np.einsum("tjab,tjb->tja", K, vbar)
    KSKt = K @ np.swapaxes(PHt, -1, -2)  # K S Kᵀ = P Hᵀ S⁻¹ H P
    Kt = np.swapaxes(K, -1, -2)
    P = pred.P - (1.0 - beta_mode[..., 0])[..., None, None] * KSKt + K @ spread @ Kt
    P = 0.5 * (P + np.swapaxes(P, -1, -2))
    return x, P


def combine(x: F64, P: F64, mu: F64) -> tuple[F64, F64]:
    """Combined estimate x̄ (T, 5), P̄ (T, 5, 5) of the modes (step 5)."""
    T, r, d = x.shape
    m = mu[:, None, :]  # (T, 1, r)
    xbar = (m @ x)[:, 0, :]
    dx = x - xbar[:, None, :]
    Pbar = (m @ P.reshape(T, r, d * d)).reshape(T, d, d) + np.swapaxes(dx * mu[..., None], -1, -2) @ dx
    return xbar, Pbar


def update_single(pred: Prediction, z: F64) -> tuple[F64, F64, F64]:
    """IMM update of each track t with its own certain measurement z[t] (T, 2): no clutter, P_D = 1.
    The PDA update with β = [0, 1]; returns mode-matched x, P and μ."""
    T = z.shape[0]
    v = (z[:, None, :] - pred.zhat)[:, :, None, :]  # (T, r, 1, 2)
    Si = pred.Sinv
    d2 = (v[..., 0] ** 2 * Si[:, :, None, 0, 0] + 2.0 * v[..., 0] * v[..., 1] * Si[:, :, None, 0, 1]
          + v[..., 1] ** 2 * Si[:, :, None, 1, 1])
    lik = np.exp(-0.5 * d2) / (2.0 * np.pi * np.sqrt(pred.S_det))[:, :, None]
    beta = np.zeros((T, 2))
    beta[:, 1] = 1.0
    mu, beta_mode = mode_association_probabilities(beta, pred.cbar, lik)
    x, P = update_pda(pred, v, beta_mode)
    return x, P, mu
