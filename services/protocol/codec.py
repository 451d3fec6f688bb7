"""How messages travel: one registry of message types, and the strict codec built from it.

A message is a msgpack map holding its header (``v``, ``type``, ``run``, ``sender``, ``seq``, ``t``)
and its body fields side by side; numpy arrays travel as ``{"dtype": "<f4", "shape": [n, d], "data":
<bin>}``. ``docs/wire.md`` is the full specification, written for someone with only zenoh and msgpack.

Each message class declares its body fields once, each annotated with its wire kind
(``services/protocol/wire_types.py``); the registry (``REGISTRY``) adds, per message type, its stream and whether
the recorder writes it as JSON. Encoding, decoding, the stream -> type table and the recorder's JSON schemas are
all derived from the two, so they cannot disagree (docs/wire.md's field tables are checked against them).
Decoding is strict: anything other than exactly the expected fields with exactly the expected types raises
:class:`WireError`, whose ``kind`` says why, and a hostile declared shape is refused before anything is allocated.
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple, TypeVar, Union

import msgpack
import numpy as np

from . import checks, keys, messages, wire_types
from .errors import WireError

MAX_PAYLOAD_BYTES = 256 * 2**20
MAX_ARRAY_NDIM = 8

_ARRAY_KEYS = frozenset({"dtype", "shape", "data"})
HEADER_KEYS = ("v", "type", "run", "sender", "seq", "t")


class _Codec(NamedTuple):
    """How one body field travels: ``encode`` to the msgpack value, ``decode`` back (the message's
    constructor then checks it), and its ``json`` schema on the recorder's JSON channels."""

    encode: Callable[[Any], Any]
    decode: Callable[[Any, str], Any]
    json: dict[str, Any]


def _encode_array(array: np.ndarray) -> dict[str, Any]:
    """Arrays are contiguous by construction, so the memoryview packs without a copy."""
    return {"dtype": array.dtype.str, "shape": list(array.shape), "data": memoryview(array)}


def _decode_array(value: Any, name: str, dtype: np.dtype) -> np.ndarray:
    """An array map -> a read-only array viewing the received bytes.

    The declared shape is checked against limits and against the bytes actually present before
    anything is allocated, so a hostile shape costs nothing.
    """
    if type(value) is not dict or value.keys() != _ARRAY_KEYS:
        raise WireError("malformed", f"{name} must be a map with keys dtype, shape, data")
    wire_dtype = checks.WIRE_DTYPES.get(value["dtype"]) if type(value["dtype"]) is str else None
    if wire_dtype is None:
        raise WireError("malformed", f"{name} has unknown dtype {value['dtype']!r:.40}; "
                                     f"allowed {sorted(checks.WIRE_DTYPES)}")
    if wire_dtype != dtype:
        raise WireError("malformed", f"{name} has dtype {wire_dtype.str}, expected {dtype.str}")
    shape = _decode_shape(value["shape"], name)
    data = value["data"]
    if type(data) is not bytes:
        raise WireError("malformed", f"{name}.data must be bin, got {type(data).__name__}")
    expected_bytes = math.prod(shape) * dtype.itemsize
    if len(data) != expected_bytes:
        raise WireError("shape", f"{name} declares shape {shape} ({expected_bytes} bytes) "
                                 f"but carries {len(data)} bytes")
    array = np.frombuffer(data, dtype=dtype).reshape(shape)
    if dtype == checks.BOOL and array.size and array.view(np.uint8).max() > 1:
        raise WireError("malformed", f"{name} is bool but holds bytes other than 0 and 1")
    return array


def _decode_shape(shape: Any, name: str) -> tuple[int, ...]:
    if type(shape) is not list or len(shape) > MAX_ARRAY_NDIM:
        raise WireError("malformed", f"{name}.shape must be a list of <= {MAX_ARRAY_NDIM} non-negative ints")
    count = 1
    for dim in shape:
        if type(dim) is not int or dim < 0:
            raise WireError("malformed", f"{name}.shape must be a list of <= {MAX_ARRAY_NDIM} non-negative ints")
        if dim > checks.MAX_ARRAY_ELEMENTS:
            count = dim
            break
        count *= dim
    if count > checks.MAX_ARRAY_ELEMENTS:
        raise WireError("too_large", f"{name} declares shape {shape}, "
                                     f"above the {checks.MAX_ARRAY_ELEMENTS}-element limit")
    return tuple(shape)


