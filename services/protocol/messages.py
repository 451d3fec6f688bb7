"""The spf messages: what each stream carries, as frozen dataclasses that check themselves.

Construction runs every check a receiver runs (the decoder builds messages through the same
constructors), so a message that exists is one a receiver accepts: arrays coerced to their wire
dtypes, C-contiguous and finite, shapes consistent, ids and texts within their limits. A message is
a ``Header`` (who sent it, when, in which order) and its body fields, each annotated with its wire kind
(``wire.Int``, ``wire.F32Array``, ...: ``wire_types``), in wire order; ``codec`` turns it into bytes from these.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from spf_core import trace
from spf_core.schedule import Rollout

from . import checks, keys
from . import wire_types as wire
from .errors import WireError

SCHEMA_VERSION = 1
CONTROL_COMMANDS = frozenset({"stop"})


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
        checks.require_id(self.run, "run")
        checks.require_id(self.sender, "sender")
        _set(self, "seq", checks.require_int(self.seq, "seq", minimum=0))
        _set(self, "t", checks.require_finite_float(self.t, "t"))


class Stamper:
    """Issues the headers of one sender on one key: seq ``start_seq``, +1, ... and the time.

    Thread-safe: ``itertools.count`` hands out each number once even under concurrent calls.
    """

    def __init__(self, run: str, sender: str, start_seq: int = 0):
        self.run = keys.validate_id(run, "run")
        self.sender = keys.validate_id(sender, "sender")
        self._seq = itertools.count(start_seq)

    def __call__(self) -> Header:
        """The next header: the next seq and the current wall-clock time."""
        return Header(self.run, self.sender, next(self._seq), time.time())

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
    policy_version: wire.Int
    first_step: wire.Int
    obs: wire.F32Array
    act: wire.F32Array
    rew: wire.F32Array
    next_obs: wire.F32Array
    terminated: wire.BoolArray
    truncated: wire.BoolArray
    episode: wire.I64Array
    logp: wire.OptionalF32Array = None

    def __post_init__(self) -> None:
        _set(self, "policy_version", checks.require_int(self.policy_version, "policy_version", minimum=-1))
        _set(self, "first_step", checks.require_int(self.first_step, "first_step", minimum=0))
        arrays = [(name, kind.dtype) for name, kind in wire.body_fields(TransitionBatch)
                  if kind.dtype is not None and not (kind.optional and getattr(self, name) is None)]
        for name, dtype in arrays:
            _set(self, name, checks.as_array(getattr(self, name), dtype, name))
        self._check_shapes()
        for name, dtype in arrays:
            if dtype == checks.F32:
                checks.require_finite_array(getattr(self, name), name)

    def _check_shapes(self) -> None:
        checks.require_shape(self.obs, "obs", (None, None))
        n, obs_dim = self.obs.shape
        if n == 0 or obs_dim == 0:
            raise WireError("shape", f"obs has shape {self.obs.shape}; a batch needs n >= 1 rows of D >= 1")
        checks.require_shape(self.act, "act", (n, None))
        if self.act.shape[1] == 0:
            raise WireError("shape", "act has 0 columns; A must be >= 1")
        checks.require_shape(self.next_obs, "next_obs", (n, obs_dim))
        for name in ("rew", "terminated", "truncated", "episode", "logp"):
            if getattr(self, name) is not None:
                checks.require_shape(getattr(self, name), name, (n,))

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
    version: wire.Int
    updates: wire.Int
    env_steps: wire.Int
    obs_dim: wire.Int
    act_dim: wire.Int
    algo: wire.Str
    aux: wire.Str
    tensors: wire.Tensors = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("version", "updates", "env_steps"):
            _set(self, name, checks.require_int(getattr(self, name), name, minimum=0))
        for name in ("obs_dim", "act_dim"):
            _set(self, name, checks.require_int(getattr(self, name), name, minimum=1))
        checks.require_text(self.algo, "algo", keys.MAX_ID_LEN, allow_empty=False)
        checks.require_text(self.aux, "aux", keys.MAX_ID_LEN)
        if not isinstance(self.tensors, dict):
            raise WireError("malformed", f"tensors must be a dict, got {type(self.tensors).__name__}")
        tensors = {}
        for name, value in self.tensors.items():
            checks.require_text(name, "tensor name", checks.MAX_NAME_LEN, allow_empty=False)
            tensors[name] = checks.as_array(value, checks.F32, f"tensor {name!r}")
            checks.require_finite_array(tensors[name], f"tensor {name!r}")
        _set(self, "tensors", tensors)


@dataclass(frozen=True, slots=True)
class Credits:
    """Learner -> one actor: ``actor`` may have sent ``granted`` env steps in total (cumulative and
    monotonic, so a lost or duplicated grant is harmless); ``received_seq`` is the last
    transition seq the learner received from it (-1: none yet) and ``received_steps`` the env
    steps it holds from it, so a restarted actor with the same id continues both counts. A
    ``received_seq`` beyond every seq the actor sent means its grant was voided (its token went):
    the actor takes this grant, smaller or not, and continues at these counts (docs/wire.md).
    ``min_version``: the actor spends this grant only while it holds weights of at least this
    version from this learner (-1: any policy, the random warm-up one included). PPO sets it to the
    epoch's weights, so no rollout is collected with a policy the learner already left behind.
    """

    TYPE: ClassVar[str] = "credits"
    header: Header
    actor: wire.Str
    granted: wire.Int
    received_seq: wire.Int
    received_steps: wire.Int = 0
    min_version: wire.Int = -1

    def __post_init__(self) -> None:
        checks.require_id(self.actor, "actor")
        _set(self, "granted", checks.require_int(self.granted, "granted", minimum=0))
        _set(self, "received_seq", checks.require_int(self.received_seq, "received_seq", minimum=-1))
        _set(self, "received_steps", checks.require_int(self.received_steps, "received_steps", minimum=0))
        _set(self, "min_version", checks.require_int(self.min_version, "min_version", minimum=-1))


@dataclass(frozen=True, slots=True)
class Episode:
    """Actor -> all: one finished episode's return ``ret`` and ``length``, collected with weights
    ``policy_version`` (-1: warm-up random policy), ending at actor-local env step ``env_steps``.
    """

    TYPE: ClassVar[str] = "episode"
    header: Header
    ret: wire.Float
    length: wire.Int
    policy_version: wire.Int
    env_steps: wire.Int

    def __post_init__(self) -> None:
        _set(self, "ret", checks.require_finite_float(self.ret, "ret"))
        _set(self, "length", checks.require_int(self.length, "length", minimum=0))
        _set(self, "policy_version", checks.require_int(self.policy_version, "policy_version", minimum=-1))
        _set(self, "env_steps", checks.require_int(self.env_steps, "env_steps", minimum=0))


@dataclass(frozen=True, slots=True)
class Metrics:
    """Any service -> all: named finite scalars (losses, rates, queue depths); ints stay ints."""

    TYPE: ClassVar[str] = "metrics"
    header: Header
    values: wire.ScalarMap

    def __post_init__(self) -> None:
        if not isinstance(self.values, dict):
            raise WireError("malformed", f"values must be a dict, got {type(self.values).__name__}")
        _set(self, "values", {
            checks.require_text(name, "metric name", checks.MAX_NAME_LEN, allow_empty=False): _metric_value(value, name)
            for name, value in self.values.items()
        })


def _metric_value(value: Any, name: str) -> float | int:
    if type(value) is int or isinstance(value, np.integer):
        return int(value)
    return checks.require_finite_float(value, f"metric {name!r}")


@dataclass(frozen=True, slots=True)
class Eval:
    """Evaluator -> all: deterministic-policy episode ``returns`` and ``lengths`` (same length) of
    weights ``policy_version``, evaluated at global env step ``env_steps``.
    """

    TYPE: ClassVar[str] = "eval"
    header: Header
    env_steps: wire.Int
    policy_version: wire.Int
    returns: wire.FloatList
    lengths: wire.IntList

    def __post_init__(self) -> None:
        _set(self, "env_steps", checks.require_int(self.env_steps, "env_steps", minimum=0))
        _set(self, "policy_version", checks.require_int(self.policy_version, "policy_version", minimum=-1))
        if not isinstance(self.returns, (list, tuple)) or not isinstance(self.lengths, (list, tuple)):
            raise WireError("malformed", "returns and lengths must be lists")
        _set(self, "returns", [checks.require_finite_float(r, "returns[i]") for r in self.returns])
        _set(self, "lengths", [checks.require_int(n, "lengths[i]", minimum=0) for n in self.lengths])
        if len(self.returns) != len(self.lengths):
            raise WireError("shape", f"{len(self.returns)} returns but {len(self.lengths)} lengths")


@dataclass(frozen=True, slots=True)
class Control:
    """Run-wide command: ``command`` is one of ``CONTROL_COMMANDS`` ("stop"); ``reason`` is free text."""

    TYPE: ClassVar[str] = "control"
    header: Header
    command: wire.Str
    reason: wire.Str = ""

    def __post_init__(self) -> None:
        if self.command not in CONTROL_COMMANDS:
            raise WireError("malformed", f"command {self.command!r:.40} not in {sorted(CONTROL_COMMANDS)}")
        checks.require_text(self.reason, "reason")


MAX_CONFIG_DEPTH = 8


@dataclass(frozen=True, slots=True)
class RunConfigMessage:
    """Learner -> all: the run config it trains with, as JSON-compatible data (``config``: the service
    config with secrets removed and ``resolved``, the full resolved RunConfig). The recorder writes it
    into the recording's metadata, so a recording reproduces whatever the recorder's own settings.
    """

    TYPE: ClassVar[str] = "run_config"
    header: Header
    config: wire.JsonMap

    def __post_init__(self) -> None:
        if type(self.config) is not dict or not isinstance(self.config.get("resolved"), dict):
            raise WireError("malformed", "config must be a map holding a 'resolved' map")
        _check_json_value(self.config, "config", 0)


def _check_json_value(value: Any, name: str, depth: int) -> None:
    if depth > MAX_CONFIG_DEPTH:
        raise WireError("malformed", f"{name} nests deeper than {MAX_CONFIG_DEPTH}")
    if type(value) is dict:
        for key, item in value.items():
            checks.require_text(key, f"{name} key", checks.MAX_NAME_LEN, allow_empty=False)
            _check_json_value(item, f"{name}.{key}", depth + 1)
    elif type(value) is list:
        for item in value:
            _check_json_value(item, f"{name}[i]", depth + 1)
    elif type(value) is float:
        checks.require_finite_float(value, name)
    elif value is not None and type(value) not in (str, int, bool):
        raise WireError("malformed", f"{name} is a {type(value).__name__}, not JSON data")


@dataclass(frozen=True, slots=True)
class Trace:
    """Learner -> recorder: what the learner did, in order, since its previous Trace.

    ``ops`` are `spf_core.trace` entries, encoded by its one codec (the grammar is written there): the batches
    that entered the replay, the updates done on them, and the state hashes at a resume, a restore and the end.
    With the recorded transitions this is everything needed to re-run the learner offline to bit-identical weights.
    """

    TYPE: ClassVar[str] = "trace"
    header: Header
    ops: wire.Ops

    def __post_init__(self) -> None:
        if type(self.ops) is not list:
            raise WireError("malformed", f"ops must be a list, got {type(self.ops).__name__}")
        for op in self.ops:
            _check_trace_op(op)


def _check_trace_op(op: Any) -> None:
    """One of `spf_core.trace`'s entries, with the wire's own rules on its ids and hashes."""
    try:
        entry = trace.decode(op)
    except trace.TraceError as error:
        raise WireError("malformed", str(error)) from None
    for ref in entry.batches if isinstance(entry, Rollout) else [entry]:
        if isinstance(ref, trace.Ingest):
            checks.require_id(ref.actor, "trace actor")
            if ref.digest is not None:
                checks.require_text(ref.digest, "trace batch digest", keys.MAX_ID_LEN, allow_empty=False)
        elif isinstance(ref, (trace.Resumed, trace.Restore, trace.Final)):
            checks.require_text(ref.hash, "trace hash", keys.MAX_ID_LEN, allow_empty=False)