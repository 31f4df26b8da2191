"""Strict-JSON copies of plain data: what to do with NaN and infinities is the caller's choice.

The API emits strict JSON (no NaN, no Infinity), and so do results.json and
the stored metrics. `json_safe(value)` turns every non-finite float into
None (a missing number); `json_safe(value, nonfinite=str)` keeps it visible
as "nan", "inf" or "-inf" (an error message echoing a client's input). It
imports nothing beyond the standard library, so the store, the API and the
RL core may all use it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any


def _null(_value: float) -> None:
    return None


def json_safe(value: Any, nonfinite: Callable[[float], Any] = _null) -> Any:
    """A copy of `value` with dicts (keys as str), lists and tuples (as lists) walked, numpy
    scalars as Python numbers, and every non-finite float replaced by `nonfinite(value)`."""
    if isinstance(value, float):
        return value if math.isfinite(value) else nonfinite(value)
    if isinstance(value, dict):
        return {str(k): json_safe(v, nonfinite) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v, nonfinite) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return json_safe(value.item(), nonfinite)
    return value
