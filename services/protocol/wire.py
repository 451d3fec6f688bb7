"""The spf wire format: every message type and every key expression, in one place.

Nobody else formats a key or packs a message. A message is a msgpack map holding a header
(``v``, ``type``, ``run``, ``sender``, ``seq``, ``t``) and its body fields side by side; numpy
arrays travel as ``{"dtype": "<f4", "shape": [n, d], "data": <bin>}``. ``docs/wire.md`` is the
full specification, written for someone with only zenoh and msgpack.

Decoding is strict: anything other than exactly the expected fields with exactly the expected
types raises :class:`WireError`, whose ``kind`` says why (see ``REJECT_KINDS``). Construction runs
the same checks, so a sender cannot put on the bus what a receiver would reject.
"""

from __future__ import annotations

import itertools
import logging
import math
import re
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, NamedTuple, TypeVar, Union

import msgpack
import numpy as np

SCHEMA_VERSION = 1
KEY_ROOT = "spf"

MAX_PAYLOAD_BYTES = 256 * 2**20
MAX_ARRAY_ELEMENTS = 2**26
MAX_ARRAY_NDIM = 8
MAX_ID_LEN = 64
MAX_NAME_LEN = 256
MAX_TEXT_LEN = 4096

REJECT_KINDS = ("malformed", "truncated", "version", "run", "shape", "nonfinite", "too_large", "key", "out_of_range")
"""Why a message was refused. ``key``: the key (or liveliness token) is not a concrete spf key of this
run, e.g. it carries a wildcard chunk such as ``$*``; ``out_of_range``: finite values outside the
bounds the receiver accepts (the learner's observation, reward and action bounds)."""
MAX_REJECT_SENDERS = 256  # senders counted by name; the rest share one bucket, so 5,000 fake ids cost nothing

WIRE_DTYPES: dict[str, np.dtype] = {s: np.dtype(s) for s in ("<f4", "<f8", "|b1", "|u1", "<i4", "<i8")}
F32 = WIRE_DTYPES["<f4"]
BOOL = WIRE_DTYPES["|b1"]
I64 = WIRE_DTYPES["<i8"]

CONTROL_COMMANDS = frozenset({"stop"})

_ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,%d}\Z" % MAX_ID_LEN)
_ARRAY_KEYS = frozenset({"dtype", "shape", "data"})
_HEADER_KEYS = ("v", "type", "run", "sender", "seq", "t")


class WireError(ValueError):
    """A payload (or a message being built) that breaks the wire format.

    ``kind`` is one of ``REJECT_KINDS``; ``reason`` says what exactly is wrong.
    """

    def __init__(self, kind: str, reason: str):
        if kind not in REJECT_KINDS:
            raise ValueError(f"unknown rejection kind {kind!r}; expected one of {REJECT_KINDS}")
        super().__init__(f"{kind}: {reason}")
        self.kind = kind
        self.reason = reason


STREAMS_WITH_ID = ("transitions", "credits", "episodes", "metrics")
STREAMS_WITHOUT_ID = ("weights", "eval", "control", "trace", "config")
ALIVE_STREAM = "alive"


def validate_id(value: str, what: str = "id") -> str:
    """Return ``value`` if it is a valid run/actor/service/role name, else raise ValueError.

    Names become key-expression chunks, so only letters, digits, '-' and '_' are allowed: that
    keeps them clear of Zenoh's wildcards ('*', '**', '$*') and separators ('/').
    """
    if not isinstance(value, str) or not _ID_PATTERN.match(value):
        raise ValueError(
            f"invalid {what} {value!r}: use 1-{MAX_ID_LEN} letters, digits, '-' or '_' "
            f"(for example 'run-1', 'actor_0')"
        )
    return value


def run_prefix(run: str) -> str:
    """``spf/<run>``: the prefix of every key of one run."""
    return f"{KEY_ROOT}/{validate_id(run, 'run')}"


def run_wildcard(run: str) -> str:
    """``spf/<run>/**``: every key of one run (what the recorder subscribes to)."""
    return f"{run_prefix(run)}/**"


def transitions_key(run: str, actor: str) -> str:
    """``spf/<run>/transitions/<actor>``: one actor's transition batches (SAC) or rollouts (PPO)."""
    return f"{run_prefix(run)}/transitions/{validate_id(actor, 'actor')}"


def transitions_wildcard(run: str) -> str:
    """``spf/<run>/transitions/*``: the transition batches of every actor."""
    return f"{run_prefix(run)}/transitions/*"


def weights_key(run: str) -> str:
    """``spf/<run>/weights``: the learner's versioned policy weights."""
    return f"{run_prefix(run)}/weights"


