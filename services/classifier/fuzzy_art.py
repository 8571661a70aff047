"""On-line Fuzzy ART (Carpenter, Grossberg & Rosen 1991), vectorised over categories (paper section III).

Inputs x ∈ [0, 1]^M are complement coded, I = (x, 1 − x), so |I| = M. For the categories j with weights
w_j (all at once, one numpy expression):

- choice T_j = |I ∧ w_j| / (α + |w_j|)        (∧ the element-wise minimum, |·| the L1 norm)
- match  M_j = |I ∧ w_j| / M                  (vigilance test M_j ≥ ρ)
- the categories are tried in order of decreasing T_j; equal T_j are tried lowest index first; the first
  one that passes vigilance resonates; fast learning w_j ← β (I ∧ w_j) + (1 − β) w_j (β = 1);
- if none resonates, a new category w = I is created.

This is exactly the order and arithmetic of artlib's ``FuzzyART.step_fit`` (``np.lexsort((idx, -T))``,
``operator.ge`` on the match, match divided by the original dimension M, sums taken left to right like its
numba ``l1norm``, which is why the sums here are ``cumsum(...)[:, -1]``, or in :meth:`FuzzyART.learn` an
outer-axis ``np.add.reduce`` over the categories in columns, which numpy also sums in order): on the same
complement-coded inputs, labels and weights are identical until the cap binds.

The cap (at most ``max_categories``, 10 in the paper): when an input resonates with no category and the
cap is reached, it is assigned to the category with the highest match M_j (ties: lowest index) and the
weights are NOT changed, so a stable category is never stretched by an input it does not match. The caller
may instead give the input the place of a category it no longer needs (:meth:`FuzzyART.recycle`: the
classifier does so with a category whose belief has been forgotten), which keeps the network plastic.
:attr:`FuzzyART.last_created`, :attr:`FuzzyART.last_resonated` and :attr:`FuzzyART.last_recycled` tell what the
last :meth:`learn` did.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from common.config import FuzzyARTParams

F64 = NDArray[np.float64]


def complement_code(x: F64) -> F64:
    """I = (x, 1 − x) for one input (M,) or a batch (n, M)."""
    x = np.asarray(x, dtype=float)
    return np.concatenate([x, 1.0 - x], axis=-1)


def l1_rows(a: F64) -> F64:
    """Row L1 norms of non-negative rows, summed left to right (bit-identical to a sequential loop)."""
    if a.shape[-1] == 0:
        return np.zeros(a.shape[:-1])
    return np.cumsum(a, axis=-1)[..., -1]


def l1_columns(a: F64) -> F64:
    """Column L1 norms of non-negative (n, c), each summed top to bottom: bit-identical to ``l1_rows(a.T)``.
    numpy reduces an outer axis element by element in order (its pairwise summation applies only along the
    contiguous inner axis), several times faster than ``cumsum`` for many categories. One column is a
    contiguous 1-D sum (pairwise), so it goes through :func:`l1_rows`."""
    if a.shape[1] < 2:
        return l1_rows(np.ascontiguousarray(a.T))
    return np.add.reduce(np.ascontiguousarray(a), axis=0)


def choice_and_match(i: F64, w: F64, w_norm: F64, alpha: float, dim: int) -> tuple[F64, F64]:
    """T_j and M_j for every category at once (see the module docstring)."""
    s = l1_rows(np.minimum(i, w))
    return s / (alpha + w_norm), s / dim


def resonant_category(t: F64, m: F64, rho: float) -> int:
    """The first category in order of decreasing choice (ties: lowest index) whose match ≥ ρ, or -1.

    Searching in that order and stopping at the first that passes vigilance picks the passing category
    of largest T, the lowest index among equal T: one masked ``argmax`` (which returns the first maximum).
    """
    if len(t) == 0:
        return -1
    masked = np.where(m >= rho, t, -np.inf)
    j = int(masked.argmax())
    return j if masked[j] > -np.inf else -1


class FuzzyART:
    """On-line Fuzzy ART with complement coding and a category cap. Inputs are vectors in [0, 1]^M."""

    def __init__(self, rho: float = 0.85, alpha: float = 1e-6, beta: float = 1.0,
                 max_categories: int = 10, dim: int = 14) -> None:
        if not (0.0 <= rho <= 1.0 and alpha >= 0.0 and 0.0 < beta <= 1.0 and max_categories >= 1):
            raise ValueError("need 0 ≤ ρ ≤ 1, α ≥ 0, 0 < β ≤ 1 and max_categories ≥ 1")
        self.rho, self.alpha, self.beta = float(rho), float(alpha), float(beta)
        self.max_categories, self.dim = int(max_categories), int(dim)
        self._w = np.zeros((self.max_categories, 2 * self.dim))
        self._wT = np.zeros((2 * self.dim, self.max_categories))  # the same, categories in columns (learn)
        self._w_norm = np.zeros(self.max_categories)
        self.n_categories = 0
        self.last_created = False
        self.last_resonated = False
        self.last_recycled = False

    @classmethod
    def from_config(cls, cfg: FuzzyARTParams, dim: int = 14) -> FuzzyART:
        return cls(cfg.rho, cfg.alpha, cfg.beta, cfg.max_categories, dim)

    # ---- state

    @property
    def weights(self) -> F64:
        """Complement-coded weights of the categories, (c, 2M) (a copy)."""
        return self._w[: self.n_categories].copy()

    def set_weights(self, weights: F64) -> None:
        w = np.asarray(weights, dtype=float).reshape(-1, 2 * self.dim)
        if len(w) > self.max_categories:
            raise ValueError(f"{len(w)} categories exceed the cap of {self.max_categories}")
        if np.any(~np.isfinite(w)) or np.any(w < 0.0) or np.any(w > 1.0):
            raise ValueError("weights must lie in [0, 1]")
        self._w[:] = 0.0
        self._w[: len(w)] = w
        self._wT[:] = self._w.T
        self.n_categories = len(w)
        self._w_norm[:] = 0.0
        self._w_norm[: len(w)] = l1_rows(w)

    def _check(self, x: F64) -> F64:
        x = np.asarray(x, dtype=float).ravel()
        if x.shape[0] != self.dim:
            raise ValueError(f"input of length {x.shape[0]}, expected {self.dim}")
        i = np.empty(2 * self.dim)  # complement_code(x), without its extra conversions
        i[: self.dim] = x
        np.subtract(1.0, x, out=i[self.dim:])
        if not i.min() >= 0.0:  # x ≥ 0 and 1 − x ≥ 0, and no NaN
            raise ValueError("inputs must lie in [0, 1] (normalise first)")
        return i

    def _tm(self, i: F64) -> tuple[F64, F64]:
        c = self.n_categories
        return choice_and_match(i, self._w[:c], self._w_norm[:c], self.alpha, self.dim)

    # ---- classify and learn

    def classify(self, x: F64) -> int:
        """The resonant category of x without learning, or -1 when none passes vigilance."""
        t, m = self._tm(self._check(x))
        return resonant_category(t, m, self.rho)

    def learn(self, x: F64, spare: Callable[[], int] | None = None) -> int:
        """One on-line step: resonate and learn, or create a category, or at the cap give x the place of
        category ``spare()`` when that names one (≥ 0: as :meth:`recycle`), else assign only. ``spare`` is
        asked only then, after the search: the search is :meth:`classify`'s (the same T_j and M_j, bit for
        bit), so this is ``classify(x) < 0`` and then :meth:`recycle` without searching twice."""
        i = self._check(x)
        c = self.n_categories
        self.last_created = self.last_resonated = self.last_recycled = False
        if c == 0:
            return self._create(i)
        fuzzy_and = np.minimum(i[:, None], self._wT[:, :c])  # (2M, c): I ∧ w_j in column j
        s = l1_columns(fuzzy_and)
        t, m = s / (self.alpha + self._w_norm[:c]), s / self.dim
        j = resonant_category(t, m, self.rho)
        if j >= 0:
            if self.beta == 1.0:  # fast learning: β(I∧w) + 0·w is exactly I∧w, whose norm is s_j
                self._w[j] = fuzzy_and[:, j]
                self._w_norm[j] = s[j]
            else:
                w = self._w[j]
                self._w[j] = self.beta * fuzzy_and[:, j] + (1.0 - self.beta) * w
                self._w_norm[j] = l1_rows(self._w[j][None, :])[0]
            self._wT[:, j] = self._w[j]
            self.last_resonated = True
            return j
        if c < self.max_categories:
            return self._create(i)
        if spare is not None and (k := spare()) >= 0:
            return self._place(k, i)
        return int(np.argmax(m))  # the cap binds: best match, lowest index on ties, weights unchanged

    def fit(self, x: F64, max_epochs: int = 100) -> NDArray[np.int64]:
        """Off-line training (the paper's "up to 100 epochs"): present the rows of ``x`` in order, epoch
        after epoch, from the current weights, until an epoch changes nothing or ``max_epochs`` is reached.
        Returns the labels of the last epoch. From empty weights this equals artlib's
        ``fit(X, max_iter=max_epochs)`` (an epoch that changes nothing repeats itself exactly)."""
        x = np.asarray(x, dtype=float).reshape(-1, self.dim)
        labels = np.zeros(len(x), dtype=np.int64)
        for _ in range(max_epochs):
            before = self.weights
            labels = np.array([self.learn(row) for row in x], dtype=np.int64)
            if self.n_categories == len(before) and np.array_equal(self.weights, before):
                break
        return labels

    @property
    def full(self) -> bool:
        return self.n_categories >= self.max_categories

    def recycle(self, j: int, x: F64) -> int:
        """Category ``j`` starts again as the input x (w_j = I, as a new category would)."""
        if not 0 <= j < self.n_categories:
            raise ValueError(f"no category {j} to recycle ({self.n_categories} categories)")
        return self._place(j, self._check(x))

    def _place(self, j: int, i: F64) -> int:
        """Category ``j`` becomes the complement-coded input ``i`` (a recycled category)."""
        self._w[j] = i
        self._wT[:, j] = i
        self._w_norm[j] = l1_rows(i[None, :])[0]
        self.last_created, self.last_resonated, self.last_recycled = True, False, True
        return j

    def _create(self, i: F64) -> int:
        j = self.n_categories
        self._w[j] = i
        self._wT[:, j] = i
        self._w_norm[j] = l1_rows(i[None, :])[0]
        self.n_categories += 1
        self.last_created = True
        return j