def _decode_tensor_map(value: Any, name: str) -> dict[str, np.ndarray]:
    if type(value) is not dict:
        raise WireError("malformed", f"{name} must be a map of name -> array")
    for tensor_name in value:
        checks.require_text(tensor_name, "tensor name", checks.MAX_NAME_LEN, allow_empty=False)
    return {tensor_name: _decode_array(array, f"tensor {tensor_name!r}", checks.F32)
            for tensor_name, array in value.items()}


def _as_is(value: Any, name: str) -> Any:
    """Scalars, strings, lists and maps go to the constructor unchanged: it checks them."""
    return value


def _plain(kind: wire_types.WireKind) -> _Codec:
    return _Codec(lambda value: value, _as_is, kind.json)


def _array(kind: wire_types.WireKind) -> _Codec:
    def encode(value: np.ndarray | None) -> Any:
        return None if value is None else _encode_array(value)

    def decode(value: Any, name: str) -> np.ndarray | None:
        return None if kind.optional and value is None else _decode_array(value, name, kind.dtype)

    return _Codec(encode, decode, kind.json)


def _tensors(kind: wire_types.WireKind) -> _Codec:
    return _Codec(lambda tensors: {k: _encode_array(v) for k, v in tensors.items()}, _decode_tensor_map, kind.json)


_CODECS: dict[str, _Codec] = {
    kind.name: (_tensors if kind is wire_types.TENSORS else _array if kind.dtype is not None else _plain)(kind)
    for kind in wire_types.KINDS}


def _eval_mean(msg: messages.Eval) -> float:
    return sum(msg.returns) / len(msg.returns) if msg.returns else 0.0


@dataclass(frozen=True)
class MessageSpec:
    """One message type on the wire: its class, its stream (the key's third part; ``keys`` says whether
    the key ends in the sender's id), its body fields in order, and whether the recorder also writes it
    as JSON (``json_extras``: derived fields added there, e.g. an evaluation's mean return)."""

    cls: type
    stream: str
    as_json: bool = False
    json_extras: tuple[tuple[str, dict[str, Any], Callable[[Any], Any]], ...] = ()
    fields: tuple[tuple[str, _Codec], ...] = field(init=False)  # from the class: wire_types.body_fields
    wire_keys: frozenset[str] = field(init=False)  # the exact keys of the msgpack map

    def __post_init__(self) -> None:
        if typing.get_type_hints(self.cls)["header"] is not messages.Header:
            raise TypeError(f"{self.cls.__name__}: a wire message's first field must be header: Header")
        body = wire_types.body_fields(self.cls)
        object.__setattr__(self, "fields", tuple((name, _CODECS[kind.name]) for name, kind in body))
        object.__setattr__(self, "wire_keys", frozenset(HEADER_KEYS) | {name for name, _ in self.fields})


REGISTRY: tuple[MessageSpec, ...] = (
    MessageSpec(messages.TransitionBatch, "transitions"),
    MessageSpec(messages.Weights, "weights"),
    MessageSpec(messages.Credits, "credits"),
    MessageSpec(messages.Episode, "episodes", as_json=True),
    MessageSpec(messages.Metrics, "metrics", as_json=True),
    MessageSpec(messages.Eval, "eval", as_json=True, json_extras=(
        ("mean_return", {"type": "number", "description": "mean of returns (0 if none), for plotting"}, _eval_mean),)),
    MessageSpec(messages.Control, "control"),
    MessageSpec(messages.Trace, "trace"),
    MessageSpec(messages.RunConfigMessage, "config"),
)

SPECS: dict[type, MessageSpec] = {spec.cls: spec for spec in REGISTRY}
STREAM_TYPES: dict[str, type] = {spec.stream: spec.cls for spec in REGISTRY}
Message = Union[tuple(spec.cls for spec in REGISTRY)]  # noqa: UP007 - built from the registry
M = TypeVar("M")


def message_type_for_key(key: str) -> type | None:
    """The message type carried on a concrete spf key, or None (not an spf data key)."""
    try:
        _, stream, _ = keys.parse_key(key)
    except ValueError:
        return None
    return STREAM_TYPES.get(stream)


HEADER_JSON = {
    "run": {"type": "string"},
    "sender": {"type": "string"},
    "seq": {"type": "integer"},
    "t": {"type": "number", "description": "wall-clock seconds at send"},
}


def _json_schema(spec: MessageSpec) -> dict[str, Any]:
    properties = {name: codec.json for name, codec in spec.fields}
    properties.update({name: schema for name, schema, _ in spec.json_extras})
    return {"$schema": "http://json-schema.org/draft-07/schema#", "title": f"spf.{spec.cls.__name__}",
            "type": "object", "properties": {**HEADER_JSON, **properties}}


