"""Values that ``json.dumps(..., allow_nan=False)`` accepts."""

from __future__ import annotations

import math

import numpy as np


def json_safe(x):
    """``x`` with numpy scalars and arrays as Python numbers and lists, tuples as lists, dict keys as str, and
    NaN / inf as None (JSON has no non-finite numbers)."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x
