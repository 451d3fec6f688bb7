"""The wire kinds of message fields: each message class names its body fields' kinds once, in their annotations
(``obs: wire.F32Array``), and ``codec`` derives from them the encoding, the strict decoding and the JSON schemas.

A kind is data only (``messages`` imports it without importing ``codec``): its name, the dtype of an array kind,
whether nil is allowed, its JSON schema on the recorder's JSON channels, and how docs/wire.md's field tables
write its type (ranges such as ``>= 0`` and shapes such as ``[n, D]`` aside).
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from typing import Annotated, Any, NamedTuple

import numpy as np

from . import checks


class WireKind(NamedTuple):
    """How one body field travels; ``codec`` holds one encoder and decoder per ``name``."""

    name: str
    json: dict[str, Any]
    doc: str
    dtype: np.dtype | None = None  # an array kind's dtype; None for every other kind
    optional: bool = False  # an array kind that may be nil


def _array(name: str, dtype: np.dtype, optional: bool = False) -> WireKind:
    return WireKind(name, {"type": "object", "description": f"array of {dtype.str}"},
                    f"array `{dtype.str}`" + (" or nil" if optional else ""), dtype, optional)


INT = WireKind("int", {"type": "integer"}, "int")
FLOAT = WireKind("float", {"type": "number"}, "float")
STR = WireKind("str", {"type": "string"}, "str")
FLOAT_LIST = WireKind("float_list", {"type": "array", "items": {"type": "number"}}, "list of float")
INT_LIST = WireKind("int_list", {"type": "array", "items": {"type": "integer"}}, "list of int")
SCALAR_MAP = WireKind("scalar_map", {"type": "object", "additionalProperties": {"type": "number"}},
                      "map str -> int or float")
OPS = WireKind("ops", {"type": "array"}, "list of ops")
JSON_MAP = WireKind("json_map", {"type": "object"}, "map")
TENSORS = WireKind("tensors", {"type": "object"}, f"map str -> array `{checks.F32.str}`")
F32_ARRAY = _array("f32_array", checks.F32)
OPTIONAL_F32_ARRAY = _array("optional_f32_array", checks.F32, optional=True)
BOOL_ARRAY = _array("bool_array", checks.BOOL)
I64_ARRAY = _array("i64_array", checks.I64)
KINDS = (INT, FLOAT, STR, FLOAT_LIST, INT_LIST, SCALAR_MAP, OPS, JSON_MAP, TENSORS, F32_ARRAY,
         OPTIONAL_F32_ARRAY, BOOL_ARRAY, I64_ARRAY)

Int = Annotated[int, INT]
Float = Annotated[float, FLOAT]
Str = Annotated[str, STR]
FloatList = Annotated[list[float], FLOAT_LIST]
IntList = Annotated[list[int], INT_LIST]
ScalarMap = Annotated[dict[str, float], SCALAR_MAP]
Ops = Annotated[list, OPS]
JsonMap = Annotated[dict, JSON_MAP]
Tensors = Annotated[dict[str, np.ndarray], TENSORS]
F32Array = Annotated[np.ndarray, F32_ARRAY]
OptionalF32Array = Annotated[np.ndarray | None, OPTIONAL_F32_ARRAY]
BoolArray = Annotated[np.ndarray, BOOL_ARRAY]
I64Array = Annotated[np.ndarray, I64_ARRAY]


@functools.cache
def body_fields(cls: type) -> tuple[tuple[str, WireKind], ...]:
    """A message class's body fields in wire order, each with the wire kind its annotation names
    (``obs: wire.F32Array``): every dataclass field after ``header``. Raises TypeError for a class
    whose first field is not ``header`` or whose body field names no wire kind, or more than one."""
    hints = typing.get_type_hints(cls, include_extras=True)
    names = [f.name for f in dataclasses.fields(cls)]
    if names[:1] != ["header"]:
        raise TypeError(f"{cls.__name__}: a wire message's first field must be header")
    body = []
    for name in names[1:]:
        kinds = [meta for meta in getattr(hints[name], "__metadata__", ()) if isinstance(meta, WireKind)]
        if len(kinds) != 1:
            raise TypeError(f"{cls.__name__}.{name}: annotate it with one wire kind of "
                            f"services/protocol/wire_types.py (e.g. wire.Int), got {hints[name]!r}")
        body.append((name, kinds[0]))
    return tuple(body)
