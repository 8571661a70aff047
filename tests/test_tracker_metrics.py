"""Eq. 9–11 against explicit sums, the chi-square band, the K = 20 window, and management helpers."""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from common.config import IMMParams, ManagementParams
from common.schema import UNFAMILIAR
from services.tracker import management, metrics, models


def test_rms_and_nis_equal_explicit_sums_of_eq_9_and_11() -> None:
    rng = np.random.default_rng(0)
    T, r, M = 3, 2, 4
    mu = rng.dirichlet([1.0, 1.0], T)
    beta_mode = rng.dirichlet(np.ones(M + 1), (T, r))
    v = rng.normal(0.0, 0.2, (T, r, M, 2))
    A = rng.normal(0.0, 0.1, (T, r, 2, 2))
    S = A @ np.swapaxes(A, -1, -2) + 0.01 * np.eye(2)
    rms, eps = metrics.frame_metrics(mu, beta_mode, v, S)
    sq, nis = [], []
    for n in range(T):
        total, vbar = 0.0, np.zeros(2)
        for j in range(r):
            c = beta_mode[n, j, 1:].sum()  # c = Σ_m β_m
            for m in range(M):
                w = mu[n, j] * beta_mode[n, j, m + 1] / c
                total += w * (v[n, j, m, 0] ** 2 + v[n, j, m, 1] ** 2)
                vbar += w * v[n, j, m]
        sq.append(total)
        Sbar = sum(mu[n, j] * S[n, j] for j in range(r))
        nis.append(vbar @ np.linalg.solve(Sbar, vbar))
    assert abs(rms - np.sqrt(np.mean(sq))) < 1e-12
    np.testing.assert_allclose(eps, nis, rtol=1e-12)


def test_one_certain_measurement_gives_the_plain_nis() -> None:
    mu = np.array([[1.0, 0.0]])
    beta_mode = np.array([[[0.0, 1.0], [0.0, 1.0]]])
    v = np.array([[[[0.3, -0.1]], [[9.0, 9.0]]]])
    S = np.array([[np.diag([0.04, 0.01]), np.eye(2)]])
    rms, eps = metrics.frame_metrics(mu, beta_mode, v, S)
    assert abs(rms - np.hypot(0.3, 0.1)) < 1e-12
    assert abs(eps[0] - (0.3**2 / 0.04 + 0.1**2 / 0.01)) < 1e-12


def test_nis_band_is_the_chi_square_bound_with_dof_2nk() -> None:
    for n in (1, 7, 20, 60, 400):
        lower, upper = metrics.nis_band(n)
        # the two-sided 95 % region: 2.5 % in each tail
        assert abs(upper - chi2.ppf(0.975, 2 * n) / n) < 1e-9
        assert abs(lower - chi2.ppf(0.025, 2 * n) / n) < 1e-9
        np.testing.assert_allclose(metrics.nis_band_scipy(n), (lower, upper), rtol=1e-12)
    # K = 20 frames of one track: χ²₄₀(0.975)/20 ≈ 2.967 above the paper's one-sided χ²₄₀(0.95)/20 ≈ 2.788
    assert abs(metrics.nis_band(20)[1] - 2.9671) < 1e-3
    assert metrics.nis_band(20)[1] > chi2.ppf(0.95, 40) / 20 > metrics.nis_band(20)[0]


def test_the_band_gives_back_its_number_of_terms_and_the_papers_one_sided_bound() -> None:
    """Scoring recovers Σ N_k of a frame from the band the tracker reports, to draw the paper's bound."""
    for n in (1, 2, 19, 20, 41, 400, 4000):
        assert metrics.terms_of_band(metrics.nis_band(n)[1]) == n
        assert abs(metrics.nis_upper_one_sided(n) - chi2.ppf(0.95, 2 * n) / n) < 1e-9
    assert metrics.terms_of_band(float("nan")) == 0
    assert metrics.terms_of_band(2.5) == 0  # no band has exactly this upper end
    assert np.isnan(metrics.nis_upper_one_sided(0))


def test_time_averaged_nis_uses_the_last_k_frames() -> None:
    w = metrics.NisWindow()
    assert np.isnan(w.value()[0])
    for _ in range(30):
        w.add(np.array([10.0]))
    for k in range(20):
        w.add(np.array([1.0, 3.0]))  # two tracks per frame now
        value, lower, upper = w.value()
        frames_old = max(0, 20 - (k + 1))
        expected = (10.0 * frames_old + 4.0 * (k + 1)) / (frames_old + 2 * (k + 1))
        assert abs(value - expected) < 1e-12
    assert (lower, upper) == metrics.nis_band(40)
    w.add(np.zeros(0))  # a frame without tracks only shifts the window
    assert abs(w.value()[0] - 2.0) < 1e-12


