"""Motion models of the JPDA-IMM tracker (paper section IV): constant velocity (CV) and coordinated turn (CT).

Common state of every mode: ``[x, vx, y, vy, ω]`` in the absolute frame (m, m/s, rad/s). CV holds ω at
zero (its transition zeroes the ω row and it adds no ω noise); CT turns the velocity at the constant rate ω
(Bar-Shalom, Li, Kirubarajan 2001, §11.7.1). CT is nonlinear in ω and is handled as an EKF with the exact
Jacobian; the ω-dependent coefficients ``sin(ωT)/ω``, ``(1 − cos ωT)/ω`` and their ω-derivatives switch to
their Taylor series for ``|ωT| < CT_SERIES_LIMIT`` so that the transition and Jacobian are exact (to
rounding) at and near ω = 0, where CT becomes CV with ω kept.

Everything is batched over T tracks: states ``(T, 5)``, covariances ``(T, 5, 5)``.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

STATE_DIM = 5
MEAS_DIM = 2
IX, IVX, IY, IVY, IW = range(STATE_DIM)

#: Measurement matrix: the centre of gravity of a cluster measures (x, y).
H: F64 = np.array([[1.0, 0.0, 0.0, 0.0, 0.0],
                   [0.0, 0.0, 1.0, 0.0, 0.0]])

#: Below this |ωT| the CT coefficients use their Taylor series (5 terms: truncation < 1e-17 relative).
CT_SERIES_LIMIT = 0.05


def cv_transition(dt: float) -> F64:
    """F of the CV model (5, 5): x += vx·dt, y += vy·dt, ω ← 0. Read-only (cached per dt)."""
    return _cv_transition(float(dt))


@lru_cache(maxsize=256)
def _cv_transition(dt: float) -> F64:
    F = np.eye(STATE_DIM)
    F[IX, IVX] = dt
    F[IY, IVY] = dt
    F[IW, IW] = 0.0
    F.flags.writeable = False
    return F


def white_noise_acceleration(dt: float, q: float) -> F64:
    """Q of one axis (position, velocity) for continuous white-noise acceleration of PSD q (m²/s³)."""
    return q * np.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]])


@lru_cache(maxsize=256)
def _cv_process_noise(dt: float, q: float) -> F64:
    Q = _wna_q(dt, q)
    Q.flags.writeable = False
    return Q


def cv_process_noise(dt: float, q: float) -> F64:
    """Q of the CV model (5, 5): white-noise acceleration on x and y, none on ω (held at 0). Read-only
    (cached per dt: scan periods repeat)."""
    return _cv_process_noise(float(dt), float(q))


def _wna_q(dt: float, q: float) -> F64:
    Q = np.zeros((STATE_DIM, STATE_DIM))
    Qa = white_noise_acceleration(dt, q)
    Q[np.ix_([IX, IVX], [IX, IVX])] = Qa
    Q[np.ix_([IY, IVY], [IY, IVY])] = Qa
    return Q


def ct_process_noise(dt: float, q: float, q_omega: float) -> F64:
    """Q of the CT model (5, 5): white-noise acceleration (PSD q) on x and y, turn-rate random walk
    (PSD q_omega, rad²/s³) on ω. Read-only (cached)."""
    return _ct_process_noise(float(dt), float(q), float(q_omega))


@lru_cache(maxsize=256)
def _ct_process_noise(dt: float, q: float, q_omega: float) -> F64:
    Q = _wna_q(dt, q)
    Q[IW, IW] = q_omega * dt
    Q.flags.writeable = False
    return Q


#: Taylor coefficients in u² of a/T, b/(T u), (da/dω)/(T² u) and (db/dω)/T² (see ct_coefficients).
_SERIES = np.array([[1.0, -1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0, 1.0 / 362880.0],
                    [0.5, -1.0 / 24.0, 1.0 / 720.0, -1.0 / 40320.0, 1.0 / 3628800.0],
                    [-1.0 / 3.0, 1.0 / 30.0, -1.0 / 840.0, 1.0 / 45360.0, -1.0 / 3991680.0],
                    [0.5, -1.0 / 8.0, 1.0 / 144.0, -1.0 / 5760.0, 1.0 / 403200.0]])
_POWERS = np.arange(5)[:, None]


def ct_coefficients(omega: F64, dt: float) -> tuple[F64, F64, F64, F64, F64, F64]:
    """sin(ωT), cos(ωT), a = sin(ωT)/ω, b = (1 − cos ωT)/ω, da/dω and db/dω, batched over ω (T,).

    Series near ω = 0 (u = ωT):
    a = T(1 − u²/6 + u⁴/120 − u⁶/5040 + u⁸/362880),
    b = T(u/2 − u³/24 + u⁵/720 − u⁷/40320 + u⁹/3628800),
    da/dω = T²(−u/3 + u³/30 − u⁵/840 + u⁷/45360 − u⁹/3991680),
    db/dω = T²(1/2 − u²/8 + u⁴/144 − u⁶/5760 + u⁸/403200).
    """
    omega = np.asarray(omega, dtype=float)
    u = omega * dt
    s, c = np.sin(u), np.cos(u)
    small = np.abs(u) < CT_SERIES_LIMIT
    n_small = int(np.count_nonzero(small))
    if n_small:
        u2 = u * u
        poly = _SERIES @ (u2[None, :] ** _POWERS)  # polynomials in u² (4, T)
        a_s, b_s = dt * poly[0], (dt * u) * poly[1]
        da_s, db_s = (dt * dt * u) * poly[2], (dt * dt) * poly[3]
        if n_small == u.size:
            return s, c, a_s, b_s, da_s, db_s
        omega = np.where(small, 1.0, omega)  # safe divisor; the small entries are replaced below
    one_minus_c = 2.0 * np.sin(0.5 * u) ** 2  # 1 − cos u without cancellation
    inv_w = 1.0 / omega
    inv_w2 = inv_w * inv_w
    a, b = s * inv_w, one_minus_c * inv_w
    da, db = (u * c - s) * inv_w2, (u * s - one_minus_c) * inv_w2
    if n_small:
        a, b = np.where(small, a_s, a), np.where(small, b_s, b)
        da, db = np.where(small, da_s, da), np.where(small, db_s, db)
    return s, c, a, b, da, db


def ct_transition(x: F64, dt: float) -> F64:
    """f(x) of the CT model, batched (T, 5) → (T, 5)."""
    return _ct_transition(x, ct_coefficients(x[:, IW], dt))


def _ct_transition(x: F64, coef: tuple[F64, F64, F64, F64, F64, F64]) -> F64:
    s, c, a, b, _, _ = coef
    vx, vy = x[:, IVX], x[:, IVY]
    out = np.empty_like(x)
    out[:, IX] = x[:, IX] + a * vx - b * vy
    out[:, IVX] = c * vx - s * vy
    out[:, IY] = x[:, IY] + b * vx + a * vy
    out[:, IVY] = s * vx + c * vy
    out[:, IW] = x[:, IW]
    return out


def ct_jacobian(x: F64, dt: float) -> F64:
    """∂f/∂x of the CT model at x, batched (T, 5) → (T, 5, 5); exact, including the ω column."""
    return _ct_jacobian(x, dt, ct_coefficients(x[:, IW], dt))


def _ct_jacobian(x: F64, dt: float, coef: tuple[F64, F64, F64, F64, F64, F64]) -> F64:
    s, c, a, b, da, db = coef
    vx, vy = x[:, IVX], x[:, IVY]
    F = np.zeros((x.shape[0], STATE_DIM, STATE_DIM))
    F[:, IX, IX] = 1.0
    F[:, IX, IVX] = a
    F[:, IX, IVY] = -b
    F[:, IX, IW] = da * vx - db * vy
    F[:, IVX, IVX] = c
    F[:, IVX, IVY] = -s
    F[:, IVX, IW] = -dt * (s * vx + c * vy)
    F[:, IY, IY] = 1.0
    F[:, IY, IVX] = b
    F[:, IY, IVY] = a
    F[:, IY, IW] = db * vx + da * vy
    F[:, IVY, IVX] = s
    F[:, IVY, IVY] = c
    F[:, IVY, IW] = dt * (c * vx - s * vy)
    F[:, IW, IW] = 1.0
    return F


def cv_predict(x: F64, P: F64, dt: float, Q: F64) -> tuple[F64, F64]:
    """Kalman prediction with the CV model, batched: x (T, 5), P (T, 5, 5)."""
    F = cv_transition(dt)
    return x @ F.T, F @ P @ F.T + Q


def ct_predict(x: F64, P: F64, dt: float, Q: F64) -> tuple[F64, F64]:
    """EKF prediction with the CT model, batched: x ← f(x), P ← J P Jᵀ + Q with J = ∂f/∂x at the prior x."""
    if x.shape[0] == 1:
        return _ct_predict_one(x, P, dt, Q)
    coef = ct_coefficients(x[:, IW], dt)
    J = _ct_jacobian(x, dt, coef)
    return _ct_transition(x, coef), J @ P @ J.swapaxes(-1, -2) + Q


def _ct_predict_one(x: F64, P: F64, dt: float, Q: F64) -> tuple[F64, F64]:
    """:func:`ct_predict` for one track (x (1, 5)) in scalar arithmetic: the same IEEE operations in the
    same order as the batched code (elementwise numpy ops on one element are plain double operations, and
    ``math.sin``/``math.cos`` are the libm functions numpy calls), so the results are identical; the series
    polynomial and J P Jᵀ keep the batched numpy calls. Some 30 small numpy calls fewer per cycle."""
    x0, vx, y0, vy, w = x[0].tolist()
    u = w * dt
    s, c = math.sin(u), math.cos(u)
    if abs(u) < CT_SERIES_LIMIT:  # ct_coefficients' series branch (eq. in its docstring)
        poly = _SERIES @ (np.array([[u * u]]) ** _POWERS)
        a, b = dt * float(poly[0, 0]), (dt * u) * float(poly[1, 0])
        da, db = (dt * dt * u) * float(poly[2, 0]), (dt * dt) * float(poly[3, 0])
    else:
        h = math.sin(0.5 * u)
        one_minus_c = 2.0 * (h * h)
        inv_w = 1.0 / w
        inv_w2 = inv_w * inv_w
        a, b = s * inv_w, one_minus_c * inv_w
        da, db = (u * c - s) * inv_w2, (u * s - one_minus_c) * inv_w2
    J = np.array([[[1.0, a, 0.0, -b, da * vx - db * vy],
                   [0.0, c, 0.0, -s, -dt * (s * vx + c * vy)],
                   [0.0, b, 1.0, a, db * vx + da * vy],
                   [0.0, s, 0.0, c, dt * (c * vx - s * vy)],
                   [0.0, 0.0, 0.0, 0.0, 1.0]]])
    xp = np.array([[x0 + a * vx - b * vy, c * vx - s * vy, y0 + b * vx + a * vy, s * vx + c * vy, w]])
    return xp, J @ P @ J.swapaxes(-1, -2) + Q
