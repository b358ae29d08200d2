"""Strict JSON (RFC 8259) for everything avic prints or writes (`--json`, metrics.json).

Python's json writes NaN and Infinity, which are not JSON. A metric with no samples (e.g. the
RMS error after the 0.5 s transient of a 0.2 s run) is NaN: it becomes null here, and
allow_nan=False makes sure nothing non-finite slips past.
"""
from __future__ import annotations

import json
import math

import numpy as np


def dumps(obj, indent: int | None = 2) -> str:
    """obj as strict JSON: NaN and +-inf as null, numpy scalars as their Python values; any
    other value json cannot write raises TypeError."""
    return json.dumps(_finite(obj), indent=indent, allow_nan=False)


def _finite(obj):
    if isinstance(obj, dict):
        return {key: _finite(value) for key, value in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(value) for value in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