def credits_key(run: str, actor: str) -> str:
    """``spf/<run>/credits/<actor>``: the learner's flow-control grants for one actor."""
    return f"{run_prefix(run)}/credits/{validate_id(actor, 'actor')}"


def credits_wildcard(run: str) -> str:
    """``spf/<run>/credits/*``: every actor's grants (a test's view of the learner's decisions)."""
    return f"{run_prefix(run)}/credits/*"


def episodes_key(run: str, actor: str) -> str:
    """``spf/<run>/episodes/<actor>``: one actor's finished episodes."""
    return f"{run_prefix(run)}/episodes/{validate_id(actor, 'actor')}"


def episodes_wildcard(run: str) -> str:
    """``spf/<run>/episodes/*``: the finished episodes of every actor."""
    return f"{run_prefix(run)}/episodes/*"


def metrics_key(run: str, service: str) -> str:
    """``spf/<run>/metrics/<service>``: one service's scalar metrics."""
    return f"{run_prefix(run)}/metrics/{validate_id(service, 'service')}"


def metrics_wildcard(run: str) -> str:
    """``spf/<run>/metrics/*``: the metrics of every service."""
    return f"{run_prefix(run)}/metrics/*"


def eval_key(run: str) -> str:
    """``spf/<run>/eval``: deterministic-policy evaluation results."""
    return f"{run_prefix(run)}/eval"


def control_key(run: str) -> str:
    """``spf/<run>/control``: run-wide commands (stop)."""
    return f"{run_prefix(run)}/control"


def trace_key(run: str) -> str:
    """``spf/<run>/trace``: the learner's training trace, for exact offline reproduction."""
    return f"{run_prefix(run)}/trace"


def config_key(run: str) -> str:
    """``spf/<run>/config``: the learner's resolved run config (a queryable serves it to late joiners)."""
    return f"{run_prefix(run)}/config"


def alive_key(run: str, role: str, id: str) -> str:
    """``spf/<run>/alive/<role>/<id>``: the liveliness token of one service."""
    return f"{run_prefix(run)}/alive/{validate_id(role, 'role')}/{validate_id(id, 'id')}"


# Who holds a liveliness token, as (role, id): one learner, one recorder and one TensorBoard writer per run;
# actors as ("actor", <stream id>).
LEARNER = ("learner", "learner")
RECORDER = ("recorder", "0")
TENSORBOARD_WRITER = ("tensorboard", "0")
ACTOR_ROLE = "actor"
ACTOR_SERVICE_PREFIX = "actor-"


def actor_service(actor_id: str) -> str:
    """``actor-<id>``: an actor as a service (its metrics key, its log file, its login)."""
    return ACTOR_SERVICE_PREFIX + validate_id(actor_id, "actor id")


def actor_of_service(name: str) -> str | None:
    """The actor id of a service name ``actor-<id>`` (None for any other service)."""
    return name.removeprefix(ACTOR_SERVICE_PREFIX) if name.startswith(ACTOR_SERVICE_PREFIX) else None


def alive_wildcard(run: str, role: str | None = None) -> str:
    """``spf/<run>/alive/**`` (every service) or ``spf/<run>/alive/<role>/*`` (one role)."""
    if role is None:
        return f"{run_prefix(run)}/alive/**"
    return f"{run_prefix(run)}/alive/{validate_id(role, 'role')}/*"


def any_run_key(stream: str, *ids: str) -> str:
    """``spf/*/<stream>[/<id>...]``: a stream's key in every run, for access-control rules; an id may be ``*``."""
    if stream not in STREAMS_WITH_ID + STREAMS_WITHOUT_ID + (ALIVE_STREAM,):
        raise ValueError(f"unknown stream {stream!r}")
    return "/".join([KEY_ROOT, "*", stream, *(i if i == "*" else validate_id(i) for i in ids)])


def parse_key(key: str) -> tuple[str, str, str | None]:
    """Split a concrete spf key into ``(run, stream, id_or_None)``.

    The id is the actor or service for per-sender streams, None for ``weights``/``eval``/
    ``control``, and ``"<role>/<id>"`` for ``alive``. Raises :class:`WireError` of kind ``key`` for
    anything else, wildcard chunks (``*``, ``**``, ``$*``: Zenoh delivers a put on such a key) included.
    """
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != KEY_ROOT:
        raise WireError("key", f"not an spf key: {key!r:.120} (expected {KEY_ROOT}/<run>/<stream>[/<id>])")
    run, stream, rest = parts[1], parts[2], parts[3:]
    try:
        validate_id(run, "run")
        if stream in STREAMS_WITHOUT_ID and not rest:
            return run, stream, None
        if stream in STREAMS_WITH_ID and len(rest) == 1:
            return run, stream, validate_id(rest[0], "id")
        if stream == ALIVE_STREAM and len(rest) == 2:
            return run, stream, f"{validate_id(rest[0], 'role')}/{validate_id(rest[1], 'id')}"
    except ValueError as error:
        raise WireError("key", f"key {key!r:.120}: {error}") from None
    raise WireError("key", f"not an spf key: {key!r:.120} (unknown stream {stream!r:.40} or wrong number of parts)")


