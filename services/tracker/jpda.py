"""Joint Probabilistic Data Association on the clusters' centres of gravity (paper section IV, [15]).

Per frame, for T tracks and M measurements:

1. chi-square gating: measurement m is in track t's gate when d²_tm ≤ γ = χ²₂⁻¹(P_G) for some IMM mode
   (:func:`gate_threshold`);
2. single-target weights: ℓ_tm = P_D L_tm / λ inside the gate, 0 outside, and b = 1 − P_D P_G for "no
   measurement of t" (the parametric JPDA of Bar-Shalom & Fortmann; the same weights as Stone Soup's
   ``PDAHypothesiser`` with a clutter density). L_tm is the IMM mode-combined likelihood
   Σ_j c̄_tj N(z_m; ẑ_tj, S_tj) (see :func:`services.tracker.imm.mode_association_probabilities`);
3. tracks are split into independent groups, the connected components of the bipartite graph of gated
   track–measurement pairs (:func:`track_groups`: scipy's ``connected_components``, or a boolean closure
   for small sharing subgraphs), *before* any joint event is enumerated;
4. exact marginals β_tm = P(θ_tm | Z) per group: a one-track group is the closed-form PDA; small groups
   are enumerated event by event (:func:`marginals_enumeration`); larger ones use Efficient Hypothesis
   Management (:func:`marginals_ehm`, Maskell, Briers & Wright 2004), which is exact and costs the number
   of distinct "measurements used so far that later tracks can still use" per layer instead of the number
   of joint events. EHM's cost is bounded by ``ehm_max_nodes`` per layer; a group beyond it (only a dense
   crowd of dozens of tracks sharing the same measurements) gets loopy-belief-propagation marginals
   (:func:`marginals_lbp`, Williams & Lau 2014: approximate, typically within 1e-3), and is counted.

Joint event weight: Π_t (b_t if t has no measurement, else ℓ_t,m(t)), over events where no measurement is
used twice; β are these weights summed per (t, m) and normalised per group.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common.config import JPDAParams
from services.tracker.chi_square import chi2_ppf

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
B1 = NDArray[np.bool_]


@dataclass
class Association:
    """JPDA result: β (T, M+1) with column 0 the no-measurement probability, gated pairs and groups."""

    beta: F64
    gated: B1  # (T, M)
    track_group: I64  # (T,) group label of each track
    n_groups: int
    largest_group: int  # tracks in the largest group
    approximate_groups: int = 0  # groups beyond the EHM bound, solved by loopy belief propagation


def gate_threshold(p_gate: float, dim: int = 2) -> float:
    """γ with P(χ²_dim ≤ γ) = P_G."""
    if dim == 2 and 0.5 <= p_gate < 1.0:
        # χ²₂ is the exponential law of mean 2: γ = −2 ln(1 − P_G), with 1 − P_G exact for P_G ≥ ½ (Sterbenz),
        # so γ is the correctly rounded quantile of the given P_G (tests compare it with scipy's)
        return -2.0 * math.log(1.0 - p_gate)
    return chi2_ppf(dim, p_gate)  # without scipy for an even dim (tests compare them)


def independent_groups(gated: B1) -> tuple[int, I64, I64]:
    """Connected components of the bipartite track–measurement graph: (number of groups, label of each
    track (T,), label of each measurement (M,)). A measurement gated by no track gets its own label."""
    # imported here: only groups of more than CLOSURE_MAX_TRACKS sharing tracks need it (8 MB at start-up)
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    T, M = gated.shape
    t_idx, m_idx = np.nonzero(gated)
    n = T + M
    graph = csr_matrix((np.ones(t_idx.size, np.int8), (t_idx, T + m_idx)), shape=(n, n))
    n_comp, labels = connected_components(graph, directed=False)
    return int(n_comp), labels[:T].astype(np.int64), labels[T:].astype(np.int64)


#: Sharing subgraphs with at most this many tracks are labelled by a boolean transitive closure (a few
#: small matrix products, ~20× cheaper than building a sparse graph); larger ones by scipy's
#: ``connected_components``. Both give the same partition (tests/test_tracker_jpda.py).
CLOSURE_MAX_TRACKS = 24


def closure_groups(gated: B1) -> I64:
    """Group label of each track (T,) by transitive closure of "shares a gated measurement": the label is
    the lowest track index of the group."""
    G = gated.astype(np.float64)
    A = (G @ G.T) > 0
    np.fill_diagonal(A, True)
    while True:
        Af = A.astype(np.float64)
        A2 = (Af @ Af) > 0
        if np.array_equal(A2, A):
            break
        A = A2
    return A.argmax(axis=1).astype(np.int64)


def track_groups(gated: B1) -> I64:
    """Group label of each track (T,). Fast path: when no measurement is gated by two tracks, every track
    is its own group and no graph is built; otherwise the groups of the tracks involved in sharing, by
    :func:`closure_groups` (small) or :func:`independent_groups` (scipy, large)."""
    return _track_groups(gated)[0]


def _track_groups(gated: B1) -> tuple[I64, bool]:
    """:func:`track_groups` and whether every track is its own group (no measurement gated by two)."""
    T = gated.shape[0]
    labels = np.arange(T, dtype=np.int64)
    shared = gated.sum(axis=0) > 1
    if not np.count_nonzero(shared):
        return labels, True
    rows = np.asarray(gated[:, shared].any(axis=1)).nonzero()[0]
    sub_gated = gated.take(rows, axis=0)
    if rows.size <= CLOSURE_MAX_TRACKS:
        sub = closure_groups(sub_gated)
    else:
        _, sub, _ = independent_groups(sub_gated[:, sub_gated.any(axis=0)])
    labels[rows] = T + sub  # offset keeps them apart from the singleton labels
    return labels, False


def _normalised_weights(ell: F64, miss: F64) -> F64:
    """W (n, m+1) = [b, ℓ_1 … ℓ_m] per track, each row scaled by its maximum (marginals are invariant to a
    per-track scale, and this keeps products of many tracks in range)."""
    W = np.concatenate([miss[:, None], ell], axis=1)
    return W / W.max(axis=1, keepdims=True)


def marginals_enumeration(ell: F64, miss: F64) -> F64:
    """Exact marginals by enumerating every feasible joint event of one group: ell (n, m), miss (n,) →
    β (n, m+1).

    A group holds a few tracks and at most ``enumeration_max_events`` candidate events, so the events are
    walked depth first on Python floats (the numpy calls of a vectorised walk cost more than the
    arithmetic): events in ``itertools.product`` order (those using a measurement twice skipped), an
    event's weight the product of its tracks' weights in track order, and
    each β cell the sum of its events' weights in event order from 0 — the operations and order of the
    vectorised form (a product along the event's row, ``np.bincount``), so the marginals are the same to
    the bit (tests/test_tracker_jpda.py keeps the vectorised form and compares)."""
    n, m = ell.shape
    if n == 0:
        return np.zeros((0, m + 1))
    W = _normalised_weights(ell, miss).tolist()
    options = [[0] + [k + 1 for k, g in enumerate(row) if g] for row in (ell > 0).tolist()]
    beta = [[0.0] * (m + 1) for _ in range(n)]
    weights: list[float] = []
    event = [0] * n

    def walk(i: int, w: float, used: int) -> None:  # depth first, in itertools.product's order
        Wi, last = W[i], i == n - 1
        for c in options[i]:
            bit = 1 << c
            if c and used & bit:  # a measurement used twice
                continue
            wc = Wi[c] if i == 0 else w * Wi[c]  # Π over the tracks so far, in track order
            event[i] = c
            if last:
                weights.append(wc)
                for t in range(n):
                    beta[t][event[t]] += wc
            else:
                walk(i + 1, wc, used | bit if c else used)

    walk(0, 1.0, 0)
    return np.array(beta) / np.array(weights).sum()


class GroupTooLarge(Exception):
    """The EHM net of a group outgrew its node bound (``nodes``: the layer's size when it stopped)."""

    def __init__(self, message: str, nodes: int) -> None:
        super().__init__(message)
        self.nodes = nodes


def marginals_ehm(ell: F64, miss: F64, max_nodes: int | None = None) -> F64:
    """Exact marginals with Efficient Hypothesis Management: ell (n, m), miss (n,) → β (n, m+1).

    Tracks are processed in order; a node of layer i is the set of measurements used by tracks < i that
    tracks ≥ i could still use (a bit mask). Forward weights F and backward weights B over this net give
    β_i,c ∝ Σ_edges(i, c) F(parent) · w_ic · B(child), normalised by the total weight B_0(∅)."""
    n, m = ell.shape
    W = _normalised_weights(ell, miss)
    gated = [[int(k) for k in (ell[i] > 0).nonzero()[0]] for i in range(n)]
    masks = [sum(1 << k for k in g) for g in gated]
    remaining = [0] * (n + 1)
    for i in range(n - 1, -1, -1):
        remaining[i] = remaining[i + 1] | masks[i]
    layers: list[dict[int, float]] = [{0: 1.0}]
    edges: list[list[tuple[int, int, int, float]]] = []
    for i in range(n):
        nxt: dict[int, float] = {}
        layer_edges: list[tuple[int, int, int, float]] = []
        keep = remaining[i + 1]
        for node, f in layers[i].items():
            child = node & keep
            layer_edges.append((node, child, 0, W[i, 0]))
            nxt[child] = nxt.get(child, 0.0) + f * W[i, 0]
            for k in gated[i]:
                bit = 1 << k
                if node & bit:
                    continue
                child = (node | bit) & keep
                w = W[i, k + 1]
                layer_edges.append((node, child, k + 1, w))
                nxt[child] = nxt.get(child, 0.0) + f * w
            # A layer only grows: stop as soon as it passes the bound, not after building all of it
            # (one layer of a dense group can cost seconds).
            if max_nodes is not None and len(nxt) > max_nodes:
                raise GroupTooLarge(f"EHM layer {i + 1} of {n} holds over {max_nodes} nodes", len(nxt))
        layers.append(nxt)
        edges.append(layer_edges)
    backward: list[dict[int, float]] = [{} for _ in range(n + 1)]
    backward[n] = {0: 1.0}
    for i in range(n - 1, -1, -1):
        b_next, b_here = backward[i + 1], backward[i]
        for node, child, _c, w in edges[i]:
            b_here[node] = b_here.get(node, 0.0) + w * b_next[child]
    total = backward[0][0]
    beta = np.zeros((n, m + 1))
    for i in range(n):
        f_here, b_next = layers[i], backward[i + 1]
        for node, child, c, w in edges[i]:
            beta[i, c] += f_here[node] * w * b_next[child]
    return beta / total


def marginals_lbp(ell: F64, miss: F64, iterations: int = 500, tol: float = 1e-12) -> F64:
    """Approximate marginals by loopy belief propagation on the association graph (Williams & Lau 2014;
    the same messages as Stone Soup's ``JPDAwithLBP``): ell (n, m), miss (n,) → β (n, m+1)."""
    psi = ell / miss[:, None]
    nu = np.ones_like(psi)
    for _ in range(iterations):
        val = psi * nu
        mu = psi / (1.0 + val.sum(axis=1, keepdims=True) - val)
        new = 1.0 / (1.0 + mu.sum(axis=0, keepdims=True) - mu)
        done = np.max(np.abs(new - nu)) < tol
        nu = new
        if done:
            break
    val = psi * nu
    s = 1.0 + val.sum(axis=1, keepdims=True)
    return np.concatenate([1.0 / s, val / s], axis=1)


def group_marginals(ell: F64, miss: F64, cfg: JPDAParams) -> tuple[F64, bool]:
    """Marginals of one group and whether they are exact: enumeration when the number of joint events is
    small, else EHM, and loopy belief propagation only beyond the EHM bound."""
    bound = float(((ell > 0).sum(axis=1) + 1.0).prod())
    if bound <= cfg.enumeration_max_events:
        return marginals_enumeration(ell, miss), True
    try:
        return marginals_ehm(ell, miss, cfg.ehm_max_nodes), True
    except GroupTooLarge:
        return marginals_lbp(ell, miss), False


def associate(ell: F64, gated: B1, miss: float | F64, cfg: JPDAParams, *, split: bool = True) -> Association:
    """JPDA marginals β (T, M+1) from single-target weights ell (T, M) (zero outside the gate).

    ``split=False`` treats all tracks as one group (same result, slower: for tests and benchmarks)."""
    T, M = ell.shape
    miss_t = np.full(T, miss, dtype=float) if np.ndim(miss) == 0 else np.asarray(miss, dtype=float).reshape(T)
    ell = np.where(gated, ell, 0.0)
    if T == 0:
        return Association(np.zeros((0, M + 1)), gated, np.zeros(0, dtype=np.int64), 0, 0)
    # every track as its own group first: the closed-form PDA, all at once
    beta = np.empty((T, M + 1))
    beta[:, 0] = miss_t
    beta[:, 1:] = ell
    denom = beta.sum(axis=1, keepdims=True)
    nothing = denom[:, 0] <= 0  # only with P_D P_G = 1 and nothing gated: certainly missed
    if np.count_nonzero(nothing):
        beta /= np.where(nothing[:, None], 1.0, denom)
        beta[nothing, 0] = 1.0
    else:
        beta /= denom
    track_group, singletons = _track_groups(gated) if split else (np.zeros(T, dtype=np.int64), T == 1)
    if singletons:
        return Association(beta, gated, track_group, T, 1)
    sizes = np.bincount(track_group)  # tracks per group label (labels are < 2T), in label order
    approximate = 0
    # groups of several tracks: exact joint marginals
    for g in (sizes > 1).nonzero()[0]:
        rows = (track_group == g).nonzero()[0]
        cols = gated.take(rows, axis=0).any(axis=0).nonzero()[0]  # take: the rows indexing copies, faster
        sub, exact = group_marginals(ell.take(rows, axis=0)[:, cols], miss_t[rows], cfg)
        approximate += not exact
        beta[rows] = 0.0
        beta[rows, 0] = sub[:, 0]
        beta[rows[:, None], cols + 1] = sub[:, 1:]
    return Association(beta, gated, track_group, int(np.count_nonzero(sizes)), int(sizes.max()), approximate)
