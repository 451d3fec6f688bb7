"""`spf reproduce run.mcap`: re-run a recorded learner offline to the same final weights.

The online learner is asynchronous (several actors, credits, clocks), but every state change of
its training goes through `spf_core.trainer.Trainer` and is recorded on `spf/<run>/trace`. Replaying those
ops on the recorded transition batches, from the recorded config and seed, rebuilds the agent
exactly; the result is checked against the `final` hash the learner recorded.

Holds on the same machine (torch build, CPU kind, thread count). It breaks when: the recording
misses trace or transition messages (a recorder started late or died: reported, a truncated file by
its missing final hash), the learner
was resumed from a checkpoint mid-run (its pre-crash history is in another file), or the
learner ran on a GPU with non-deterministic kernels.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import torch

from spf_core.agent import make_agent
from spf_core.checkpoint import load_checkpoint, state_hash
from spf_core.config import RunConfig
from spf_core.envs import env_dims
from spf_core.runtime import apply_threads
from spf_core import trace
from spf_core.schedule import Rollout
from spf_core.trainer import Collected, Trainer
from services.learner.bounds import ValueBounds
from services.learner.intake import BatchChecks
from services.learner.training import batch_digest
from services.protocol import codec, keys, messages, refusals
from services.recording.reader import RecordingError, iter_messages, open_recording, topics_of_stream
from services.settings import LearnerSettings

logger = logging.getLogger("spf.reproduce")


class ReproduceError(RuntimeError):
    """The recording cannot be reproduced (missing messages, resumed run): says which."""


@dataclass
class Reproduction:
    run: str
    ops: int
    final_hash: str
    recorded_hash: str | None
    trainer: Trainer

    @property
    def identical(self) -> bool:
        return self.recorded_hash is not None and self.final_hash == self.recorded_hash


def read_recording(path: str | Path) -> tuple[RunConfig, str, dict[tuple[str, int], list[bytes]], list[messages.Trace]]:
    """The resolved config, run id, the transition payloads that pass the learner's own checks by (actor, seq) in
    arrival order, and the traces in seq order.

    A torn recording (recorder killed) is read up to its last complete chunk; what is missing then shows
    as missing trace or transition messages.
    """
    try:
        recording = open_recording(path)
        rc = recording.run_config()
    except RecordingError as error:
        raise ReproduceError(str(error)) from None
    run = recording.run
    checks = BatchChecks(run, env_dims(rc.train.env_id), recorded_bounds(recording.config))
    batches: dict[tuple[str, int], list[bytes]] = {}
    traces: list[messages.Trace] = []
    topics = topics_of_stream(recording, "transitions") + topics_of_stream(recording, "trace")
    rejects = refusals.RejectCounter(logger)
    for message in iter_messages(recording.path, topics):
        if keys.parse_key(message.topic)[1] == "transitions":
            # Keyed by the arrival key and the seq, in arrival order, those that pass the learner's own checks in
            # its order: what they refused (malformed, non-finite, wrong width, beyond the bounds, another sender
            # named in the header) moved no seq, so a later batch at that seq may be the one the learner trained
            # on; the trace's digest says which (`taken_batch`).
            passed = checks.passed(message.topic, message.data, rejects)
            if passed is not None and passed[1].header.sender == passed[0]:
                batches.setdefault((passed[0], passed[1].header.seq), []).append(message.data)
        else:
            traces.append(codec.decode(message.data, messages.Trace, run))
    traces = complete_traces(traces, str(path), run)
    return rc, run, batches, traces


def complete_traces(traces: list[messages.Trace], path: str, run: str) -> list[messages.Trace]:
    """The learner's traces in seq order; ReproduceError naming what is missing (none, the final hash, a seq)."""
    traces = sorted(traces, key=lambda t: t.header.seq)
    if not traces:
        raise ReproduceError(f"{path} holds no learner trace (spf/{run}/trace)")
    if not any(op[0] == "final" for op in traces[-1].ops):
        raise ReproduceError(f"{path} ends before the learner's final state hash (its last trace is seq "
                             f"{traces[-1].header.seq}): the recording is truncated (recorder killed or stopped early)")
    missing = sorted(set(range(traces[-1].header.seq + 1)) - {t.header.seq for t in traces})
    if missing:
        raise ReproduceError(f"{path} misses trace messages {missing[:5]}... (the recorder started late or lost them)")
    return traces