def alive_id(key: str, role: str) -> str:
    """The id of the liveliness token ``spf/<run>/alive/<role>/<id>``; WireError(``key``) for any other key."""
    _, stream, who = parse_key(key)
    if stream != ALIVE_STREAM or who.split("/", 1)[0] != role:
        raise WireError("key", f"{key!r:.120} is not a liveliness token of role {role!r}")
    return who.split("/", 1)[1]


def sender_of_key(key: str) -> str:
    """The id a key names (``<actor>``, ``<role>/<id>``), for counting refusals: for a key that does not
    parse, its chunks after the stream as they are (at most MAX_ID_LEN characters); ``?`` if none."""
    try:
        return parse_key(key)[2] or "?"
    except WireError:
        return "/".join(str(key).split("/")[3:])[:MAX_ID_LEN] or "?"


@dataclass(frozen=True, slots=True)
class Header:
    """What every message carries: schema version, run id, sender id, sequence number, send time.

    ``seq`` counts per sender and per key from 0, +1 per message, so a receiver can spot gaps
    and duplicates; ``t`` is wall-clock seconds (``time.time()``) at send.
    """

    run: str
    sender: str
    seq: int
    t: float
    v: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        _require_id(self.run, "run")
        _require_id(self.sender, "sender")
        _set(self, "seq", _require_int(self.seq, "seq", minimum=0))
        _set(self, "t", _require_finite_float(self.t, "t"))


class Stamper:
    """Issues the headers of one sender on one key: seq ``start_seq``, +1, ... and the time.

    Thread-safe: ``itertools.count`` hands out each number once even under concurrent calls.
    """

    def __init__(self, run: str, sender: str, start_seq: int = 0):
        self.run = validate_id(run, "run")
        self.sender = validate_id(sender, "sender")
        self._seq = itertools.count(start_seq)

    def __call__(self) -> Header:
        """The next header: the next seq and the current wall-clock time."""
        return Header(self.run, self.sender, next(self._seq), time.time())


def _require_id(value: Any, name: str) -> str:
    if type(value) is not str or not _ID_PATTERN.match(value):
        raise WireError("malformed", f"{name} must be 1-{MAX_ID_LEN} of [A-Za-z0-9_-], got {value!r:.80}")
    return value


