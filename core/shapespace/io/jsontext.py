"""Strict JSON text: NaN and infinities become ``null``, numpy values plain numbers.

Python's :func:`json.dumps` writes ``NaN``, which is not JSON: Qt's parser
(the MeshLab plugin), browsers and ``jq`` refuse it. Every report and summary
shapespace writes goes through :func:`dumps`.
"""
from __future__ import annotations

import json
import math

import numpy as np

__all__ = ["json_ready", "dumps"]


def json_ready(value):
    """A copy of ``value`` that strict JSON can hold: non-finite floats -> None, numpy -> Python."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def dumps(value, **kwargs) -> str:
    """:func:`json.dumps` of :func:`json_ready` ``(value)``, refusing anything non-finite left over."""
    return json.dumps(json_ready(value), allow_nan=False, **kwargs)
