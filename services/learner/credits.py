"""The learner's credit ledger: what each actor may send, what it sent, and whether a batch is taken.

Pure state, no bus: the learner process feeds it wire messages and liveliness changes and publishes
the `wire.Credits` it returns. The rules:

- global env steps are counted from what was *received* (`env_steps`), so they are exact;
- grants are cumulative per actor and never let all actors together exceed the limit
  (`CreditPolicy.limit`, at most the step budget), so the global step count ends exactly there;
- a batch beyond its actor's grant is refused and counted (`over_credit`); a repeated seq is a
  duplicate (dropped), a skipped one a gap (counted, the batch kept);
- a dead actor's unused grant is void (granted = received) and so is re-granted to the living;
- a restarted actor with the same id continues the seqs and step count the ledger holds for it
  (its grants carry `received_seq` and `received_steps`).
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Callable

from services.protocol import wire


class Admission(Enum):
    """What the ledger did with a transition batch."""

    ACCEPTED = "accepted"
    WRONG_SENDER = "wrong_sender"  # the header's sender is not the actor of the key it came on
    DUPLICATE = "duplicate"        # a seq already received from this actor
    OVER_CREDIT = "over_credit"    # more steps than the actor's grant allows


@dataclass
class ActorBook:
    """What the learner knows of one actor id."""

    received: int = 0
    granted: int = 0
    next_seq: int = 0
    gaps: int = 0
    duplicates: int = 0
    alive: bool = False


@dataclass(frozen=True)
class CreditPolicy:
    """How far ahead the actors may run: the numbers `limit` needs, taken from the run config."""

    total_steps: int
    warmup: int
    algo: str
    utd: float
    credit_window: int
    free_running: bool
    rollout_steps: int

    def limit(self, *, pretrained: bool, env_steps: int, rl_updates: int, epoch_start: int, alive: int) -> int:
        """The most global env steps the actors may have taken by now.

        Before pre-training: the warm-up. PPO: the current rollout. SAC: the steps the updates so far
        stand for at the update-to-data ratio, plus `credit_window` per live actor (free-running: that
        window ahead of what was received). Never beyond the step budget.
        """
        if not pretrained:
            return self.warmup
        if self.algo == "ppo":
            return min(epoch_start + self.rollout_steps, self.total_steps)
        window = self.credit_window * max(1, alive)
        if self.free_running:
            return min(env_steps + window, self.total_steps)
        return min(self.warmup + int(rl_updates / self.utd) + window, self.total_steps)


class CreditLedger:
    """Per-actor books, the global received-step count, and the grant decisions."""

    def __init__(self) -> None:
        self.actors: dict[str, ActorBook] = {}
        self.env_steps = 0
        self.over_credit = 0        # batches refused beyond their actor's grant ...
        self.over_credit_steps = 0  # ... and the env steps they held
        self.wrong_sender = 0

    def book(self, actor: str) -> ActorBook:
        if actor not in self.actors:
            self.actors[actor] = ActorBook()
        return self.actors[actor]

    def admit(self, actor: str, msg: wire.TransitionBatch) -> Admission:
        """Check a batch that arrived on ``actor``'s key; on ACCEPTED its steps are counted."""
        if msg.header.sender != actor:
            self.wrong_sender += 1
            return Admission.WRONG_SENDER
        b = self.book(actor)
        seq = msg.header.seq
        if seq < b.next_seq:
            b.duplicates += 1
            return Admission.DUPLICATE
        b.gaps += seq - b.next_seq
        b.next_seq = seq + 1
        if b.received + msg.n > b.granted:
            self.over_credit += 1
            self.over_credit_steps += msg.n
            return Admission.OVER_CREDIT
        b.received += msg.n
        self.env_steps += msg.n
        return Admission.ACCEPTED

    def set_alive(self, actor: str, alive: bool) -> None:
        """An actor's liveliness token appeared or went; a gone actor's unused grant is void."""
        b = self.book(actor)
        b.alive = alive
        if not alive:
            b.granted = b.received

    def grant(self, limit: int) -> bool:
        """Share what is left below ``limit`` among the live actors (the first ones get the remainder).

        Returns True if any grant changed.
        """
        alive = sorted(a for a, b in self.actors.items() if b.alive)
        if not alive:
            return False
        free = limit - sum(b.granted for b in self.actors.values())
        if free <= 0:
            return False
        share, extra = divmod(free, len(alive))
        for i, actor in enumerate(alive):
            self.actors[actor].granted += share + (1 if i < extra else 0)
        return True

    def credits(self, stamp: Callable[[str], wire.Header], min_version: int = -1) -> list[wire.Credits]:
        """The grant message of every known actor; ``stamp(actor)`` gives the header of its credits key."""
        return [wire.Credits(stamp(actor), actor=actor, granted=b.granted, received_seq=b.next_seq - 1,
                             received_steps=b.received, min_version=min_version)
                for actor, b in self.actors.items()]

    @property
    def outstanding(self) -> int:
        """Steps granted but not yet received, all actors together."""
        return sum(b.granted - b.received for b in self.actors.values())

    @property
    def alive(self) -> int:
        return sum(b.alive for b in self.actors.values())

    @property
    def gaps(self) -> int:
        return sum(b.gaps for b in self.actors.values())

    @property
    def duplicates(self) -> int:
        return sum(b.duplicates for b in self.actors.values())

    def restore(self, env_steps: int, actors: dict[str, tuple[int, int]]) -> None:
        """After a restart from a checkpoint: per actor (received, next_seq). Grants not received are void."""
        self.env_steps = env_steps
        for actor, (received, next_seq) in actors.items():
            self.actors[actor] = ActorBook(received=received, granted=received, next_seq=next_seq)