def test_time_averaged_nis_of_a_consistent_filter_sits_inside_its_band() -> None:
    """A linear CV target simulated with exactly the filter's models: ε̄ is χ²-distributed and stays
    mostly inside the 95 % band."""
    from services.tracker import imm

    cfg = IMMParams(transition=((1.0, 0.0), (0.0, 1.0)), mu0=(1.0, 0.0), sigma_z=0.05)
    rng = np.random.default_rng(3)
    dt = 0.08
    F, Q = models.cv_transition(dt), models.cv_process_noise(dt, cfg.q_cv)
    truth = np.array([0.0, 1.0, 0.0, 0.5, 0.0])
    x = np.repeat(truth[None, None], 2, axis=1)
    P = np.repeat(np.diag([0.01, 0.1, 0.01, 0.1, 0.01])[None, None], 2, axis=1)
    mu = np.array([[1.0 - 1e-12, 1e-12]])
    window, inside, values = metrics.NisWindow(), [], []
    for k in range(600):
        truth = F @ truth + rng.multivariate_normal(np.zeros(5), Q)
        z = truth[[0, 2]] + rng.normal(0.0, cfg.sigma_z, 2)
        pred = imm.predict(x, P, mu, dt, cfg)
        x, P, mu = imm.update_single(pred, z[None])
        v = (z[None, None, :] - pred.zhat)[:, :, None, :]
        beta_mode = np.array([[[0.0, 1.0], [0.0, 1.0]]])
        _, eps = metrics.frame_metrics(mu, beta_mode, v, pred.S)
        window.add(eps)
        if k >= 40:
            value, lower, upper = window.value()
            values.append(value)
            inside.append(lower <= value <= upper)
    assert 1.8 < np.mean(values) < 2.2
    assert np.mean(inside) > 0.75


def test_frequent_category() -> None:
    cats = np.array([[1, 1, 2, -2, -2, 2], [-2, -2, -2, -2, -2, -2], [3, -1, 3, 0, -2, 0]])
    assert management.frequent_category(cats).tolist() == [1, -1, 0]


def test_initiation_keeps_new_tracks_apart() -> None:
    cfg = ManagementParams()
    z = np.array([[0.0, 0.0], [0.2, 0.0], [1.0, 0.0], [5.0, 5.0], [5.1, 5.0]])
    assigned = np.array([0.0, 0.0, 0.0, 0.9, 0.0])
    idx = management.initiation_candidates(z, assigned, np.array([[5.0, 5.3]]), cfg)
    assert idx.tolist() == [0, 2]  # 1 too close to 0, 3 claimed by a track, 4 too close to that track


def test_deletion_on_covariance_growth() -> None:
    cfg = ManagementParams()
    table = management.new_tracks(np.zeros((2, 2)), 1, 0.0, np.array([0.5, 0.5]), 0.05, np.array([-1, -1]),
                                  np.full(2, UNFAMILIAR, np.int8), cfg)
    xbar, Pbar = table.x[:, 0], table.P[:, 0].copy()
    Pbar[1, 0, 0] = 2.0**2  # position std 2 m > 1.5 m
    assert management.to_delete(table, xbar, Pbar, cfg).tolist() == [False, True]


def test_ct_model_is_exact_as_omega_goes_to_zero() -> None:
    """CT with ω → 0 tends to CV (with ω kept); the series and the closed form agree across the switch."""
    dt = 0.08
    x = np.array([[1.0, 0.7, -2.0, 0.4, 0.0]])
    f0 = models.ct_transition(x, dt)
    cv = x @ models.cv_transition(dt).T
    np.testing.assert_allclose(f0[0, :4], cv[0, :4], rtol=0, atol=1e-15)
    J0 = models.ct_jacobian(x, dt)[0]
    assert abs(J0[0, 4] - (-0.4 * dt**2 / 2.0)) < 1e-15 and abs(J0[2, 4] - 0.7 * dt**2 / 2.0) < 1e-15
    limit = models.CT_SERIES_LIMIT / dt
    for w in (limit * (1 - 1e-9), limit * (1 + 1e-9)):
        xs = x.copy()
        xs[0, 4] = w
        s, c, a, b, da, db = models.ct_coefficients(np.array([w]), dt)
        u = w * dt
        assert abs(a[0] - np.sin(u) / w) < 1e-15 and abs(b[0] - (1 - np.cos(u)) / w) < 1e-13
        assert abs(da[0] - (u * np.cos(u) - np.sin(u)) / w**2) < 1e-11
        assert abs(db[0] - (u * np.sin(u) - (1 - np.cos(u))) / w**2) < 1e-11
    # Jacobian against central differences over a range of turn rates, including tiny ones
    rng = np.random.default_rng(0)
    for w in (0.0, 1e-9, 1e-4, 0.3, 0.62, 0.63, 2.0, -1.5):
        xs = rng.normal(size=(1, 5))
        xs[0, 4] = w
        J = models.ct_jacobian(xs, dt)[0]
        h = 1e-6
        num = np.stack([(models.ct_transition(xs + h * e, dt) - models.ct_transition(xs - h * e, dt))[0] / (2 * h)
                        for e in np.eye(5)], axis=1)
        np.testing.assert_allclose(J, num, rtol=0, atol=1e-8)


