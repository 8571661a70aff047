"""Fuzzy ART against artlib on real cluster features, ties, vigilance exactly at ρ, and the cap."""

from __future__ import annotations

import numpy as np
import pytest
from artlib import FuzzyART as ArtlibFuzzyART

from services.classifier.clustering import cluster_moving_points
from services.classifier.features import compute_features, normalise_features
from services.classifier.fuzzy_art import FuzzyART
from tests.conftest import need_data


def real_feature_vectors(name: str, max_scans: int | None = None) -> np.ndarray:
    """Normalised features of the clusters of every raw scan of a recording (all returns as points)."""
    d = np.load(need_data(name))
    ranges, a0, inc = d["ranges"], float(d["angle_min"]), float(d["angle_increment"])
    out = []
    for k in range(len(ranges) if max_scans is None else min(max_scans, len(ranges))):
        r = ranges[k].astype(float)
        b = np.flatnonzero(np.isfinite(r) & (r > 0))
        ang = a0 + inc * b
        pts = np.stack([r[b] * np.cos(ang), r[b] * np.sin(ang)], axis=1)
        cs = cluster_moving_points(pts, b, r, float(np.nanmax(r)))
        prev = ranges[k - 1].astype(float) if k else None
        raw = compute_features(cs.points, cs.offsets, cs.beams, r, a0, inc, prev, 0.1)
        out.append(normalise_features(raw))
    return np.concatenate(out)


@pytest.fixture(scope="module")
def real_vectors() -> np.ndarray:
    x = np.concatenate([real_feature_vectors("corridor_2008_robotlaser1.npz"),
                        real_feature_vectors("tamu_example1.npz")])
    assert x.shape[0] >= 2000 and x.shape[1] == 14
    assert x.min() >= 0.0 and x.max() <= 1.0
    return x