JSON_SCHEMAS: dict[type, dict[str, Any]] = {spec.cls: _json_schema(spec) for spec in REGISTRY if spec.as_json}


def message_json(msg: Message) -> dict[str, Any]:
    """The JSON object the recorder writes on a ``/json`` channel for a message with a JSON schema."""
    spec = SPECS[type(msg)]
    header = msg.header
    out: dict[str, Any] = {"run": header.run, "sender": header.sender, "seq": header.seq, "t": header.t}
    out.update({name: getattr(msg, name) for name, _ in spec.fields})
    out.update({name: extra(msg) for name, _, extra in spec.json_extras})
    return out


def encode(msg: Message) -> bytes:
    """The msgpack bytes of a message (header and body fields in one flat map)."""
    spec = SPECS.get(type(msg))
    if spec is None:
        raise TypeError(f"not a wire message: {type(msg).__name__}")
    header = msg.header
    wire = {"v": header.v, "type": msg.TYPE, "run": header.run, "sender": header.sender,
            "seq": header.seq, "t": header.t}
    for name, codec in spec.fields:
        wire[name] = codec.encode(getattr(msg, name))
    payload = msgpack.packb(wire, use_bin_type=True)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError("too_large", f"{msg.TYPE} encodes to {len(payload)} bytes, limit {MAX_PAYLOAD_BYTES}")
    return payload


def decode(payload: bytes, expected_type: type[M], run: str | None) -> M:
    """Strictly decode ``payload`` as ``expected_type``; raise :class:`WireError` otherwise.

    ``run``: the run id the message must belong to (None accepts any run, e.g. for replay tools).
    Checks, in order: size, msgpack framing, schema version, type tag, exact field set, run id,
    field types, shapes and finiteness.
    """
    spec = SPECS.get(expected_type)
    if spec is None:
        raise TypeError(f"not a wire message type: {expected_type!r}")
    wire = _unpack(payload)
    _check_version(wire)
    _check_fields(wire, spec)
    header = _decode_header(wire, run)
    body = {name: codec.decode(wire[name], name) for name, codec in spec.fields}
    return expected_type(header, **body)


def _unpack(payload: bytes) -> dict:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError("malformed", f"payload must be bytes, got {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError("too_large", f"payload of {len(payload)} bytes, limit {MAX_PAYLOAD_BYTES}")
    try:
        wire = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
    except msgpack.ExtraData:
        raise WireError("malformed", "trailing bytes after the message") from None
    except (msgpack.FormatError, msgpack.StackError, UnicodeDecodeError) as error:
        raise WireError("malformed", f"not msgpack: {type(error).__name__} {error}") from None
    except ValueError as error:
        raise _classify_unpack_error(error) from None
    if type(wire) is not dict:
        raise WireError("malformed", f"top level must be a map, got {type(wire).__name__}")
    return wire


def _classify_unpack_error(error: ValueError) -> WireError:
    """msgpack reports a short buffer as a plain ValueError: 'incomplete input', or a declared
    length that 'exceeds max_*_len' (its limits default to the bytes available)."""
    text = str(error)
    if "incomplete input" in text or "exceeds max_" in text:
        return WireError("truncated", f"payload ends before the message does ({text})")
    return WireError("malformed", f"not msgpack: {text}")


def _check_version(wire: dict) -> None:
    version = wire.get("v")
    if type(version) is not int:
        raise WireError("malformed", f"header field v missing or not an int ({version!r:.40})")
    if version != messages.SCHEMA_VERSION:
        raise WireError("version", f"schema version {version}, this build speaks {messages.SCHEMA_VERSION}")


def _check_fields(wire: dict, spec: MessageSpec) -> None:
    type_tag = spec.cls.TYPE
    if wire.get("type") != type_tag:
        raise WireError("malformed", f"type {wire.get('type')!r:.40}, expected {type_tag!r}")
    expected = spec.wire_keys
    if wire.keys() != expected:
        missing, extra = sorted(expected - wire.keys()), sorted(wire.keys() - expected)
        raise WireError("malformed", f"{type_tag}: missing fields {missing}, unexpected fields {extra}")


def _decode_header(wire: dict, run: str | None) -> messages.Header:
    checks.require_id(wire["run"], "run")
    if run is not None and wire["run"] != run:
        raise WireError("run", f"message of run {wire['run']!r}, expected {run!r}")
    return messages.Header(wire["run"], wire["sender"], wire["seq"], wire["t"], wire["v"])