def test_bench_support_runs_for_the_benchmark_suite() -> None:
    """The timing helpers `artrack bench` calls work on a tiny case (their figures are not asserted)."""
    from services.tracker import bench_support

    scene = bench_support.make_scene(3, 8, seed=1)
    assert len(scene.detections) == 8 and scene.truth[0].shape == (3, 2)
    hz = bench_support.tracker_updates_per_s(2, frames=8, seed=0, repeats=1)
    ratio = bench_support.stonesoup_ratio(2, frames=6, seed=0)
    assert np.isfinite(hz) and hz > 0 and np.isfinite(ratio) and ratio > 0


def test_rms_of_eq_9_is_np_mean_of_its_terms_bit_for_bit() -> None:
    """``frame_metrics``' σ_RMS takes the mean as a sum over the count (np.mean's own steps, without its
    wrapper): the number is the one ``np.mean`` gives, bit for bit, on random weights and innovations."""
    rng = np.random.default_rng(23)
    for _ in range(200):
        T, r, M = int(rng.integers(1, 12)), 2, int(rng.integers(1, 9))
        mu = rng.dirichlet([1.0, 1.0], T)
        beta_mode = rng.dirichlet(np.ones(M + 1), (T, r)) * (rng.random((T, r, 1)) < 0.9)
        v = rng.normal(0.0, rng.choice([0.01, 1.0, 30.0]), (T, r, M, 2))
        rms, _ = metrics.frame_metrics(mu, beta_mode, v, None)
        w = metrics.innovation_weights(mu, beta_mode).reshape(T, 1, r * M)
        vf = v.reshape(T, r * M, 2)
        want = float(np.sqrt(np.mean(w[:, 0, :] * (vf * vf).sum(axis=-1)) * r * M))
        assert rms == want or (np.isnan(rms) and np.isnan(want))


def test_squared_norms_by_columns_equal_the_last_axis_sums() -> None:
    """eq. 9's |v|² in frame_metrics and r² in apparent_motion_sigma, by columns, against the sums over the
    last axis of two (the form before) on random inputs, bit for bit."""
    from services.tracker import management
    from services.tracker.metrics import frame_metrics, innovation_weights

    rng = np.random.default_rng(43)
    for _ in range(200):
        T, r, M = int(rng.integers(1, 8)), 2, int(rng.integers(1, 6))
        mu = rng.dirichlet([1.0, 1.0], T)
        beta_mode = rng.dirichlet(np.ones(M + 1), (T, r))
        v = rng.normal(0.0, 0.5, (T, r, M, 2))
        rms, _ = frame_metrics(mu, beta_mode, v, None)
        w = innovation_weights(mu, beta_mode).reshape(T, 1, r * M)
        vf = v.reshape(T, r * M, 2)
        terms = w[:, 0, :] * (vf * vf).sum(axis=-1)
        want = float(np.sqrt(terms.sum() / terms.size * r * M))
        assert rms == want
        table = management.new_tracks(rng.normal(size=(T, 2)), 1, 0.0, np.array([0.5, 0.5]), 0.06,
                                      np.zeros(T, np.int64), np.zeros(T, np.int8), management.ManagementParams())
        table.pose_var = rng.random((T, 2))
        laser = rng.normal(size=2)
        r2 = ((table.last_z - laser) ** 2).sum(axis=1)
        assert management.apparent_motion_sigma(table, laser).tobytes() == np.sqrt(
            table.pose_var[:, 0] + r2 * table.pose_var[:, 1]).tobytes()
