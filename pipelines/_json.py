"""Strict JSON for every output of the pipelines: NaN and inf become null, numpy scalars plain numbers."""

from __future__ import annotations

import json
import math

import numpy as np

__all__ = ["json_safe", "dump_json"]


def json_safe(obj):
    """A copy of ``obj`` that ``json.dumps(..., allow_nan=False)`` accepts (NaN and inf -> None)."""
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    return obj


def dump_json(obj) -> str:
    """One line of strict JSON (no NaN)."""
    return json.dumps(json_safe(obj), allow_nan=False)
