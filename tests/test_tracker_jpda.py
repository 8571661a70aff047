"""JPDA marginals: equal to Stone Soup's brute-force JPDA, EHM equal to enumeration, groups change nothing."""

from __future__ import annotations

import datetime

import numpy as np
import pytest
from stonesoup.dataassociator.probability import JPDA, JPDAwithEHM
from stonesoup.hypothesiser.probability import PDAHypothesiser
from stonesoup.models.measurement.linear import LinearGaussian
from stonesoup.models.transition.linear import CombinedLinearGaussianTransitionModel, ConstantVelocity
from stonesoup.predictor.kalman import KalmanPredictor
from stonesoup.types.detection import Detection
from stonesoup.types.state import GaussianState
from stonesoup.types.track import Track
from stonesoup.updater.kalman import KalmanUpdater

from common.config import IMMParams, JPDAParams
from services.tracker import imm, jpda, models

DT = 0.08
T0 = datetime.datetime(2026, 1, 1)


def random_case(rng: np.random.Generator, n_tracks: int, n_meas: int, spread: float) -> tuple[np.ndarray, ...]:
    """Prior CV states (n, 4) and covariances (n, 4, 4), and measurements (m, 2), crowded together."""
    x = np.zeros((n_tracks, 4))
    x[:, [0, 2]] = rng.uniform(-spread, spread, (n_tracks, 2))
    x[:, [1, 3]] = rng.normal(0.0, 0.5, (n_tracks, 2))
    P = np.empty((n_tracks, 4, 4))
    for t in range(n_tracks):
        A = rng.normal(0.0, 0.15, (4, 4))
        P[t] = A @ A.T + np.diag([0.02, 0.1, 0.02, 0.1])
    z = rng.uniform(-spread - 0.3, spread + 0.3, (n_meas, 2))
    return x, P, z


def ours(x4: np.ndarray, P4: np.ndarray, z: np.ndarray, cfg: JPDAParams, q: float, sigma: float,
         split: bool = True, max_events: int | None = None) -> jpda.Association:
    """Our CV prediction and JPDA on the same priors (ω = 0, no ω uncertainty)."""
    n = x4.shape[0]
    x = np.zeros((n, 5))
    x[:, :4] = x4
    P = np.zeros((n, 5, 5))
    P[:, :4, :4] = P4
    xp, Pp = models.cv_predict(x, P, DT, models.cv_process_noise(DT, q))
    icfg = IMMParams(sigma_z=sigma)
    pred = imm.with_measurement_prediction(xp[:, None], Pp[:, None], np.ones((n, 1)), icfg)
    _, d2, lik = imm.innovations(pred, z)
    gated = d2[:, 0] <= jpda.gate_threshold(cfg.p_gate)
    ell = cfg.p_detect * lik[:, 0] / cfg.clutter_density
    if max_events is not None:
        cfg = cfg.model_copy(update={"enumeration_max_events": max_events})
    return jpda.associate(ell, gated, 1.0 - cfg.p_detect * cfg.p_gate, cfg, split=split)


def stonesoup_beta(x4: np.ndarray, P4: np.ndarray, z: np.ndarray, cfg: JPDAParams, q: float, sigma: float,
                   associator: type = JPDA) -> np.ndarray:
    transition = CombinedLinearGaussianTransitionModel([ConstantVelocity(q), ConstantVelocity(q)])
    measurement = LinearGaussian(ndim_state=4, mapping=(0, 2), noise_covar=sigma**2 * np.eye(2))
    hyp = PDAHypothesiser(predictor=KalmanPredictor(transition), updater=KalmanUpdater(measurement),
                          clutter_spatial_density=cfg.clutter_density, prob_detect=cfg.p_detect,
                          prob_gate=cfg.p_gate)
    tracks = [Track([GaussianState(x4[t].reshape(4, 1), P4[t], timestamp=T0)]) for t in range(len(x4))]
    t1 = T0 + datetime.timedelta(seconds=DT)
    dets = [Detection(z[m].reshape(2, 1), timestamp=t1, measurement_model=measurement) for m in range(len(z))]
    result = associator(hypothesiser=hyp).associate(set(tracks), set(dets), t1)
    beta = np.zeros((len(tracks), len(dets) + 1))
    for t, track in enumerate(tracks):
        for h in result[track]:
            col = 0 if not h else 1 + next(m for m, d in enumerate(dets) if d is h.measurement)
            beta[t, col] = float(h.probability)
    return beta


