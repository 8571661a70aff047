"""Chi-square quantiles of an even number of degrees of freedom without scipy (pure: the standard library;
scipy only for an odd one, :func:`chi2_ppf`).

The tracker needs χ²⁻¹_dof(p) for its NIS band (dof = 2 Σ_k N_k, services/tracker/metrics.py) and its gate
(dof = 2, services/tracker/jpda.py). χ²⁻¹_dof(p) = 2 P⁻¹(dof/2, p) with P the regularised lower incomplete
gamma function, and for an integer shape n = dof/2 (the Erlang law) P is a Poisson tail:

    P(n, x) = Σ_{k≥n} e^{−x} x^k / k!,     Q(n, x) = 1 − P(n, x) = Σ_{k<n} e^{−x} x^k / k!.

``scipy.special.gammaincinv`` computes the same number, but importing scipy.special costs a service ~25 MB
of resident memory (docs/performance.md, issue 21). Here each tail is one Poisson probability times a sum
of positive ratios (no cancellation), the probability in Loader's saddle-point form (Loader 2000, "Fast and
accurate computation of binomial probabilities"; R's ``dpois``), which stays accurate to a few ulp for
n ≈ x ≈ 8000 where e^{−x} x^n / n! taken from logarithms would lose ~11 digits. The quantile is Halley's
iteration from the Wilson–Hilferty start, inside a bracket that only shrinks. Tests compare it with scipy's
over the band's whole range (n = 1 … 8000) and with 40-digit values.
"""

from __future__ import annotations

import math

#: stirlerr(k) = ln k! − (k + ½) ln k + k − ½ ln 2π for k = 1 … 15 (40-digit values rounded; index 0 unused),
#: where the Stirling series below is not yet accurate to the last bit
_STIRLERR = (math.nan, 0.08106146679532726, 0.0413406959554093, 0.02767792568499834, 0.020790672103765093,
             0.016644691189821193, 0.013876128823070748, 0.01189670994589177, 0.010411265261972096,
             0.009255462182712733, 0.00833056343336287, 0.007573675487951841, 0.00694284010720953,
             0.006408994188004207, 0.0059513701127588475, 0.005554733551962801)
_TWO_PI = 2.0 * math.pi
#: a tail's sum stops when the rest is below this fraction of it (a quarter of an ulp of 1)
_SUM_TOL = 2.0**-55
_MAX_STEPS = 60


def _stirlerr(k: int) -> float:
    """ln k! − (k + ½) ln k + k − ½ ln 2π: the table, then the Stirling series with as many terms as k needs."""
    if k <= 15:
        return _STIRLERR[k]
    s0, s1, s2, s3, s4 = 1.0 / 12, 1.0 / 360, 1.0 / 1260, 1.0 / 1680, 1.0 / 1188
    kk = float(k) * k
    if k > 500:
        return (s0 - s1 / kk) / k
    if k > 80:
        return (s0 - (s1 - s2 / kk) / kk) / k
    if k > 35:
        return (s0 - (s1 - (s2 - s3 / kk) / kk) / kk) / k
    return (s0 - (s1 - (s2 - (s3 - s4 / kk) / kk) / kk) / kk) / k


def _bd0(k: int, lam: float) -> float:
    """k ln(k/λ) + λ − k, the deviance term of the saddle-point form, by its series when k ≈ λ."""
    d = k - lam
    if abs(d) < 0.1 * (k + lam):
        v = d / (k + lam)
        s = d * v
        ej = 2.0 * k * v
        v *= v
        j = 1
        while True:  # s = (k − λ) v + 2k Σ_j v^{2j+1} / (2j + 1), v = (k − λ)/(k + λ)
            ej *= v
            s1 = s + ej / (2 * j + 1)
            if s1 == s:
                return s1
            s = s1
            j += 1
    return k * math.log1p(d / lam) - d


def poisson_pmf(k: int, lam: float) -> float:
    """e^{−λ} λ^k / k! (Loader's saddle-point form: exp(−stirlerr(k) − bd0(k, λ)) / √(2πk))."""
    if k == 0:
        return math.exp(-lam)
    return math.exp(-_stirlerr(k) - _bd0(k, lam)) / math.sqrt(_TWO_PI * k)


