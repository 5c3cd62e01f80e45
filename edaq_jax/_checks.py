"""The argument checks every layer shares: counts, sizes and wrong types.

Every message has the library's form ``"<name> = <value>: must be <what>"``,
which ``edaq_jax.io.config.library_error`` turns into a tool's one-line
error (STYLE.md, "Types and errors").

A value of the wrong type (a string for a count, None for a problem) raises
``FieldTypeError``: a ``TypeError`` for callers of the library, and a
``ValueError`` too, so that the tools, which turn every library
``ValueError`` into their one-line error, take it the same way (NumPy's
``AxisError`` is a ``ValueError`` and an ``IndexError`` for the same reason).
A value of the right type out of range raises ``ValueError``.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import numpy as np

__all__ = ["FieldTypeError", "check_count", "check_size", "describe", "is_traced"]


class FieldTypeError(TypeError, ValueError):
    """A field given a value of the wrong type; the message names the field,
    the value and the type allowed."""


def is_traced(value: Any) -> bool:
    """True for a value being traced by jit, vmap or grad: it has no value to check.

    Checks of concrete values are skipped for tracers: params and problems
    are vmapped over by the sweep, and a check there would see no numbers.
    """
    return isinstance(value, jax.core.Tracer)


def describe(value: Any) -> str:
    """A short text of ``value`` for a message: an array by its dtype and shape,
    an object by its type's name, anything else by its ``repr``."""
    if isinstance(value, (np.ndarray, jax.Array)) and np.ndim(value) > 0:
        return f"<array of {value.dtype}, shape {tuple(np.shape(value))}>"
    if isinstance(value, (type(None), bool, int, float, complex, str, bytes, np.generic)):
        return repr(value)
    if isinstance(value, (np.ndarray, jax.Array)):
        return repr(value)
    text = repr(value)
    return text if len(text) <= 80 else f"<{type(value).__name__} object>"


def check_count(name: str, value: Any, minimum: int = 1) -> int:
    """``value`` as an int: an integer (not a bool) >= ``minimum``.

    Raises:
      FieldTypeError: not an integer (a float, a string, None, a bool).
      ValueError: below ``minimum``.
    """
    what = f"an integer >= {minimum}"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise FieldTypeError(f"{name} = {describe(value)}: must be {what}")
    if value < minimum:
        raise ValueError(f"{name} = {int(value)!r}: must be {what}")
    return int(value)


def check_size(name: str, value: Any, unit: str) -> int:
    """A positive size such as a memory limit: a finite real number > 0, as an int.

    Floats are accepted (``8e9`` bytes) and rounded down; the result is at
    least 1.

    Raises:
      FieldTypeError: not a real number (a string, None, a bool, a complex).
      ValueError: NaN, infinite, or <= 0.
    """
    what = f"a finite number of {unit} > 0"
    if isinstance(value, (bool, np.bool_)) or not isinstance(
        value, (int, float, np.integer, np.floating)
    ):
        raise FieldTypeError(f"{name} = {describe(value)}: must be {what}")
    x = float(value)
    if not (math.isfinite(x) and x > 0):
        shown = int(value) if isinstance(value, (int, np.integer)) else x
        raise ValueError(f"{name} = {shown!r}: must be {what}")
    return max(int(x), 1)
