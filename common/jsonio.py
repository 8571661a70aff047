"""One JSON writer for everything artrack writes or prints as JSON (metrics.json, tracks.jsonl, suite.json,
`watch --json`, `bench --json`, logs): strict JSON, so NaN and ±inf become null, and numpy scalars and
arrays become plain numbers and lists."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np


def plain(v: Any) -> Any:
    """``v`` with numpy values made Python values and non-finite floats made None, recursively."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return plain(v.tolist())
    if isinstance(v, np.generic):
        return plain(v.item())
    return v


def dumps(v: Any, *, indent: int | None = None) -> str:
    """Strict JSON text of ``v`` (see :func:`plain`); anything else that JSON has no type for (a path, an
    exception) as its ``str``."""
    return json.dumps(plain(v), indent=indent, allow_nan=False, default=str)
