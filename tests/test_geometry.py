"""common/geometry.py: the row norms and the column pairs against numpy's forms, bit for bit on random inputs."""

from __future__ import annotations

import numpy as np

from common import geometry


def test_row_norms_equal_numpy_linalg_norm() -> None:
    rng = np.random.default_rng(6)
    for n in (0, 1, 2, 7, 40, 333):
        v = rng.normal(0.0, 10.0, (n, 2)) * rng.choice([1e-6, 1.0, 1e6], (n, 1))
        if n > 5:
            v[:3] = [[0.0, -0.0], [np.inf, 1.0], [np.nan, 2.0]]
        assert geometry.row_norms(v).tobytes() == np.linalg.norm(v, axis=1).tobytes()
        strided = np.repeat(v, 2, axis=0)[::2]  # a non-contiguous view too
        assert geometry.row_norms(strided).tobytes() == np.linalg.norm(strided, axis=1).tobytes()


def test_column_pairs_equal_np_stack() -> None:
    """column_pairs(a, b) against np.stack([a, b], axis=-1): values, dtype (float64, int32 with int64, bool,
    float32 with float64), shape and C order, empty inputs and strided views too."""
    rng = np.random.default_rng(7)
    for n in (0, 1, 5, 300):
        for a, b in ((rng.normal(size=n), rng.normal(size=n)),
                     (rng.integers(-5, 5, n).astype(np.int32), rng.integers(-5, 5, n)),
                     (rng.random(n) < 0.5, rng.random(n) < 0.5),
                     (rng.normal(size=n).astype(np.float32), rng.normal(size=2 * n)[::2])):
            got, want = geometry.column_pairs(a, b), np.stack([a, b], axis=-1)
            assert got.dtype == want.dtype and got.shape == want.shape and got.tobytes() == want.tobytes()
            assert got.flags.c_contiguous
