"""scipy's k-d tree (``cKDTree``) without importing the package ``scipy.spatial``.

``from scipy.spatial import cKDTree`` runs ``scipy/spatial/__init__.py``, which imports the whole of
scipy.spatial (distance, qhull, transform) and with it scipy.linalg and scipy.special: ~26 MB of resident
memory in a service, of which the k-d tree needs ~11 (its extension module and scipy.sparse, which it
imports itself). A service that needs only the k-d tree (the background: every frame) loads the extension
module ``scipy.spatial._ckdtree`` directly and registers it under its own name, so that a later
``import scipy.spatial`` anywhere in the process takes this same module (the same ``cKDTree`` class).
If that fails (another scipy layout), the package import is used: the same class, only the memory differs.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from typing import Any

_MODULE = "scipy.spatial._ckdtree"


def _load() -> Any:
    if "scipy.spatial" in sys.modules or _MODULE in sys.modules:  # already imported: nothing to save
        from scipy.spatial import cKDTree as tree

        return tree
    try:
        import scipy

        folder = Path(scipy.__file__).parent / "spatial"
        found = sorted(folder.glob("_ckdtree.*"))
        spec = importlib.util.spec_from_file_location(_MODULE, found[0]) if found else None
        if spec is None or spec.loader is None:
            raise ImportError(f"no {_MODULE} extension in {folder}")
        module = importlib.util.module_from_spec(spec)
        sys.modules[_MODULE] = module
        try:
            spec.loader.exec_module(module)
            return module.cKDTree
        except Exception:
            del sys.modules[_MODULE]
            raise
    except Exception:  # any other layout of scipy: the package import, the same class
        from scipy.spatial import cKDTree as tree

        return tree


cKDTree: Any = _load()
