"""The checks every message field passes, and the limits they enforce.

A message's constructor runs these checks and so does the decoder (a decoded message is built
by the same constructor), so a sender cannot put on the bus what a receiver would refuse. Each
check raises :class:`WireError` with the kind a receiver counts; the limits bound what a hostile
payload can make a receiver allocate.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from . import keys
from .errors import WireError

MAX_ARRAY_ELEMENTS = 2**26
MAX_NAME_LEN = 256
MAX_TEXT_LEN = 4096

WIRE_DTYPES: dict[str, np.dtype] = {s: np.dtype(s) for s in ("<f4", "<f8", "|b1", "|u1", "<i4", "<i8")}
F32 = WIRE_DTYPES["<f4"]
BOOL = WIRE_DTYPES["|b1"]
I64 = WIRE_DTYPES["<i8"]


def require_id(value: Any, name: str) -> str:
    """An id as a message carries it: exactly a ``str`` matching ``keys.ID_PATTERN`` (``keys.validate_id`` is
    the same rule for names a user gives, raising a plain ValueError that names the fix)."""
    if type(value) is not str or not keys.ID_PATTERN.match(value):
        raise WireError("malformed", f"{name} must be 1-{keys.MAX_ID_LEN} of [A-Za-z0-9_-], got {value!r:.80}")
    return value


def require_int(value: Any, name: str, minimum: int | None = None) -> int:
    """An int or numpy integer (not a bool, not a float) of at least ``minimum``, as a Python int."""
    if type(value) is not int and not isinstance(value, np.integer):
        raise WireError("malformed", f"{name} must be an integer, got {type(value).__name__}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise WireError("malformed", f"{name} must be >= {minimum}, got {value}")
    return value


def require_finite_float(value: Any, name: str) -> float:
    """A finite number (not a bool) as a Python float; ``nonfinite`` for NaN, Inf and ints beyond float range."""
    if type(value) is bool or not isinstance(value, (int, float, np.integer, np.floating)):
        raise WireError("malformed", f"{name} must be a number, got {type(value).__name__}")
    try:
        value = float(value)
    except OverflowError:
        raise WireError("nonfinite", f"{name} is an integer beyond float range") from None
    if not math.isfinite(value):
        raise WireError("nonfinite", f"{name} is {value}")
    return value


def require_text(value: Any, name: str, max_len: int = MAX_TEXT_LEN, allow_empty: bool = True) -> str:
    """A ``str`` of at most ``max_len`` characters, and at least one unless ``allow_empty``."""
    if type(value) is not str:
        raise WireError("malformed", f"{name} must be a string, got {type(value).__name__}")
    if len(value) > max_len or (not allow_empty and not value):
        raise WireError("malformed", f"{name} must be {0 if allow_empty else 1}-{max_len} characters")
    return value


def as_array(value: Any, dtype: np.dtype, name: str) -> np.ndarray:
    """``value`` as a C-contiguous array of ``dtype`` (no copy when it already is one)."""
    try:
        # np.asarray, not np.ascontiguousarray: the latter turns 0-d arrays into shape (1,).
        array = np.asarray(value, dtype=dtype, order="C")
    except (TypeError, ValueError) as error:
        raise WireError("malformed", f"{name} is not convertible to {dtype.str}: {error}") from None
    if array.size > MAX_ARRAY_ELEMENTS:
        raise WireError("too_large", f"{name} has {array.size} elements, limit {MAX_ARRAY_ELEMENTS}")
    return array


def require_finite_array(array: np.ndarray, name: str) -> None:
    """``nonfinite`` if ``array`` holds a NaN or an Inf."""
    if not np.isfinite(array).all():
        raise WireError("nonfinite", f"{name} holds NaN or Inf")


def require_shape(array: np.ndarray, name: str, shape: tuple[int | None, ...]) -> None:
    """``array.shape`` must match ``shape``; None matches any length."""
    actual = array.shape
    if len(actual) == len(shape):
        for got, want in zip(actual, shape):
            if want is not None and got != want:
                break
        else:
            return
    want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
    raise WireError("shape", f"{name} has shape {actual}, expected {want}")
