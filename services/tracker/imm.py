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

import math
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
    return _transition_matrix(cfg.transition)  # pydantic has made them floats: the tuple is the cache key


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


def measurement_noise(cfg: IMMParams, var: F64 | None = None) -> F64:
    """R of a centre-of-gravity measurement: σ_z² I (read-only, cached), or per track (T, 2, 2) from each
    track's σ² per axis ``var`` (T,) (:func:`services.tracker.measurement.cog_variance`)."""
    if var is None:
        return _constant_noise(float(cfg.sigma_z))
    return np.asarray(var, dtype=float)[:, None, None] * np.eye(models.MEAS_DIM)[None]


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
    wT = omega.swapaxes(1, 2)  # (T, j, i)
    x0 = wT @ x
    P0 = (wT @ P.reshape(T, r, d * d)).reshape(T, r, d, d)
    dx = x[:, None, :, :] - x0[:, :, None, :]  # (T, j, i, 5)
    P0 += (dx * wT[..., None]).swapaxes(-1, -2) @ dx  # Σ_i ω_ij dx dxᵀ
    return x0, P0


def inv2(S: F64) -> tuple[F64, F64]:
    """Inverse and determinant of symmetric 2×2 matrices (..., 2, 2), closed form."""
    a, b, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
    det = a * d - b * b
    inv = np.empty_like(S)
    inv[..., 0, 0] = d / det
    inv[..., 1, 1] = a / det
    inv[..., 0, 1] = inv[..., 1, 0] = -b / det
    return inv, det


def predict_measurement(x: F64, P: F64, R: F64) -> tuple[F64, F64]:
    """ẑ = H x and S = H P Hᵀ + R for states (..., 5); H picks (x, y)."""
    xy = slice(models.IX, models.IY + 1, models.IY - models.IX)  # a view on (x, y): H is a selection
    zhat = x[..., xy]
    S = P[..., xy, xy] + R
    return zhat, S


def predict(x: F64, P: F64, mu: F64, dt: float, cfg: IMMParams, var: F64 | None = None) -> Prediction:
    """Steps 1–3 of the IMM cycle for all tracks at once (``var``: see :func:`measurement_noise`)."""
    M = transition_matrix(cfg)
    if x.shape[0] == 1:
        try:
            return _predict_one(x, P, mu, dt, cfg, M, var)
        except ArithmeticError:  # a zero c̄_j or S: the batched code gives its inf/NaN (and warnings)
            pass
    cbar, omega = mixing_probabilities(mu, M)
    return _predict_mixed(x, P, cbar, omega, dt, cfg, var)


def _predict_mixed(x: F64, P: F64, cbar: F64, omega: F64, dt: float, cfg: IMMParams, var: F64 | None,
                   *, scalar: bool = False) -> Prediction:
    """Steps 2–3 from c̄ and ω, and the measurement prediction."""
    x0, P0 = mixed_initial_conditions(x, P, omega)
    xp = np.empty_like(x0)
    Pp = np.empty_like(P0)
    xp[:, CV], Pp[:, CV] = models.cv_predict(x0[:, CV], P0[:, CV], dt, models.cv_process_noise(dt, cfg.q_cv))
    xp[:, CT], Pp[:, CT] = models.ct_predict(x0[:, CT], P0[:, CT], dt,
                                             models.ct_process_noise(dt, cfg.q_ct, cfg.q_omega))
    return with_measurement_prediction(xp, Pp, cbar, cfg, var, scalar=scalar)


def with_measurement_prediction(x: F64, P: F64, cbar: F64, cfg: IMMParams, var: F64 | None = None,
                                *, scalar: bool = False) -> Prediction:
    """The :class:`Prediction` of mode-matched x, P (``scalar``: S⁻¹ of one track by :func:`_inv2_one`)."""
    R = measurement_noise(cfg, var)
    zhat, S = predict_measurement(x, P, R if R.ndim == 2 else R[:, None])
    Sinv, det = _inv2_one(S) if scalar else inv2(S)
    return Prediction(x=x, P=P, cbar=cbar, zhat=zhat, S=S, Sinv=Sinv, S_det=det)


# ---------------------------------------------------------------------------------------- one track
# The IMM cycle of a single track (T = 1, as in a scene with one target and in `artrack bench`'s filterpy
# comparison) is a fixed number of small numpy calls, most of them on a handful of numbers. The functions
# below run the elementwise steps of the batched code on Python floats instead, as the same IEEE-754
# double operations in the same order: an elementwise numpy op on one element is one such operation, and
# sums of two terms have one order. Every matrix product (gemm, gemv, dot and einsum, whose summation
# order and FMA use are the library's) stays the same numpy call on arrays of the same shapes and
# strides. ``math.exp`` and ``math.sqrt`` are the libm functions numpy's float64 exp and sqrt call on a
# build without AVX-512 (numpy then has no SIMD exp of its own; sqrt is exact anyway). So the results are
# bit-identical to the batched code (tests/test_tracker_imm.py compares the two bit for bit). Python
# raises where numpy returns inf or NaN (a zero divisor, exp overflow, the root of a negative
# determinant): the callers catch it and run the batched code, so a degenerate track gets what it got.