@pytest.mark.parametrize("seed", range(8))
def test_marginals_equal_stonesoup_brute_force_jpda(seed: int) -> None:
    rng = np.random.default_rng(seed)
    cfg = JPDAParams(p_detect=0.85, p_gate=0.99, clutter_density=0.3)
    x, P, z = random_case(rng, 3, 5, spread=0.4)
    mine = ours(x, P, z, cfg, q=0.3, sigma=0.1)
    ref = stonesoup_beta(x, P, z, cfg, q=0.3, sigma=0.1)
    assert mine.gated.sum() >= 4  # the case must really involve association
    np.testing.assert_allclose(mine.beta, ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(mine.beta.sum(axis=1), 1.0, atol=1e-12)
    # the same on the exact efficient method
    ehm = ours(x, P, z, cfg, q=0.3, sigma=0.1, max_events=0)
    np.testing.assert_allclose(ehm.beta, ref, rtol=0, atol=1e-9)


@pytest.mark.parametrize("seed", range(3))
def test_ehm_equals_enumeration_and_stonesoup_ehm_on_larger_cases(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    cfg = JPDAParams(p_detect=0.9, p_gate=0.99, clutter_density=0.2)
    x, P, z = random_case(rng, 7, 12, spread=0.8)
    ehm = ours(x, P, z, cfg, q=0.3, sigma=0.1, split=False, max_events=0)
    enum = ours(x, P, z, cfg, q=0.3, sigma=0.1, split=False, max_events=10**9)
    assert enum.gated.sum() >= 20
    np.testing.assert_allclose(ehm.beta, enum.beta, rtol=0, atol=1e-12)
    ref = stonesoup_beta(x, P, z, cfg, q=0.3, sigma=0.1, associator=JPDAwithEHM)
    np.testing.assert_allclose(ehm.beta, ref, rtol=0, atol=1e-9)


def test_ehm_handles_a_large_group_exactly() -> None:
    """20 tracks in one chain-shaped group: enumeration is out of reach, EHM agrees with a chain recursion."""
    n = 20
    ell = np.zeros((n, n + 1))
    rng = np.random.default_rng(5)
    for i in range(n):  # track i can take measurement i or i+1: a chain
        ell[i, i], ell[i, i + 1] = rng.uniform(0.5, 50.0, 2)
    miss = np.full(n, 0.1)
    beta = jpda.marginals_ehm(ell, miss)
    np.testing.assert_allclose(beta.sum(axis=1), 1.0, atol=1e-12)
    # brute force on the first 10 tracks alone (the chain breaks where nothing is shared)
    sub = jpda.marginals_enumeration(ell[:10, :11], miss[:10])
    beta10 = jpda.marginals_ehm(ell[:10, :11], miss[:10])
    np.testing.assert_allclose(beta10, sub, rtol=0, atol=1e-12)
    # every measurement is used at most once in total probability
    assert np.all(beta[:, 1:].sum(axis=0) <= 1.0 + 1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_splitting_into_groups_changes_nothing(seed: int) -> None:
    rng = np.random.default_rng(200 + seed)
    cfg = JPDAParams(p_detect=0.9, p_gate=0.99, clutter_density=0.1)
    # three separate crowds of 3 tracks: several independent groups
    parts = [random_case(rng, 3, 4, spread=0.4) for _ in range(3)]
    x = np.concatenate([p[0] + np.array([6.0 * k, 0.0, 0.0, 0.0]) for k, p in enumerate(parts)])
    P = np.concatenate([p[1] for p in parts])
    z = np.concatenate([p[2] + np.array([6.0 * k, 0.0]) for k, p in enumerate(parts)])
    split = ours(x, P, z, cfg, q=0.3, sigma=0.1, split=True)
    whole = ours(x, P, z, cfg, q=0.3, sigma=0.1, split=False)
    assert split.n_groups >= 3 and split.largest_group < 9
    np.testing.assert_allclose(split.beta, whole.beta, rtol=0, atol=1e-12)


def test_independent_groups_labels() -> None:
    gated = np.array([[1, 1, 0, 0, 0],
                      [0, 1, 0, 0, 0],
                      [0, 0, 0, 1, 0],
                      [0, 0, 0, 0, 0]], dtype=bool)
    n, tracks, meas = jpda.independent_groups(gated)
    assert tracks[0] == tracks[1] and len({tracks[0], tracks[2], tracks[3]}) == 3
    assert meas[0] == meas[1] == tracks[0] and meas[3] == tracks[2]
    assert n == 5  # {t0, t1, m0, m1}, {t2, m3}, {t3}, {m2}, {m4}


@pytest.mark.parametrize("seed", range(20))
def test_closure_groups_equal_scipy_connected_components(seed: int) -> None:
    rng = np.random.default_rng(300 + seed)
    T, M = int(rng.integers(1, 30)), int(rng.integers(1, 40))
    gated = rng.random((T, M)) < rng.uniform(0.02, 0.15)
    _, scipy_labels, _ = jpda.independent_groups(gated)
    ours_labels = jpda.track_groups(gated)
    closure = jpda.closure_groups(gated)
    # the same partition: equal labels exactly where scipy's labels are equal
    for lab in (ours_labels, closure):
        assert np.array_equal(lab[:, None] == lab[None, :], scipy_labels[:, None] == scipy_labels[None, :])


def test_a_pathological_crowd_falls_back_to_loopy_belief_propagation() -> None:
    """30 tracks all gating the same 30 measurements: EHM's bound trips, LBP answers quickly, counted."""
    rng = np.random.default_rng(9)
    ell = rng.uniform(0.5, 20.0, (30, 30))
    gated = np.ones((30, 30), bool)
    cfg = JPDAParams(ehm_max_nodes=2000)
    result = jpda.associate(ell, gated, 0.1, cfg)
    assert result.approximate_groups == 1 and result.largest_group == 30
    np.testing.assert_allclose(result.beta.sum(axis=1), 1.0, atol=1e-9)
    assert np.all(result.beta[:, 1:].sum(axis=0) <= 1.0 + 1e-9)


def test_lbp_is_close_to_exact_on_a_sparse_group() -> None:
    rng = np.random.default_rng(11)
    ell = np.where(rng.random((8, 10)) < 0.3, rng.uniform(0.5, 20.0, (8, 10)), 0.0)
    ell[np.arange(8), np.arange(8)] = 5.0
    miss = np.full(8, 0.1)
    exact = jpda.marginals_ehm(ell, miss)
    approx = jpda.marginals_lbp(ell, miss)
    assert np.abs(exact - approx).max() < 0.05
    with pytest.raises(jpda.GroupTooLarge):
        jpda.marginals_ehm(np.ones((12, 12)), np.full(12, 0.1), max_nodes=100)


def test_ehm_stops_a_layer_as_soon_as_it_passes_its_bound() -> None:
    """A dense group (6 tracks, 400 clusters, all gated): its second layer would hold 80 201 nodes. EHM hands
    over to the approximation once a layer passes ``max_nodes``, within one parent's children of it, instead of
    building the whole layer first (a flood of clusters cost one frame 27 s that way)."""
    rng = np.random.default_rng(0)
    ell = rng.uniform(0.1, 1.0, (6, 400))
    with pytest.raises(jpda.GroupTooLarge) as info:
        jpda.marginals_ehm(ell, np.full(6, 0.1), max_nodes=20_000)
    assert 20_000 < info.value.nodes <= 20_000 + 401


def test_gate_threshold_equals_the_chi_square_quantile() -> None:
    from scipy.stats import chi2

    from services.tracker.jpda import gate_threshold

    for p in (0.9, 0.99, 0.999):
        for dim in (1, 2, 3):
            assert abs(gate_threshold(p, dim) - chi2.ppf(p, dim)) < 1e-9 * chi2.ppf(p, dim)


def test_gate_threshold_of_two_dimensions_is_the_correctly_rounded_quantile() -> None:
    """The closed form −2 ln(1 − P_G) of χ²₂ is the quantile of the given P_G rounded once (exact decimal
    arithmetic says so), within an ulp of scipy's iterative inverse."""
    from decimal import Decimal, getcontext

    from scipy.special import gammaincinv

    from services.tracker.jpda import gate_threshold

    getcontext().prec = 60
    rng = np.random.default_rng(5)
    for p in [0.5, 0.9, 0.95, 0.99, 0.999, 0.9999, *rng.uniform(0.5, 0.999999, 200)]:
        exact = float(-2 * (Decimal(1) - Decimal(float(p))).ln())
        assert gate_threshold(float(p)) == exact
        assert gate_threshold(float(p)) == pytest.approx(2.0 * gammaincinv(1.0, p), rel=4e-16)


def _enumeration_vectorised(ell: np.ndarray, miss: np.ndarray) -> np.ndarray:
    """The vectorised enumeration (every event of itertools.product as an array row) the float walk of
    ``marginals_enumeration`` replaced: the reference for its bits."""
    import itertools

    n, m = ell.shape
    W = jpda._normalised_weights(ell, miss)
    options = [[0] + [int(k) + 1 for k in np.flatnonzero(ell[i] > 0)] for i in range(n)]
    events = np.array(list(itertools.product(*options)), dtype=np.int64).reshape(-1, n)
    s = np.sort(events, axis=1)
    events = events[~((s[:, 1:] == s[:, :-1]) & (s[:, 1:] > 0)).any(axis=1)]
    cells = events + np.arange(0, n * (m + 1), m + 1)
    w = W.ravel()[cells].prod(axis=1)
    beta = np.bincount(cells.ravel(), np.repeat(w, n), minlength=n * (m + 1)).reshape(n, m + 1)
    return beta / w.sum()


def test_enumeration_walk_is_bit_identical_to_the_vectorised_form() -> None:
    """1500 random groups of 2–6 tracks, weights over 16 decades; and an empty group gives an empty β."""
    rng = np.random.default_rng(8)
    for _ in range(1500):
        n, m = int(rng.integers(2, 7)), int(rng.integers(1, 6))
        ell = rng.exponential(size=(n, m)) * 10.0 ** rng.integers(-8, 8, (n, m)) * (rng.random((n, m)) < 0.5)
        miss = rng.random(n) * 0.3
        ours, ref = jpda.marginals_enumeration(ell, miss), _enumeration_vectorised(ell, miss)
        assert np.array_equal(ours.view(np.int64), ref.view(np.int64))
    assert jpda.marginals_enumeration(np.zeros((0, 3)), np.zeros(0)).shape == (0, 4)
