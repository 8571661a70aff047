"""common/geometry.py: the row norms against numpy's, bit for bit on random inputs."""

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
