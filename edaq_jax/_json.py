"""Strict JSON values (RFC 8259) from Python, NumPy and JAX data.

A base module (beside ``_pytree`` and ``_version``): the physics layer's
MuJoCo replay (``biped.simulate``) returns JSON-ready metrics and the
writers of ``io.export`` write them, so neither layer owns it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["to_strict_json"]


def to_strict_json(obj: Any) -> Any:
    """``obj`` as plain JSON values: arrays to (nested) lists, non-finite floats to None.

    Mappings become dicts with string keys, tuples and lists become lists,
    NumPy and JAX scalars and arrays become Python numbers and nested lists
    (booleans stay booleans).  NaN and +-inf have no JSON spelling, so they
    become ``None`` (``null``).  Anything else is refused with ``TypeError``.
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (int, np.integer)) and not isinstance(obj, np.bool_):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        return x if math.isfinite(x) else None
    if isinstance(obj, Mapping):
        return {str(k): to_strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_strict_json(v) for v in obj]
    if hasattr(obj, "__array__") or isinstance(obj, np.ndarray):
        a = np.asarray(obj)
        if a.dtype.kind in "biuf":
            return to_strict_json(a.tolist())
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")