def recorded_bounds(config: dict) -> ValueBounds:
    """The learner's value bounds from the recorded service config (its ``learner`` section; the defaults when
    the recording holds only a recorder's config of an older form)."""
    section = config.get("learner") if isinstance(config.get("learner"), dict) else {}
    defaults = LearnerSettings()
    return ValueBounds(obs=float(section.get("obs_bound", defaults.obs_bound)),
                       reward=float(section.get("reward_bound", defaults.reward_bound)))


def reproduce(path: str | Path) -> Reproduction:
    return replay(*read_recording(path), source=str(path))


def replay(rc: RunConfig, run: str, payloads: dict[tuple[str, int], list[bytes]], traces: list[messages.Trace],
           source: str = "the recording") -> Reproduction:
    """Carry out the traced entries on the transition payloads (by arrival key's actor and seq, in arrival order)
    with a fresh `Trainer`: what `spf reproduce` does with a recording, and the simulator with what its network
    carried."""
    apply_threads(rc.train)
    trainer = Trainer(rc, *env_dims(rc.train.env_id), device="cpu")
    recorded_hash, n_ops = None, 0

    def collected(ref: trace.Ingest) -> Collected:
        msg = taken_batch(payloads.get((ref.actor, ref.seq), []), run, ref.actor, ref.seq, ref.digest)
        return Collected(ref.actor, ref.seq, ref.digest, msg)

    for recorded in traces:
        for op in recorded.ops:
            n_ops += 1
            match trace.decode(op):  # the wire checked the grammar already
                case trace.Ingest() as ref:
                    trainer.store(collected(ref).rows, ref.actor, ref.seq, ref.digest)
                case Rollout(refs):
                    trainer.apply(Rollout([collected(ref) for ref in refs]))
                case trace.Resumed(h):
                    raise ReproduceError(f"{source} is the recording of a learner resumed from a checkpoint (state "
                                         f"{h[:12]}): its earlier history is in the run's first recording; reproduce "
                                         f"that file (a resumed run is reproducible attempt by attempt only from its "
                                         f"first file)")
                case trace.Restore(h):
                    raise ReproduceError(f"the learner reloaded its checkpoint (state {h[:12]}) after repeated "
                                         f"non-finite updates at trace op {n_ops}: the recording cannot be replayed "
                                         f"past it")
                case trace.Final(h):
                    recorded_hash = h
                case update:
                    trainer.apply(update)
    return Reproduction(run, n_ops, state_hash(trainer.agent), recorded_hash, trainer)


def taken_batch(candidates: list[bytes], run: str, actor: str, seq: int,
                digest: str | None) -> messages.TransitionBatch:
    """The batch the learner took at (``actor``, ``seq``) among the recorded ``candidates`` that pass its own checks:
    the one of the trace's `batch_digest` (another may have been refused by its ledger, which moves no seq either:
    beyond its credit, say), or, in recordings before the digest, the first."""
    for payload in candidates:
        msg = codec.decode(payload, messages.TransitionBatch, run)
        if digest is None or batch_digest(msg) == digest:
            return msg
    raise ReproduceError(f"transition batch seq {seq} of actor {actor} was ingested online but is not recorded"
                         + (f" (none of the {len(candidates)} recorded at that seq is the one of digest {digest})"
                            if candidates else ""))


def checkpoint_hash(path: str | Path, like: Trainer) -> str:
    """The state hash of a checkpoint's agent, rebuilt with the reproduction's config and dims (CPU)."""
    online = make_agent(like.rc, like.agent.obs_dim, like.agent.act_dim, device="cpu")
    online.load_state_dict_full(load_checkpoint(path)["agent"])
    return state_hash(online)
