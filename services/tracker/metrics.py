"""Live tracking metrics of the paper's appendix: RMS prediction error (eq. 9) and the time-averaged
normalised innovation squared (eq. 10–11) with its chi-square band.

Notation for N tracks (the confirmed tracks with at least one gated measurement this frame), modes j and
measurements m: v_m^j innovation of measurement m against mode j's predicted measurement, μ^j the updated
mode probability, β_m^j the mode-conditioned association probability
(:func:`services.tracker.imm.mode_association_probabilities`) and c^j = Σ_{m≥1} β_m^j, so the weights
μ^j β_m^j / c^j of a track sum to one over (m, j).

- eq. 9:  σ_RMS(k) = sqrt( (1/N) Σ_n Σ_m Σ_j μ^j β_m^j / c^j ‖v_m^j‖² )
- eq. 11: ε^n(k) = v̄ᵀ S̄⁻¹ v̄ with v̄ = Σ_m Σ_j μ^j β_m^j / c^j v_m^j and S̄ = Σ_j μ^j S^j
- eq. 10: ε̄(k) = Σ_{K frames} Σ_n ε^n / Σ_{K frames} N_k, the mean over the last K = 20 frames (the
  appendix's (1/K)(1/N) ΣΣ when N is constant).

For a consistent filter each ε^n is χ² with 2 degrees of freedom (the measurement dimension), so
(Σ N_k) ε̄ is χ² with dof = 2 Σ_k N_k (= 2·N·K for constant N). The band is the two-sided 95 % probability
region of that statistic (Bar-Shalom, Li & Kirubarajan 2001, §5.4.2; DESIGN §6 "95 % chi-square band"):
``[χ²⁻¹_dof(0.025), χ²⁻¹_dof(0.975)] / Σ N_k``, 2.5 % in each tail (metrics.json ``nis.lower`` /
``nis.upper``), so a consistent filter is inside 95 % of the time. (The quantiles 0.05 and 0.95 would be
a 90 % region; the paper draws only the upper bound of its one-sided 95 % region, χ²⁻¹_dof(0.95) / Σ N_k,
which lies inside this band.)
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from services.tracker.chi_square import chi2_ppf

F64 = NDArray[np.float64]
B1 = NDArray[np.bool_]

NIS_WINDOW = 20
MEAS_DIM = 2


def innovation_weights(mu: F64, beta_mode: F64) -> F64:
    """μ^j β_m^j / c^j (T, r, M), normalised so each track's weights sum to one (0 for a track with no
    measurement)."""
    b = beta_mode[..., 1:]
    c = b.sum(axis=2, keepdims=True)
    w = mu[:, :, None] * np.divide(b, c, out=np.zeros(b.shape), where=c > 0)
    total = w.sum(axis=(1, 2), keepdims=True)
    return np.divide(w, total, out=np.zeros(w.shape), where=total > 0)


def frame_metrics(mu: F64, beta_mode: F64, v: F64, S: F64 | None) -> tuple[float, F64]:
    """σ_RMS of eq. 9 and ε^n of eq. 11 (T,) of the given tracks in one pass (ε empty without S)."""
    if mu.shape[0] == 0:
        return float("nan"), np.zeros(0)
    T, r, M = beta_mode.shape[0], beta_mode.shape[1], beta_mode.shape[2] - 1
    w = innovation_weights(mu, beta_mode).reshape(T, 1, r * M)
    vf = v.reshape(T, r * M, 2)
    # |v|² = vx·vx + vy·vy by columns: the value of (vf * vf).sum(axis=-1), whose last axis of two numpy
    # reduces several times slower
    terms = w[:, 0, :] * (vf[:, :, 0] * vf[:, :, 0] + vf[:, :, 1] * vf[:, :, 1])
    rms = float(np.sqrt(terms.sum() / terms.size * r * M))  # the mean as np.mean takes it, without its wrapper
    if S is None:
        return rms, np.zeros(0)
    vbar = (w @ vf)[:, 0, :]
    Sbar = (mu[:, None, :] @ S.reshape(T, r, 4)).reshape(T, 2, 2)
    a, b, d = Sbar[:, 0, 0], Sbar[:, 0, 1], Sbar[:, 1, 1]
    eps = (d * vbar[:, 0] ** 2 - 2.0 * b * vbar[:, 0] * vbar[:, 1] + a * vbar[:, 1] ** 2) / (a * d - b * b)
    return rms, eps


@lru_cache(maxsize=4096)
def nis_band(n_terms: int, confidence: float = 0.95, dim: int = MEAS_DIM) -> tuple[float, float]:
    """(lower, upper) of the time-averaged NIS over ``n_terms`` = Σ_k N_k track-frames: the two-sided
    ``confidence`` region χ²⁻¹_dof(α/2) / n, χ²⁻¹_dof(1 − α/2) / n with α = 1 − confidence, dof = dim · n.

    The quantiles of an even dof come from :mod:`services.tracker.chi_square` (the number of
    ``scipy.stats.chi2.ppf`` without importing scipy into the tracker: tests compare the two)."""
    if n_terms <= 0:
        return float("nan"), float("nan")
    tail = 0.5 * (1.0 - confidence)
    dof = dim * n_terms
    return chi2_ppf(dof, tail) / n_terms, chi2_ppf(dof, 1.0 - tail) / n_terms


def nis_upper_one_sided(n_terms: int, confidence: float = 0.95, dim: int = MEAS_DIM) -> float:
    """The paper's Fig. 6 bound: the upper end of the one-sided ``confidence`` region of the time-averaged
    NIS over ``n_terms`` track-frames, χ²⁻¹_dof(confidence) / n with dof = dim · n (below the two-sided
    band's upper end, χ²⁻¹_dof(1 − α/2) / n)."""
    if n_terms <= 0:
        return float("nan")
    return chi2_ppf(dim * n_terms, confidence) / n_terms


def terms_of_band(upper: float, confidence: float = 0.95, max_terms: int = 20 * 400) -> int:
    """Σ N_k of a frame from the upper end of its two-sided band (:func:`nis_band`, which the tracker
    reports per frame): the band's upper end falls strictly with n, so n is the one whose band it is
    (0 when none matches, or for NaN). Found by bisection on :func:`nis_band` (cached), so only the
    ~13 bands on the way are computed, not all ``max_terms``."""
    if not math.isfinite(upper):
        return 0
    lo, hi = 1, max_terms  # the first n whose upper end is ≤ upper (max_terms if none)
    while lo < hi:
        mid = (lo + hi) // 2
        if nis_band(mid, confidence)[1] > upper:
            lo = mid + 1
        else:
            hi = mid
    # the nearest upper end is that of lo or of lo − 1 (the smaller n on a tie)
    n = lo
    if lo > 1 and abs(nis_band(lo - 1, confidence)[1] - upper) <= abs(nis_band(lo, confidence)[1] - upper):
        n = lo - 1
    return n if abs(nis_band(n, confidence)[1] - upper) <= 1e-9 * max(upper, 1.0) else 0


def nis_band_scipy(n_terms: int, confidence: float = 0.95, dim: int = MEAS_DIM) -> tuple[float, float]:
    """:func:`nis_band` through ``scipy.stats.chi2.ppf`` (the reference; imported here, not at start-up)."""
    from scipy.stats import chi2

    dof = dim * n_terms
    tail = 0.5 * (1.0 - confidence)
    return float(chi2.ppf(tail, dof) / n_terms), float(chi2.ppf(1.0 - tail, dof) / n_terms)


@dataclass
class NisWindow:
    """Sums of ε^n and counts N_k of the last K frames, for eq. 10."""

    K: int = NIS_WINDOW
    confidence: float = 0.95
    sums: deque[float] = field(default_factory=deque)
    counts: deque[int] = field(default_factory=deque)

    def add(self, eps: F64) -> None:
        """Add the ε^n of one frame (any number of tracks, possibly none)."""
        eps = np.asarray(eps)
        self.sums.append(float(eps.sum()))
        self.counts.append(eps.size)
        while len(self.sums) > self.K:
            self.sums.popleft()
            self.counts.popleft()

    def value(self) -> tuple[float, float, float]:
        """(ε̄ of eq. 10, lower, upper); NaN when the window holds no track."""
        n = sum(self.counts)
        if n == 0:
            return float("nan"), float("nan"), float("nan")
        lower, upper = nis_band(n, self.confidence)
        return sum(self.sums) / n, lower, upper