def gamma_tails(n: int, x: float) -> tuple[float, float, float]:
    """(P(n, x), Q(n, x), the Gamma(n) density x^{n−1} e^{−x} / (n−1)!) for an integer n ≥ 1 and x > 0.

    The smaller tail is summed, the other is one minus it: below x = n (P ≲ 0.63 there) P = p(n) Σ_j
    Π_{i≤j} x/(n+i), above it Q = p(n−1) Σ_j Π_{i≤j} (n−i)/x, with p(k) the Poisson probability of k; both
    sums have positive terms with falling ratios, and stop once their geometric bound of the rest is
    negligible."""
    density = poisson_pmf(n - 1, x)
    s = t = 1.0
    if x < n:
        j = n + 1
        while True:
            r = x / j
            t *= r
            s += t
            if t <= _SUM_TOL * s * (1.0 - r):
                break
            j += 1
        lower = density * x / n * s
        return lower, 1.0 - lower, density
    j = n - 1
    while j > 0:
        r = j / x
        t *= r
        s += t
        if t <= _SUM_TOL * s * (1.0 - r):
            break
        j -= 1
    upper = density * s
    return 1.0 - upper, upper, density


def _normal_quantile_start(p: float) -> float:
    """Φ⁻¹(p) within 4.5e-4 (Abramowitz & Stegun 26.2.23): a starting point, not a result."""
    t = math.sqrt(-2.0 * math.log(min(p, 1.0 - p)))
    z = t - (2.515517 + t * (0.802853 + t * 0.010328)) / (1.0 + t * (1.432788 + t * (0.189269 + t * 0.001308)))
    return z if p > 0.5 else -z


def gamma_quantile(n: int, p: float) -> float:
    """P⁻¹(n, p) for an integer shape n ≥ 1: the x with P(n, x) = p (``scipy.special.gammaincinv(n, p)``).

    For p > ½ the upper tail Q(n, x) = 1 − p is solved instead (1 − p is exact there), so a quantile near
    one loses nothing. Halley's step uses f″/f′ = (n − 1)/x − 1 of the Gamma density; a step that leaves the
    bracket of the root known so far is replaced by its midpoint (or a doubling while no upper end is
    known)."""
    if not (n >= 1 and 0.0 <= p <= 1.0):
        return math.nan
    if p == 0.0:
        return 0.0
    if p == 1.0:
        return math.inf
    upper_tail = p > 0.5
    target = 1.0 - p if upper_tail else p
    z = _normal_quantile_start(p)
    c = 1.0 - 1.0 / (9.0 * n) + z / (3.0 * math.sqrt(n))
    # Wilson–Hilferty; where it fails (few dof, a far lower tail) the small-x law P ≈ x^n / n!
    x = n * c**3 if c > 0.0 else math.exp((math.log(p) + math.lgamma(n + 1.0)) / n)
    lo, hi = 0.0, math.inf
    for _ in range(_MAX_STEPS):
        lower, upper, density = gamma_tails(n, x)
        # f(x) = P(n, x) − p, rising in x, from the tail that is small at the root
        f = target - upper if upper_tail else lower - target
        if f == 0.0 or density == 0.0:
            return x
        if f < 0.0:
            lo = x
        else:
            hi = x
        newton = f / density
        step = newton / (1.0 - 0.5 * newton * ((n - 1) / x - 1.0))
        x_new = x - step
        if abs(step) <= 4.0 * math.ulp(x):  # converged: the rest is below the tails' own rounding
            return x_new
        if not lo < x_new < hi:
            x_new = 0.5 * (lo + hi) if math.isfinite(hi) else 2.0 * x
        x = x_new
    return x


def chi_square_quantile(dof: int, p: float) -> float:
    """χ²⁻¹_dof(p) for an even ``dof`` ≥ 2: 2 P⁻¹(dof/2, p) (``scipy.stats.chi2.ppf(p, dof)``)."""
    if dof < 2 or dof % 2:
        raise ValueError(f"chi_square_quantile needs an even dof >= 2, not {dof}")
    return 2.0 * gamma_quantile(dof // 2, p)


def chi2_ppf(dof: int, p: float) -> float:
    """χ²⁻¹_dof(p) for any dof ≥ 1 (``scipy.stats.chi2.ppf(p, dof)``): :func:`chi_square_quantile` for an even
    dof, scipy.special for an odd one, imported only then (the tracker's dof are even: scipy.special costs a
    service ~25 MB of resident memory, scipy.stats 2–3 s at start-up)."""
    if dof % 2 == 0:
        return chi_square_quantile(dof, p)
    from scipy.special import gammaincinv

    return float(2.0 * gammaincinv(0.5 * dof, p))
