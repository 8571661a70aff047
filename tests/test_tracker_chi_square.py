"""The chi-square quantiles of an even dof without scipy (services/tracker/chi_square.py) against scipy over
the NIS band's whole range (n = 1 … 8000 track-frames, 20 frames × 400 tracks) and against 50-digit values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import gammainc, gammaincc, gammaincinv

from services.tracker import chi_square, metrics

#: P⁻¹(n, p) to 50 digits (mpmath: findroot of gammainc(n, 0, x, regularized=True) − p), rounded once
REFERENCE = {
    (1, 0.025): 0.025317807984289876, (1, 0.975): 3.6888794541139354, (1, 0.95): 2.99573227355399,
    (1, 0.99): 4.605170185988091, (2, 0.025): 0.2422092785439649, (2, 0.975): 5.571643390938897,
    (2, 0.95): 4.743864518390577, (2, 0.99): 6.638352067993811, (10, 0.025): 4.7953886961324335,
    (10, 0.975): 17.08480345141917, (10, 0.95): 15.70521642211546, (10, 0.99): 18.783117393312523,
    (137, 0.025): 115.02053443379857, (137, 0.975): 160.87277469073766, (137, 0.95): 156.80405236922184,
    (137, 0.99): 165.69012159731514, (1000, 0.025): 938.9730184076952, (1000, 0.975): 1062.9211512248878,
    (1000, 0.95): 1052.5771180823206, (1000, 0.99): 1075.032832086435, (8000, 0.025): 7825.6445588559955,
    (8000, 0.975): 8176.249729998819, (8000, 0.95): 8147.68649782313, (8000, 0.99): 8209.544346690114,
}
BAND_TERMS = 20 * 400


def test_quantiles_of_the_two_sided_band_equal_scipys_for_every_n_of_the_range() -> None:
    n = np.arange(1, BAND_TERMS + 1)
    for p in (0.025, 0.975):
        ours = np.array([chi_square.gamma_quantile(int(k), p) for k in n])
        np.testing.assert_allclose(ours, gammaincinv(n.astype(float), p), rtol=1e-12, atol=0.0)


@pytest.mark.parametrize("p", [0.95, 0.99, 0.05, 0.01, 0.5, 0.9, 0.1, 0.999, 0.001, 1e-6, 1.0 - 1e-6])
def test_quantiles_equal_scipys_at_other_probabilities(p: float) -> None:
    n = np.unique(np.r_[np.arange(1, 201), np.geomspace(200, BAND_TERMS, 60).round()]).astype(int)
    ours = np.array([chi_square.gamma_quantile(int(k), p) for k in n])
    np.testing.assert_allclose(ours, gammaincinv(n.astype(float), p), rtol=1e-12, atol=0.0)


def test_quantiles_are_within_two_ulp_of_the_exact_values() -> None:
    for (n, p), exact in REFERENCE.items():
        assert abs(chi_square.gamma_quantile(n, p) - exact) <= 2 * math.ulp(exact), (n, p)


def test_tails_equal_scipys_incomplete_gamma_on_both_sides_of_the_switch() -> None:
    for n in (1, 2, 5, 30, 400, 8000):
        s = math.sqrt(n)
        # around the quantiles (far out, scipy's tails are the less accurate: Q(400, 1200) is 4e-12 off)
        for x in (n - 5 * s, n - 2 * s, n - 1e-9, float(n), n + 2 * s, n + 5 * s):
            if x <= 0:
                continue
            lower, upper, density = chi_square.gamma_tails(n, x)
            assert lower == pytest.approx(gammainc(n, x), rel=1e-13, abs=1e-300)
            assert upper == pytest.approx(gammaincc(n, x), rel=1e-13, abs=1e-300)
            assert density == pytest.approx(math.exp((n - 1) * math.log(x) - x - math.lgamma(n)), rel=1e-9)


def test_edges_and_odd_dof() -> None:
    assert chi_square.gamma_quantile(3, 0.0) == 0.0
    assert chi_square.gamma_quantile(3, 1.0) == math.inf
    assert math.isnan(chi_square.gamma_quantile(3, math.nan))
    assert math.isnan(chi_square.gamma_quantile(0, 0.5))
    assert chi_square.chi_square_quantile(2, 0.95) == pytest.approx(-2.0 * math.log(0.05), rel=1e-15)
    with pytest.raises(ValueError):
        chi_square.chi_square_quantile(3, 0.95)


def test_the_band_of_an_odd_dimension_still_comes_from_scipy() -> None:
    from scipy.stats import chi2

    lower, upper = metrics.nis_band(5, dim=3)
    assert lower == pytest.approx(chi2.ppf(0.025, 15) / 5, rel=1e-12)
    assert upper == pytest.approx(chi2.ppf(0.975, 15) / 5, rel=1e-12)


def test_bands_of_runs_scored_with_scipy_give_back_their_number_of_terms() -> None:
    """A metrics file written while the band came from scipy.special maps to the same Σ N_k: the bands
    differ in the last bits at most, far inside terms_of_band's tolerance."""
    for n in (1, 2, 3, 19, 20, 41, 157, 400, 1999, 4000, 7999, BAND_TERMS):
        scipy_upper = 2.0 * float(gammaincinv(float(n), 0.975)) / n
        assert metrics.terms_of_band(scipy_upper) == n
    assert metrics.terms_of_band(metrics.nis_band(BAND_TERMS + 1)[1]) == 0  # beyond max_terms
    assert metrics.terms_of_band(100.0) == 0
