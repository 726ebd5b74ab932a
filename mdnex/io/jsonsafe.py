"""The one NaN-to-None cleaner for JSON summaries (strict JSON has no NaN or inf), and its
reading side: a value of a summary as a finite float or None."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def json_safe(obj: Any) -> Any:
    """JSON-safe copy of ``obj``: dict keys as str, tuples and arrays as lists, numpy scalars as
    Python ones, non-finite floats as None (an empty run has no rates)."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def finite_or_none(v: Any) -> float | None:
    """``v`` as a finite float, or None when it is missing, not a number, a bool, NaN or inf."""
    if isinstance(v, bool) or v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None
