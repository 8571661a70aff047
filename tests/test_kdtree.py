"""common/kdtree.py: scipy's k-d tree without the package scipy.spatial (resident memory of the background,
docs/performance.md), the same class as the package's, and the running minimum that replaced
scipy.ndimage's in the background."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from services.background.attenuation import running_minimum

_PROBE = """
import json, sys
import numpy as np
from common.kdtree import cKDTree
light = "scipy.spatial" not in sys.modules and "scipy.linalg" not in sys.modules
rng = np.random.default_rng(3)
pts, q = rng.uniform(-5, 5, (400, 2)), rng.uniform(-6, 6, (300, 2))
d, i = cKDTree(pts, leafsize=32, balanced_tree=False).query(q, k=1, distance_upper_bound=0.4)
import scipy.spatial
d2, i2 = scipy.spatial.cKDTree(pts, leafsize=32, balanced_tree=False).query(q, k=1, distance_upper_bound=0.4)
print(json.dumps({"light": light, "same_class": scipy.spatial.cKDTree is cKDTree,
                  "same": d.tobytes() == d2.tobytes() and i.tobytes() == i2.tobytes()}))
"""


def test_the_k_d_tree_loads_without_scipy_spatial_and_is_the_same_class() -> None:
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=120, check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got == {"light": True, "same_class": True, "same": True}


def test_running_minimum_is_scipy_minimum_filter1d_nearest() -> None:
    from scipy.ndimage import minimum_filter1d

    rng = np.random.default_rng(5)
    for n, half in ((361, 1), (541, 4), (1081, 30), (7, 10), (1, 3)):
        v = rng.uniform(0.1, 30.0, n)
        v[rng.random(n) < 0.2] = np.inf
        want = minimum_filter1d(v, 2 * half + 1, mode="nearest")
        assert running_minimum(v, half).tobytes() == want.tobytes()
    v = np.array([3.0, 1.0, 2.0])
    assert running_minimum(v, 0).tolist() == [3.0, 1.0, 2.0]
