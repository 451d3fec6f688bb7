"""The training trace: what a `Trainer` did, in order, as typed entries, and its one codec.

The trace plus the transitions it names determine a run's final weights bit for bit (same machine, torch build
and thread count): the learner records it (the `Trace` wire message carries `encode`d entries), and
`spf reproduce` replays the `decode`d entries on a fresh `Trainer`. Its entries are the schedule's ops
(`Pretrain`, `RlUpdates`, `Aux`, `Rollout`) and:

    Ingest(actor, seq, digest)   the batch of that actor and seq (and `batch_digest`) entered the replay
    Resumed(hash)                the trainer started from a checkpoint of that state hash (the history before
                                 it is in an earlier recording)
    Restore(hash)                after repeated non-finite updates it reloaded its checkpoint of that hash
    Final(hash)                  the state hash of the final agent

On the wire each is a list: ``["ingest", actor, seq, digest]`` (recordings before the digest: no 4th element),
``["pretrain", n]``, ``[algo, n]`` for an off-policy family's n RL updates (``["sac", n]``, ``["td3", n]``),
``["aux", n]`` or ``["aux", n, recent]`` (PPO's aux updates sampled from the rollout's `recent` rows),
``[algo, [[actor, seq, digest], ...]]`` for an on-policy update on exactly those batches (``["ppo", ...]``),
``["resumed", hash]``, ``["restore", hash]``, ``["final", hash]``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .families import FAMILIES
from .schedule import Aux, Pretrain, RlUpdates, Rollout

RL_UPDATE_NAMES = tuple(name for name, f in FAMILIES.items() if not f.on_policy)
ROLLOUT_NAMES = tuple(name for name, f in FAMILIES.items() if f.on_policy)


class TraceError(ValueError):
    """A trace entry that is not one of the grammar's (the wire refuses it as malformed)."""


@dataclass(frozen=True)
class Ingest:
    actor: str
    seq: int
    digest: str | None = None


@dataclass(frozen=True)
class Resumed:
    hash: str


@dataclass(frozen=True)
class Restore:
    hash: str


@dataclass(frozen=True)
class Final:
    hash: str


Entry = Ingest | Pretrain | RlUpdates | Aux | Rollout | Resumed | Restore | Final
_HASHED = {"resumed": Resumed, "restore": Restore, "final": Final}
NAMES = ("ingest", "pretrain", *RL_UPDATE_NAMES, "aux", *ROLLOUT_NAMES, *_HASHED)


def encode(entry: Entry, algo: str) -> list:
    """An entry as its wire list; ``algo`` names the RL updates and rollouts (spf_core.families)."""
    match entry:
        case Ingest(actor, seq, digest):
            return ["ingest", actor, seq] + ([] if digest is None else [digest])
        case Pretrain(n):
            return ["pretrain", n]
        case RlUpdates(n):
            return [algo, n]
        case Aux(n, recent):
            return ["aux", n] + ([] if recent is None else [recent])
        case Rollout(batches):
            return [algo, [encode(ref_of(b), algo)[1:] for b in batches]]
        case Resumed(h) | Restore(h) | Final(h):
            return [type(entry).__name__.lower(), h]
    raise TypeError(f"not a trace entry: {entry!r}")


def ref_of(batch: Any) -> Ingest:
    """The `Ingest` naming a rollout's batch (a trainer's `Collected`, or a decoded reference itself)."""
    return batch if isinstance(batch, Ingest) else Ingest(batch.actor, batch.seq, batch.digest)


def decode(op: Any) -> Entry:
    """The entry of a wire list; `TraceError` for anything else. A rollout's batches decode to `Ingest`
    references (the caller fetches the batches they name)."""
    if type(op) is not list or not op or op[0] not in NAMES:
        raise TraceError(f"trace op {op!r:.60} is not [name, ...] with name in {NAMES}")
    name, args = op[0], op[1:]
    if name == "ingest" and len(args) in (2, 3):
        return Ingest(_text(args[0], "actor"), _count(args[1], "seq"), _text(args[2], "digest") if len(args) == 3
                      else None)
    if name in ("pretrain", *RL_UPDATE_NAMES) and len(args) == 1:
        return (Pretrain if name == "pretrain" else RlUpdates)(_count(args[0], f"{name} count"))
    if name == "aux" and len(args) in (1, 2):
        return Aux(_count(args[0], "aux count"), _count(args[1], "aux recent rows") if len(args) == 2 else None)
    if name in ROLLOUT_NAMES and len(args) == 1 and type(args[0]) is list:
        return Rollout([_ref(pair) for pair in args[0]])
    if name in _HASHED and len(args) == 1:
        return _HASHED[name](_text(args[0], "hash"))
    raise TraceError(f"trace op {op!r:.60} has the wrong arguments")


def _ref(pair: Any) -> Ingest:
    entry = decode(["ingest", *pair] if type(pair) is list else pair)
    if not isinstance(entry, Ingest):
        raise TraceError(f"a rollout's batch {pair!r:.60} is not [actor, seq, digest]")
    return entry


def _count(value: Any, what: str) -> int:
    if type(value) is not int or value < 0:
        raise TraceError(f"trace {what} {value!r:.40} is not a count")
    return value


def _text(value: Any, what: str) -> str:
    if type(value) is not str or not value:
        raise TraceError(f"trace {what} {value!r:.40} is not a non-empty string")
    return value
