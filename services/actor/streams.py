"""An actor's K env streams: each env is its own sender on the wire. Pure, no bus, no threads, no envs.

An actor process steps `actor.envs = K` environments with one batched policy forward per step.
Everything the learner counts stays per env: env k of actor `a` is the stream `a-k` (just `a` when
K = 1, so a one-env actor is what it always was) with its own transitions, credits and episodes keys,
its own liveliness token, seqs, episode indices and seed. To the learner a K-env actor is K actors:
its ledger, the exact step budget, the episode links of the replay and `spf reproduce` are unchanged.

The process's credit is the sum of its streams' grants and each env steps only within its own
stream's grant (`CreditState`), so the process never exceeds what the learner granted it. The one
policy is shared: weights are taken when any stream accepts them and adopted by every stream.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from services.protocol import wire
from spf_core.envs import Step

from .credits import CreditState


def stream_ids(actor_id: str, envs: int) -> list[str]:
    """The sender ids of an actor's envs: ``actor_id`` itself for one env, else ``<actor_id>-<k>``."""
    if envs < 1:
        raise ValueError(f"actor.envs must be at least 1, got {envs}")
    ids = [actor_id] if envs == 1 else [f"{actor_id}-{k}" for k in range(envs)]
    for s in ids:
        wire.validate_id(s, f"env stream id (actor id {actor_id!r} with {envs} envs)")
    return ids


@dataclass
class EnvStream:
    """One env's sender state: its credit, the rows stepped since its last send, whether it started."""

    id: str
    credits: CreditState = field(default_factory=CreditState)
    rows: list[Step] = field(default_factory=list)
    started: bool = False  # took its first grant's counts (`CreditState.start`)


@dataclass(frozen=True)
class Plan:
    """What one iteration of the actor's loop does: the envs to step together, the envs to flush."""

    step: list[int]          # indices of the envs that step now (one batched forward)
    lacks_weights: bool      # some env has credit but waits for the grant's weights (PPO)


class Streams:
    """The K streams of one actor process."""

    def __init__(self, ids: list[str]):
        self.list = [EnvStream(s) for s in ids]
        self.by_id = {s.id: s for s in self.list}

    def __len__(self) -> int:
        return len(self.list)

    # from the learner
    def on_credits(self, msg: wire.Credits) -> bool:
        """A grant for one of our streams; True if it came from a new learner."""
        s = self.by_id.get(msg.actor)
        return False if s is None else s.credits.on_credits(msg)

    def learner_gone(self) -> None:
        for s in self.list:
            s.credits.learner_gone()

    @property
    def has_grant(self) -> bool:
        return any(s.credits.has_grant for s in self.list)

    def start_granted(self) -> list[tuple[int, int]]:
        """Streams with a first grant start from the learner's counts: [(index, first seq)] of those started now."""
        out = []
        for i, s in enumerate(self.list):
            if not s.started and s.credits.has_grant:
                s.started = True
                out.append((i, s.credits.start()))
        return out

    def resync(self) -> list[tuple[int, int, int, int]]:
        """After a change of learner: [(index, lost steps, steps the learner holds, its last seq)] resynced now."""
        out = []
        for i, s in enumerate(self.list):
            if s.started:
                lost = s.credits.resync()
                if lost is not None:
                    out.append((i, lost, s.credits.sent_steps, s.credits.grant.received_seq))
        return out

    # weights: one policy for all streams
    @property
    def version(self) -> int:
        return self.list[0].credits.version

    def accepts_weights(self, version: int) -> bool:
        return any(s.credits.accepts_weights(version) for s in self.list)

    def adopt_weights(self, version: int) -> None:
        for s in self.list:
            s.credits.adopt_weights(version)

    # stepping and sending
    def plan(self) -> Plan:
        step, lacks = [], False
        for i, s in enumerate(self.list):
            if not s.started:
                continue
            if s.credits.may_step(len(s.rows)):
                step.append(i)
            elif not s.credits.out_of_credit(len(s.rows)) and not s.credits.holds_required_weights:
                lacks = True
        return Plan(step, lacks)

    def to_send(self, batch: int) -> list[int]:
        """Indices of the streams whose rows go out now: a full batch, or the last steps of a grant."""
        return [i for i, s in enumerate(self.list) if s.started and s.credits.should_send(len(s.rows), batch)]

    def with_rows(self) -> list[int]:
        return [i for i, s in enumerate(self.list) if s.rows]

    def credit_grew(self, sent: list[int]) -> bool:
        """Has any stream been granted beyond ``sent`` (its sent steps when the wait began)?"""
        return any(s.credits.granted > n for s, n in zip(self.list, sent))

    @property
    def sent_steps(self) -> int:
        return sum(s.credits.sent_steps for s in self.list)