def _predict_one(x: F64, P: F64, mu: F64, dt: float, cfg: IMMParams, M: F64, var: F64 | None) -> Prediction:
    """:func:`predict` of one track: the mixing probabilities of :func:`mixing_probabilities` (step 1) and
    the S⁻¹ of :func:`inv2` on floats, the rest as batched."""
    cbar = mu @ M  # c̄_j = Σ_i M_ij μ_i, the same gemv
    (m0, m1), = mu.tolist()
    (c0, c1), = cbar.tolist()
    (M00, M01), (M10, M11) = M.tolist()
    omega = np.array([[[M00 * m0 / c0, M01 * m0 / c1], [M10 * m1 / c0, M11 * m1 / c1]]])  # ω_ij = M_ij μ_i / c̄_j
    return _predict_mixed(x, P, cbar, omega, dt, cfg, var, scalar=True)


def _inv2_one(S: F64) -> tuple[F64, F64]:
    """:func:`inv2` of the r = 2 innovation covariances of one track (S (1, 2, 2, 2))."""
    ((a0, b0), (_, d0)), ((a1, b1), (_, d1)) = S[0].tolist()
    det0, det1 = a0 * d0 - b0 * b0, a1 * d1 - b1 * b1
    Sinv = np.array([[[[d0 / det0, -b0 / det0], [-b0 / det0, a0 / det0]],
                      [[d1 / det1, -b1 / det1], [-b1 / det1, a1 / det1]]]])
    return Sinv, np.array([[det0, det1]])


def _update_single_one(pred: Prediction, z: F64) -> tuple[F64, F64, F64]:
    """:func:`update_single` of one track: innovations, likelihoods (eq. of :func:`innovations`), the
    IMM-JPDA coupling with β = [0, 1] (:func:`mode_association_probabilities`) and the PDA sums of
    :func:`update_pda` on floats; L = Σ_j c̄_j N_j and the Kalman gain algebra as batched."""
    (zx, zy), = z.tolist()
    (h0, h1), = pred.zhat.tolist()
    (S0, S1), = pred.Sinv.tolist()
    (det0, det1), = pred.S_det.tolist()
    beta0, beta1 = 0.0, 1.0
    vs, liks = [], []
    for (hx, hy), ((i00, i01), (_, i11)), det in ((h0, S0, det0), (h1, S1, det1)):
        dx, dy = zx - hx, zy - hy
        d2 = dx * dx * i00 + 2.0 * dx * dy * i01 + dy * dy * i11
        vs.append((dx, dy))
        liks.append(math.exp(-0.5 * d2) / (2.0 * np.pi * math.sqrt(det)))
    lik = np.array([[[liks[0]], [liks[1]]]])  # (T, r, M)
    L = float(combined_likelihood(pred.cbar, lik)[0, 0])  # the same dot
    ratio = beta1 / L if L > 0 else 0.0
    cbar = pred.cbar[0].tolist()
    joint = [(beta0 * c, c * lk * ratio) for c, lk in zip(cbar, liks, strict=True)]
    mass = [_floored(j0 + j1) for j0, j1 in joint]
    total = mass[0] + mass[1]
    mu = np.array([[mass[0] / total, mass[1] / total]])
    beta_mode = [(j0 / m, j1 / m) for (j0, j1), m in zip(joint, mass, strict=True)]
    vbar, spread, miss = [], [], []
    for (dx, dy), (b0, b1) in zip(vs, beta_mode, strict=True):
        vx, vy = 0.0 + b1 * dx, 0.0 + b1 * dy  # v̄ = Σ_m β_m v_m, a one-term matmul (0 + product)
        wx, wy = b1 * dx, b1 * dy
        vbar.append((vx, vy))
        spread.append(((0.0 + dx * wx - vx * vx, 0.0 + dx * wy - vx * vy),
                       (0.0 + dy * wx - vy * vx, 0.0 + dy * wy - vy * vy)))
        miss.append([[1.0 - b0]])
    x, P = _pda_gain_update(pred, np.array([vbar]), np.array([spread]), np.array([miss]))
    return x, P, mu


def _floored(m: float) -> float:
    """np.maximum(m, MU_FLOOR) of one float (NaN stays NaN, as numpy's maximum)."""
    return MU_FLOOR if m < MU_FLOOR else m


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


def combined_likelihood(cbar: F64, lik: F64) -> F64:
    """The mode-combined likelihood L_tm = Σ_j c̄_tj N_tjm (T, M) of the likelihoods ``lik`` (T, r, M)."""
    return (cbar[:, None, :] @ lik)[:, 0, :]