def artlib_run(x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """artlib on the same inputs and bounds ([0, 1]: the features are already normalised), same order."""
    a = ArtlibFuzzyART(rho=0.85, alpha=1e-6, beta=1.0)
    a.set_data_bounds(np.zeros(14), np.ones(14))
    a.partial_fit(a.prepare_data(x))
    return np.asarray(a.labels_), list(a.W)


def test_equal_to_artlib_on_real_clusters_without_cap(real_vectors: np.ndarray) -> None:
    x = real_vectors
    labels, w = artlib_run(x)
    ours = FuzzyART(rho=0.85, alpha=1e-6, beta=1.0, max_categories=1000)
    got = np.array([ours.learn(v) for v in x])
    assert len(w) > 10  # the data needs more than the paper's cap, so the capped test below binds
    assert ours.n_categories == len(w)
    np.testing.assert_array_equal(got, labels)
    np.testing.assert_allclose(ours.weights, np.array(w), rtol=0, atol=1e-12)


def test_equal_to_artlib_until_the_cap_binds_then_cap_rule(real_vectors: np.ndarray) -> None:
    x = real_vectors
    labels, _ = artlib_run(x)
    binds = int(np.argmax(labels == 10))  # first input for which artlib creates an 11th category
    assert binds > 0
    ours = FuzzyART(max_categories=10)
    got = np.array([ours.learn(v) for v in x[:binds]])
    np.testing.assert_array_equal(got, labels[:binds])
    a = ArtlibFuzzyART(rho=0.85, alpha=1e-6, beta=1.0)
    a.set_data_bounds(np.zeros(14), np.ones(14))
    a.partial_fit(a.prepare_data(x[:binds]))
    np.testing.assert_allclose(ours.weights, np.array(a.W), rtol=0, atol=1e-12)
    # the 11th: assigned to the best-matching category, no new category, weights unchanged
    before = ours.weights
    c = ours.learn(x[binds])
    assert ours.n_categories == 10 and not ours.last_created and not ours.last_resonated
    i = np.concatenate([x[binds], 1 - x[binds]])
    match = np.minimum(i, before).sum(axis=1) / 14
    assert c == int(np.argmax(match))
    np.testing.assert_array_equal(ours.weights, before)


def test_vigilance_exactly_at_rho_resonates_like_artlib() -> None:
    x0 = np.zeros(14)
    at_rho = np.array([0.0] * 11 + [1.0, 1.0, 0.1])  # |I ∧ w| = 11.9, 11.9 / 14 == 0.85 exactly
    below = at_rho.copy()
    below[-1] += 1e-9
    for probe, expected in ((at_rho, [0, 0]), (below, [0, 1])):
        ours = FuzzyART()
        got = [ours.learn(x0), ours.learn(probe)]
        labels, w = artlib_run(np.stack([x0, probe]))
        assert got == expected == labels.tolist()
        np.testing.assert_array_equal(ours.weights, np.array(w))
    ours = FuzzyART()
    ours.learn(x0)
    assert ours.classify(at_rho) == 0 and ours.classify(below) == -1


def test_ties_go_to_the_lowest_index_like_artlib() -> None:
    x1 = np.full(14, 0.5)
    x1[0:3] = 1.0
    x2 = np.full(14, 0.5)
    x2[3:6] = 1.0
    probe = np.full(14, 0.5)  # equal choice and match (12.5 / 14) for both categories
    seq = np.stack([x1, x2, probe, probe])
    ours = FuzzyART()
    got = [ours.learn(v) for v in seq]
    labels, w = artlib_run(seq)
    assert got == labels.tolist() == [0, 1, 0, 0]
    np.testing.assert_array_equal(ours.weights, np.array(w))
    # and classification of a fresh tie with the weights after learning
    fresh = FuzzyART()
    fresh.learn(x1)
    fresh.learn(x2)
    assert fresh.classify(probe) == 0


def test_classify_does_not_learn_and_rejects_bad_inputs() -> None:
    art = FuzzyART()
    assert art.classify(np.full(14, 0.3)) == -1
    art.learn(np.full(14, 0.3))
    w = art.weights
    assert art.classify(np.full(14, 0.32)) == 0
    np.testing.assert_array_equal(art.weights, w)
    with pytest.raises(ValueError):
        art.learn(np.full(14, 1.5))
    with pytest.raises(ValueError):
        art.classify(np.full(13, 0.5))


def test_epochs_equal_artlib_fit(real_vectors: np.ndarray) -> None:
    x = real_vectors[:300]
    a = ArtlibFuzzyART(rho=0.85, alpha=1e-6, beta=1.0)
    a.set_data_bounds(np.zeros(14), np.ones(14))
    a.fit(a.prepare_data(x), max_iter=4)
    ours = FuzzyART(max_categories=1000)
    labels = ours.fit(x, max_epochs=4)
    np.testing.assert_array_equal(labels, a.labels_)
    np.testing.assert_allclose(ours.weights, np.array(a.W), rtol=0, atol=1e-12)


def test_equal_to_artlib_with_the_cap_on_real_legs_recording() -> None:
    """On mir_legs_test_front.npz (S300 geometry): the capped network skips (assigns without learning)
    the inputs that would need an 11th category; on the sequence of the other inputs, ≥ 2000 of them,
    artlib never needs an 11th and gives the same labels and weights."""
    x = real_feature_vectors("mir_legs_test_front.npz")
    ours = FuzzyART(max_categories=10)
    labels, learned = [], []
    for k, v in enumerate(x):
        c = ours.learn(v)
        if ours.last_created or ours.last_resonated:
            labels.append(c)
            learned.append(k)
    assert len(learned) >= 2000 and ours.n_categories == 10
    art_labels, w = artlib_run(x[learned])
    assert len(w) == 10
    np.testing.assert_array_equal(np.array(labels), art_labels)
    np.testing.assert_allclose(ours.weights, np.array(w), rtol=0, atol=1e-12)


def test_learn_with_a_spare_category_is_classify_then_recycle_or_learn() -> None:
    """``learn(x, spare)`` searches once where the classifier searched twice: at the cap, an input no category
    resonates with takes the place ``spare()`` names (≥ 0), else it is learned as :meth:`learn` alone does;
    against that two-call form on random inputs, labels, weights and the flags bit for bit, with the spare
    asked exactly when the two-call form would ask it."""
    rng = np.random.default_rng(21)
    recycles = 0
    for trial in range(60):
        rho = float(rng.uniform(0.6, 0.95))
        fast, slow = FuzzyART(rho=rho, max_categories=6), FuzzyART(rho=rho, max_categories=6)
        asked_fast: list[int] = []
        asked_slow: list[int] = []
        for k, x in enumerate(rng.random((80, 14)) ** rng.uniform(0.5, 3.0)):
            spare = (k * 7 + trial) % 9 - 2  # −2 … 6: none, or a category (some beyond the table: never asked)
            spare = spare if spare < fast.n_categories else -1

            def ask_fast(s: int = spare, k: int = k, asked: list[int] = asked_fast) -> int:
                asked.append(k)
                return s

            got = fast.learn(x, ask_fast)
            # the two-call form (the classifier's before): classify at the cap, recycle, else learn
            if slow.full and slow.classify(x) < 0 and (asked_slow.append(k) or spare) >= 0:
                want = slow.recycle(spare, x)
                recycled = True
            else:
                want, recycled = slow.learn(x), False
            assert got == want
            assert fast.last_recycled == recycled
            recycles += recycled
            assert (fast.last_created, fast.last_resonated) == (slow.last_created, slow.last_resonated)
            assert fast.weights.tobytes() == slow.weights.tobytes()
        assert asked_fast == asked_slow
    assert recycles >= 20  # the case the single search changes is exercised
