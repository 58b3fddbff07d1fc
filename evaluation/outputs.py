"""Plain-JSON cleaning for reports and run records, and (re-exported from
:mod:`sc3env.files`) the staged writing that puts a report's files in place as a unit."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sc3env.files import staged

__all__ = ["json_safe", "staged"]


def json_safe(value: Any) -> Any:
    """``value`` as plain JSON data: NaN and infinities become ``None`` (bare ``NaN`` is not
    JSON), numpy scalars and arrays Python numbers and lists, tuples lists, dict keys
    strings, anything else its ``str``."""
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer | np.bool_):
        return value.item()
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, dict):
        return {str(k): json_safe(x) for k, x in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(x) for x in value]
    if isinstance(value, str | int | bool) or value is None:
        return value
    return str(value)