def mode_association_probabilities(beta: F64, cbar: F64, lik: F64, L: F64 | None = None) -> tuple[F64, F64]:
    """The IMM-JPDA coupling for mode probabilities and mode-conditioned association probabilities.

    ``beta`` (T, M+1) are the JPDA marginals of a track (column 0: no measurement of this track), computed
    with the mode-combined likelihood L_tm = Σ_j c̄_tj N_tjm. Given the association θ_m, the mode posterior
    is P(j | θ_m) = c̄_j N_jm / L_m (m ≥ 1) and P(j | θ_0) = c̄_j (a miss says nothing about the mode), so

        P(θ_m, j) = β_m c̄_j N_jm / L_m,  P(θ_0, j) = β_0 c̄_j,
        μ_j = Σ_m P(θ_m, j)            (the updated mode probability, step 5)
        β_m^j = P(θ_m, j) / μ_j        (the mode-conditioned marginals β_m^i of eq. 9 and 11)

    With one certain measurement (β_1 = 1) this is the IMM update μ_j ∝ c̄_j N_j. Returns μ (T, r) and
    β^j (T, r, M+1); ``L``: :func:`combined_likelihood`, when the caller has it."""
    if L is None:
        L = combined_likelihood(cbar, lik)
    ratio = np.divide(beta[:, None, 1:], L[:, None, :], out=np.zeros(lik.shape), where=L[:, None, :] > 0)
    joint = np.empty((lik.shape[0], lik.shape[1], lik.shape[2] + 1))
    joint[:, :, 0] = beta[:, None, 0] * cbar
    joint[:, :, 1:] = cbar[:, :, None] * lik * ratio
    mass = np.maximum(joint.sum(axis=2), MU_FLOOR)
    mu = mass / mass.sum(axis=1, keepdims=True)
    beta_mode = joint / mass[:, :, None]
    return mu, beta_mode


def update_pda(pred: Prediction, v: F64, beta_mode: F64) -> tuple[F64, F64]:
    """Mode-matched PDA update (Bar-Shalom & Tse) of every mode with its own β^j (T, r, M+1) (step 4):

        v̄ = Σ_m β_m v_m,  K = P Hᵀ S⁻¹,  x⁺ = x + K v̄,
        P⁺ = P − (1 − β_0) K S Kᵀ + K [Σ_m β_m v_m v_mᵀ − v̄ v̄ᵀ] Kᵀ.
    """
    b = beta_mode[..., None, 1:]  # (T, r, 1, M): sums over m as batched matrix products
    vbar = (b @ v)[..., 0, :]
    spread = v.swapaxes(-1, -2) @ (beta_mode[..., 1:, None] * v) - vbar[..., :, None] * vbar[..., None, :]
    return _pda_gain_update(pred, vbar, spread, (1.0 - beta_mode[..., 0])[..., None, None])


def _pda_gain_update(pred: Prediction, vbar: F64, spread: F64, detected: F64) -> tuple[F64, F64]:
    """x⁺, P⁺ of :func:`update_pda` from v̄ (T, r, 2), the spread of the innovations (T, r, 2, 2) and
    1 − β_0 (T, r, 1, 1)."""
    PHt = pred.P[..., :, models.IX:models.IY + 1:models.IY - models.IX]  # P Hᵀ (T, r, 5, 2)
    K = PHt @ pred.Sinv
    x = pred.x + np.einsum("tjab,tjb->tja", K, vbar)
    KSKt = K @ PHt.swapaxes(-1, -2)  # K S Kᵀ = P Hᵀ S⁻¹ H P
    Kt = K.swapaxes(-1, -2)
    P = pred.P - detected * KSKt + K @ spread @ Kt
    P = 0.5 * (P + P.swapaxes(-1, -2))
    return x, P


def combine(x: F64, P: F64, mu: F64) -> tuple[F64, F64]:
    """Combined estimate x̄ (T, 5), P̄ (T, 5, 5) of the modes (step 5)."""
    T, r, d = x.shape
    m = mu[:, None, :]  # (T, 1, r)
    xbar = (m @ x)[:, 0, :]
    dx = x - xbar[:, None, :]
    Pbar = (m @ P.reshape(T, r, d * d)).reshape(T, d, d) + (dx * mu[..., None]).swapaxes(-1, -2) @ dx
    return xbar, Pbar


def update_single(pred: Prediction, z: F64) -> tuple[F64, F64, F64]:
    """IMM update of each track t with its own certain measurement z[t] (T, 2): no clutter, P_D = 1.
    The PDA update with β = [0, 1]; returns mode-matched x, P and μ."""
    if z.shape[0] == 1:
        try:
            return _update_single_one(pred, z)
        except (ArithmeticError, ValueError):  # see the single-track section: the batched code decides
            pass
    return _update_single_batched(pred, z)


def _update_single_batched(pred: Prediction, z: F64) -> tuple[F64, F64, F64]:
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