def _require_int(value: Any, name: str, minimum: int | None = None) -> int:
    if type(value) is not int and not isinstance(value, np.integer):
        raise WireError("malformed", f"{name} must be an integer, got {type(value).__name__}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise WireError("malformed", f"{name} must be >= {minimum}, got {value}")
    return value


def _require_finite_float(value: Any, name: str) -> float:
    if type(value) is bool or not isinstance(value, (int, float, np.integer, np.floating)):
        raise WireError("malformed", f"{name} must be a number, got {type(value).__name__}")
    try:
        value = float(value)
    except OverflowError:
        raise WireError("nonfinite", f"{name} is an integer beyond float range") from None
    if not math.isfinite(value):
        raise WireError("nonfinite", f"{name} is {value}")
    return value


def _require_text(value: Any, name: str, max_len: int = MAX_TEXT_LEN, allow_empty: bool = True) -> str:
    if type(value) is not str:
        raise WireError("malformed", f"{name} must be a string, got {type(value).__name__}")
    if len(value) > max_len or (not allow_empty and not value):
        raise WireError("malformed", f"{name} must be {0 if allow_empty else 1}-{max_len} characters")
    return value


def _as_array(value: Any, dtype: np.dtype, name: str) -> np.ndarray:
    """``value`` as a C-contiguous array of ``dtype`` (no copy when it already is one)."""
    try:
        # np.asarray, not np.ascontiguousarray: the latter turns 0-d arrays into shape (1,).
        array = np.asarray(value, dtype=dtype, order="C")
    except (TypeError, ValueError) as error:
        raise WireError("malformed", f"{name} is not convertible to {dtype.str}: {error}") from None
    if array.size > MAX_ARRAY_ELEMENTS:
        raise WireError("too_large", f"{name} has {array.size} elements, limit {MAX_ARRAY_ELEMENTS}")
    return array


def _require_finite_array(array: np.ndarray, name: str) -> None:
    if not np.isfinite(array).all():
        raise WireError("nonfinite", f"{name} holds NaN or Inf")


def _require_shape(array: np.ndarray, name: str, shape: tuple[int | None, ...]) -> None:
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


def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


@dataclass(frozen=True, slots=True, eq=False)
class TransitionBatch:
    """Actor -> learner: ``n`` consecutive env steps of one actor (SAC), or a rollout share (PPO).

    Row ``i`` is actor-local env step ``first_step + i``, collected with weights
    ``policy_version`` (-1: before any weights, the uniform-random warm-up policy).
    Shapes: ``obs``/``next_obs`` f32[n, D], ``act`` f32[n, A], ``rew`` f32[n], ``terminated``/
    ``truncated`` bool[n], ``episode`` i64[n] (actor-local episode index), ``logp`` f32[n] (the
    behaviour policy's log-prob, PPO only) or None. Arrays are coerced to these dtypes.
    """

    TYPE: ClassVar[str] = "transition_batch"
    header: Header
    policy_version: int
    first_step: int
    obs: np.ndarray
    act: np.ndarray
    rew: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    episode: np.ndarray
    logp: np.ndarray | None = None

    def __post_init__(self) -> None:
        _set(self, "policy_version", _require_int(self.policy_version, "policy_version", minimum=-1))
        _set(self, "first_step", _require_int(self.first_step, "first_step", minimum=0))
        for name, dtype in self._array_dtypes():
            _set(self, name, _as_array(getattr(self, name), dtype, name))
        self._check_shapes()
        for name in ("obs", "act", "rew", "next_obs", "logp"):
            if getattr(self, name) is not None:
                _require_finite_array(getattr(self, name), name)

    def _array_dtypes(self) -> list[tuple[str, np.dtype]]:
        dtypes = [("obs", F32), ("act", F32), ("rew", F32), ("next_obs", F32),
                  ("terminated", BOOL), ("truncated", BOOL), ("episode", I64)]
        return dtypes + ([("logp", F32)] if self.logp is not None else [])

    def _check_shapes(self) -> None:
        _require_shape(self.obs, "obs", (None, None))
        n, obs_dim = self.obs.shape
        if n == 0 or obs_dim == 0:
            raise WireError("shape", f"obs has shape {self.obs.shape}; a batch needs n >= 1 rows of D >= 1")
        _require_shape(self.act, "act", (n, None))
        if self.act.shape[1] == 0:
            raise WireError("shape", "act has 0 columns; A must be >= 1")
        _require_shape(self.next_obs, "next_obs", (n, obs_dim))
        for name in ("rew", "terminated", "truncated", "episode", "logp"):
            if getattr(self, name) is not None:
                _require_shape(getattr(self, name), name, (n,))

    @property
    def n(self) -> int:
        """Number of transitions (rows)."""
        return self.obs.shape[0]


@dataclass(frozen=True, slots=True, eq=False)
class Weights:
    """Learner -> actors: policy weights ``version`` after ``updates`` updates and ``env_steps``
    global env steps, for an env with ``obs_dim``/``act_dim``, algorithm ``algo`` and auxiliary
    task ``aux``; ``tensors`` maps state-dict names to float32 arrays (encoder phi_s included).
    """

    TYPE: ClassVar[str] = "weights"
    header: Header
    version: int
    updates: int
    env_steps: int
    obs_dim: int
    act_dim: int
    algo: str
    aux: str
    tensors: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("version", "updates", "env_steps"):
            _set(self, name, _require_int(getattr(self, name), name, minimum=0))
        for name in ("obs_dim", "act_dim"):
            _set(self, name, _require_int(getattr(self, name), name, minimum=1))
        _require_text(self.algo, "algo", MAX_ID_LEN, allow_empty=False)
        _require_text(self.aux, "aux", MAX_ID_LEN)
        if not isinstance(self.tensors, dict):
            raise WireError("malformed", f"tensors must be a dict, got {type(self.tensors).__name__}")
        tensors = {}
        for name, value in self.tensors.items():
            _require_text(name, "tensor name", MAX_NAME_LEN, allow_empty=False)
            tensors[name] = _as_array(value, F32, f"tensor {name!r}")
            _require_finite_array(tensors[name], f"tensor {name!r}")
        _set(self, "tensors", tensors)


@dataclass(frozen=True, slots=True)
class Credits:
    """Learner -> one actor: ``actor`` may have sent ``granted`` env steps in total (cumulative and
    monotonic, so a lost or duplicated grant is harmless); ``received_seq`` is the last contiguous
    transition seq the learner received from it (-1: none yet) and ``received_steps`` the env
    steps it holds from it, so a restarted actor with the same id continues both counts.
    ``min_version``: the actor spends this grant only while it holds weights of at least this
    version from this learner (-1: any policy, the random warm-up one included). PPO sets it to the
    epoch's weights, so no rollout is collected with a policy the learner already left behind.
    """

    TYPE: ClassVar[str] = "credits"
    header: Header
    actor: str
    granted: int
    received_seq: int
    received_steps: int = 0
    min_version: int = -1

    def __post_init__(self) -> None:
        _require_id(self.actor, "actor")
        _set(self, "granted", _require_int(self.granted, "granted", minimum=0))
        _set(self, "received_seq", _require_int(self.received_seq, "received_seq", minimum=-1))
        _set(self, "received_steps", _require_int(self.received_steps, "received_steps", minimum=0))
        _set(self, "min_version", _require_int(self.min_version, "min_version", minimum=-1))


@dataclass(frozen=True, slots=True)
class Episode:
    """Actor -> all: one finished episode's return ``ret`` and ``length``, collected with weights
    ``policy_version`` (-1: warm-up random policy), ending at actor-local env step ``env_steps``.
    """

    TYPE: ClassVar[str] = "episode"
    header: Header
    ret: float
    length: int
    policy_version: int
    env_steps: int

    def __post_init__(self) -> None:
        _set(self, "ret", _require_finite_float(self.ret, "ret"))
        _set(self, "length", _require_int(self.length, "length", minimum=0))
        _set(self, "policy_version", _require_int(self.policy_version, "policy_version", minimum=-1))
        _set(self, "env_steps", _require_int(self.env_steps, "env_steps", minimum=0))


@dataclass(frozen=True, slots=True)
class Metrics:
    """Any service -> all: named finite scalars (losses, rates, queue depths); ints stay ints."""

    TYPE: ClassVar[str] = "metrics"
    header: Header
    values: dict[str, float]

    def __post_init__(self) -> None:
        if not isinstance(self.values, dict):
            raise WireError("malformed", f"values must be a dict, got {type(self.values).__name__}")
        _set(self, "values", {
            _require_text(name, "metric name", MAX_NAME_LEN, allow_empty=False): _metric_value(value, name)
            for name, value in self.values.items()
        })


def _metric_value(value: Any, name: str) -> float | int:
    if type(value) is int or isinstance(value, np.integer):
        return int(value)
    return _require_finite_float(value, f"metric {name!r}")


@dataclass(frozen=True, slots=True)
class Eval:
    """Evaluator -> all: deterministic-policy episode ``returns`` and ``lengths`` (same length) of
    weights ``policy_version``, evaluated at global env step ``env_steps``.
    """

    TYPE: ClassVar[str] = "eval"
    header: Header
    env_steps: int
    policy_version: int
    returns: list[float]
    lengths: list[int]

    def __post_init__(self) -> None:
        _set(self, "env_steps", _require_int(self.env_steps, "env_steps", minimum=0))
        _set(self, "policy_version", _require_int(self.policy_version, "policy_version", minimum=-1))
        if not isinstance(self.returns, (list, tuple)) or not isinstance(self.lengths, (list, tuple)):
            raise WireError("malformed", "returns and lengths must be lists")
        _set(self, "returns", [_require_finite_float(r, "returns[i]") for r in self.returns])
        _set(self, "lengths", [_require_int(n, "lengths[i]", minimum=0) for n in self.lengths])
        if len(self.returns) != len(self.lengths):
            raise WireError("shape", f"{len(self.returns)} returns but {len(self.lengths)} lengths")


@dataclass(frozen=True, slots=True)
class Control:
    """Run-wide command: ``command`` is one of ``CONTROL_COMMANDS`` ("stop"); ``reason`` is free text."""

    TYPE: ClassVar[str] = "control"
    header: Header
    command: str
    reason: str = ""

    def __post_init__(self) -> None:
        if self.command not in CONTROL_COMMANDS:
            raise WireError("malformed", f"command {self.command!r:.40} not in {sorted(CONTROL_COMMANDS)}")
        _require_text(self.reason, "reason")


MAX_CONFIG_DEPTH = 8


@dataclass(frozen=True, slots=True)
class RunConfigMessage:
    """Learner -> all: the run config it trains with, as JSON-compatible data (``config``: the service
    config with secrets removed and ``resolved``, the full resolved RunConfig). The recorder writes it
    into the recording's metadata, so a recording reproduces whatever the recorder's own settings.
    """

    TYPE: ClassVar[str] = "run_config"
    header: Header
    config: dict

    def __post_init__(self) -> None:
        if type(self.config) is not dict or not isinstance(self.config.get("resolved"), dict):
            raise WireError("malformed", "config must be a map holding a 'resolved' map")
        _check_json_value(self.config, "config", 0)


def _check_json_value(value: Any, name: str, depth: int) -> None:
    if depth > MAX_CONFIG_DEPTH:
        raise WireError("malformed", f"{name} nests deeper than {MAX_CONFIG_DEPTH}")
    if type(value) is dict:
        for key, item in value.items():
            _require_text(key, f"{name} key", MAX_NAME_LEN, allow_empty=False)
            _check_json_value(item, f"{name}.{key}", depth + 1)
    elif type(value) is list:
        for item in value:
            _check_json_value(item, f"{name}[i]", depth + 1)
    elif type(value) is float:
        _require_finite_float(value, name)
    elif value is not None and type(value) not in (str, int, bool):
        raise WireError("malformed", f"{name} is a {type(value).__name__}, not JSON data")


TRACE_OPS = ("resumed", "ingest", "pretrain", "sac", "aux", "ppo", "restore", "final")


@dataclass(frozen=True, slots=True)
class Trace:
    """Learner -> recorder: what the learner did, in order, since its previous Trace.

    ``ops`` is a list of ``["ingest", actor, seq]`` (that transition batch entered the replay),
    ``["pretrain", n]`` / ``["sac", n]`` / ``["aux", n]`` (n updates of that kind),
    ``["ppo", [[actor, seq], ...]]`` (one PPO update on exactly those batches) and
    ``["resumed", sha256]`` (the learner started from a checkpoint of that state hash: the history
    before it is in an earlier recording), ``["restore", sha256]`` (after repeated non-finite updates the agent was reloaded from its last
    checkpoint, of that hash: a reproduction cannot go past it) and ``["final", sha256]`` (hash of
    the final agent state). With the recorded transitions this
    is everything needed to re-run the learner offline to bit-identical weights.
    """

    TYPE: ClassVar[str] = "trace"
    header: Header
    ops: list

    def __post_init__(self) -> None:
        if type(self.ops) is not list:
            raise WireError("malformed", f"ops must be a list, got {type(self.ops).__name__}")
        for op in self.ops:
            _check_trace_op(op)


def _check_trace_op(op: Any) -> None:
    if type(op) is not list or not op or op[0] not in TRACE_OPS:
        raise WireError("malformed", f"trace op {op!r:.60} is not [name, ...] with name in {TRACE_OPS}")
    name, args = op[0], op[1:]
    if name == "ingest" and len(args) == 2:
        _require_id(args[0], "trace actor")
        _require_int(args[1], "trace seq", minimum=0)
    elif name in ("pretrain", "sac", "aux") and len(args) == 1:
        _require_int(args[0], f"trace {name} count", minimum=0)
    elif name == "aux" and len(args) == 2:  # PPO: [aux, count, rows of the current rollout sampled]
        _require_int(args[0], "trace aux count", minimum=0)
        _require_int(args[1], "trace aux recent rows", minimum=0)
    elif name == "ppo" and len(args) == 1 and type(args[0]) is list:
        for pair in args[0]:
            _check_trace_op(["ingest", *pair] if type(pair) is list else pair)
    elif name in ("resumed", "restore", "final") and len(args) == 1:
        _require_text(args[0], "trace hash", MAX_ID_LEN, allow_empty=False)
    else:
        raise WireError("malformed", f"trace op {op!r:.60} has the wrong arguments")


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
    wire_dtype = WIRE_DTYPES.get(value["dtype"]) if type(value["dtype"]) is str else None
    if wire_dtype is None:
        raise WireError("malformed", f"{name} has unknown dtype {value['dtype']!r:.40}; allowed {sorted(WIRE_DTYPES)}")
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
    if dtype == BOOL and array.size and array.view(np.uint8).max() > 1:
        raise WireError("malformed", f"{name} is bool but holds bytes other than 0 and 1")
    return array


def _decode_shape(shape: Any, name: str) -> tuple[int, ...]:
    if type(shape) is not list or len(shape) > MAX_ARRAY_NDIM:
        raise WireError("malformed", f"{name}.shape must be a list of <= {MAX_ARRAY_NDIM} non-negative ints")
    count = 1
    for dim in shape:
        if type(dim) is not int or dim < 0:
            raise WireError("malformed", f"{name}.shape must be a list of <= {MAX_ARRAY_NDIM} non-negative ints")
        if dim > MAX_ARRAY_ELEMENTS:
            count = dim
            break
        count *= dim
    if count > MAX_ARRAY_ELEMENTS:
        raise WireError("too_large", f"{name} declares shape {shape}, above the {MAX_ARRAY_ELEMENTS}-element limit")
    return tuple(shape)


def _decode_tensor_map(value: Any, name: str) -> dict[str, np.ndarray]:
    if type(value) is not dict:
        raise WireError("malformed", f"{name} must be a map of name -> array")
    for tensor_name in value:
        _require_text(tensor_name, "tensor name", MAX_NAME_LEN, allow_empty=False)
    return {tensor_name: _decode_array(array, f"tensor {tensor_name!r}", F32) for tensor_name, array in value.items()}


def _as_is(value: Any, name: str) -> Any:
    """Scalars, strings, lists and maps go to the constructor unchanged: it checks them."""
    return value


def _plain(json_schema: dict[str, Any]) -> _Codec:
    return _Codec(lambda value: value, _as_is, json_schema)


def _array(dtype: np.dtype, optional: bool = False) -> _Codec:
    def encode(value: np.ndarray | None) -> Any:
        return None if value is None else _encode_array(value)

    def decode(value: Any, name: str) -> np.ndarray | None:
        return None if optional and value is None else _decode_array(value, name, dtype)

    return _Codec(encode, decode, {"type": "object", "description": f"array of {dtype.str}"})


_INT = _plain({"type": "integer"})
_FLOAT = _plain({"type": "number"})
_STR = _plain({"type": "string"})
_FLOAT_LIST = _plain({"type": "array", "items": {"type": "number"}})
_INT_LIST = _plain({"type": "array", "items": {"type": "integer"}})
_SCALAR_MAP = _plain({"type": "object", "additionalProperties": {"type": "number"}})
_OPS = _plain({"type": "array"})
_F32_ARRAY, _BOOL_ARRAY, _I64_ARRAY = _array(F32), _array(BOOL), _array(I64)
_TENSORS = _Codec(lambda tensors: {k: _encode_array(v) for k, v in tensors.items()}, _decode_tensor_map,
                  {"type": "object"})


def _eval_mean(msg: Eval) -> float:
    return sum(msg.returns) / len(msg.returns) if msg.returns else 0.0


@dataclass(frozen=True)
class MessageSpec:
    """One message type on the wire: its class, its stream (the key's third part), whether the key
    ends in the sender's id, its body fields in order, and whether the recorder also writes it as
    JSON (``json_extras``: derived fields added there, e.g. an evaluation's mean return)."""

    cls: type
    stream: str
    per_sender: bool
    fields: tuple[tuple[str, _Codec], ...]
    as_json: bool = False
    json_extras: tuple[tuple[str, dict[str, Any], Callable[[Any], Any]], ...] = ()
    wire_keys: frozenset[str] = field(init=False)  # the exact keys of the msgpack map

    def __post_init__(self) -> None:
        _set(self, "wire_keys", frozenset(_HEADER_KEYS) | {name for name, _ in self.fields})


REGISTRY: tuple[MessageSpec, ...] = (
    MessageSpec(TransitionBatch, "transitions", True, (
        ("policy_version", _INT), ("first_step", _INT), ("obs", _F32_ARRAY), ("act", _F32_ARRAY),
        ("rew", _F32_ARRAY), ("next_obs", _F32_ARRAY), ("terminated", _BOOL_ARRAY),
        ("truncated", _BOOL_ARRAY), ("episode", _I64_ARRAY), ("logp", _array(F32, optional=True)))),
    MessageSpec(Weights, "weights", False, (
        ("version", _INT), ("updates", _INT), ("env_steps", _INT), ("obs_dim", _INT),
        ("act_dim", _INT), ("algo", _STR), ("aux", _STR), ("tensors", _TENSORS))),
    MessageSpec(Credits, "credits", True, (
        ("actor", _STR), ("granted", _INT), ("received_seq", _INT), ("received_steps", _INT),
        ("min_version", _INT))),
    MessageSpec(Episode, "episodes", True, (
        ("ret", _FLOAT), ("length", _INT), ("policy_version", _INT), ("env_steps", _INT)), as_json=True),
    MessageSpec(Metrics, "metrics", True, (("values", _SCALAR_MAP),), as_json=True),
    MessageSpec(Eval, "eval", False, (
        ("env_steps", _INT), ("policy_version", _INT), ("returns", _FLOAT_LIST), ("lengths", _INT_LIST)),
        as_json=True, json_extras=(("mean_return", {"type": "number", "description": "mean of returns (0 if none), "
                                                    "for plotting"}, _eval_mean),)),
    MessageSpec(Control, "control", False, (("command", _STR), ("reason", _STR))),
    MessageSpec(Trace, "trace", False, (("ops", _OPS),)),
    MessageSpec(RunConfigMessage, "config", False, (("config", _plain({"type": "object"})),)),
)

SPECS: dict[type, MessageSpec] = {spec.cls: spec for spec in REGISTRY}
STREAM_TYPES: dict[str, type] = {spec.stream: spec.cls for spec in REGISTRY}
STREAMS_WITH_ID = tuple(spec.stream for spec in REGISTRY if spec.per_sender)
STREAMS_WITHOUT_ID = tuple(spec.stream for spec in REGISTRY if not spec.per_sender)
Message = Union[tuple(spec.cls for spec in REGISTRY)]  # noqa: UP007 - built from the registry
M = TypeVar("M")


def message_type_for_key(key: str) -> type | None:
    """The message type carried on a concrete spf key, or None (not an spf data key)."""
    try:
        _, stream, _ = parse_key(key)
    except ValueError:
        return None
    return STREAM_TYPES.get(stream)


_HEADER_JSON = {
    "run": {"type": "string"},
    "sender": {"type": "string"},
    "seq": {"type": "integer"},
    "t": {"type": "number", "description": "wall-clock seconds at send"},
}


def _json_schema(spec: MessageSpec) -> dict[str, Any]:
    properties = {name: codec.json for name, codec in spec.fields}
    properties.update({name: schema for name, schema, _ in spec.json_extras})
    return {"$schema": "http://json-schema.org/draft-07/schema#", "title": f"spf.{spec.cls.__name__}",
            "type": "object", "properties": {**_HEADER_JSON, **properties}}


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
    if version != SCHEMA_VERSION:
        raise WireError("version", f"schema version {version}, this build speaks {SCHEMA_VERSION}")


def _check_fields(wire: dict, spec: MessageSpec) -> None:
    type_tag = spec.cls.TYPE
    if wire.get("type") != type_tag:
        raise WireError("malformed", f"type {wire.get('type')!r:.40}, expected {type_tag!r}")
    expected = spec.wire_keys
    if wire.keys() != expected:
        missing, extra = sorted(expected - wire.keys()), sorted(wire.keys() - expected)
        raise WireError("malformed", f"{type_tag}: missing fields {missing}, unexpected fields {extra}")


def _decode_header(wire: dict, run: str | None) -> Header:
    _require_id(wire["run"], "run")
    if run is not None and wire["run"] != run:
        raise WireError("run", f"message of run {wire['run']!r}, expected {run!r}")
    return Header(wire["run"], wire["sender"], wire["seq"], wire["t"], wire["v"])


class RejectCounter:
    """Counts refused messages per kind and per sender (thread-safe); logs the first of each (sender, kind).

    The sender is the id the key names (not the header, which a peer writes). One log line per sender
    and kind keeps a flood from flooding the log; ``counts()`` and ``by_sender()`` feed the metrics
    stream so the rest stay visible. Senders beyond ``MAX_REJECT_SENDERS`` share the ``other`` bucket.
    """

    def __init__(self, logger: logging.Logger | None = None):
        self._logger = logger or logging.getLogger(__name__)
        self._lock = threading.Lock()
        self._counts = dict.fromkeys(REJECT_KINDS, 0)
        self._senders: dict[str, int] = {}
        self._logged: set[tuple[str, str]] = set()

    def count(self, error: WireError, key: str) -> None:
        """Record one refusal of a message received on ``key``."""
        sender = sender_of_key(key)
        with self._lock:
            self._counts[error.kind] += 1
            if sender not in self._senders and len(self._senders) >= MAX_REJECT_SENDERS:
                sender = "other"
            self._senders[sender] = self._senders.get(sender, 0) + 1
            first = (sender, error.kind) not in self._logged
            if first:
                self._logged.add((sender, error.kind))
        if first:
            self._logger.warning("refused a message from %r on %.160s (%s); further %r refusals from it are only "
                                 "counted", sender, key, error, error.kind)

    def decode(self, key: str, payload: bytes, expected_type: type[M], run: str | None) -> M | None:
        """:func:`decode`, counting and returning None instead of raising on a bad key or payload."""
        try:
            parse_key(key)
            return decode(payload, expected_type, run)
        except WireError as error:
            self.count(error, key)
            return None

    def counts(self) -> dict[str, int]:
        """Refusals so far, per kind (every kind present, zeros included)."""
        with self._lock:
            return dict(self._counts)

    def by_sender(self) -> dict[str, int]:
        """Refusals so far, per sender id named by the key (``?``: the key named none)."""
        with self._lock:
            return dict(self._senders)

    @property
    def total(self) -> int:
        """Refusals so far, all kinds together."""
        with self._lock:
            return sum(self._counts.values())
