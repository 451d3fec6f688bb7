"""The learner's credit ledger: what each actor may send, what it sent, and whether a batch is taken.

Pure state, no bus: the learner process feeds it wire messages and liveliness changes and publishes
the `messages.Credits` it returns. The rules:

- global env steps are counted from what was *received* (`env_steps`), so they are exact; the budget and the pace
  limit bound `committed` (received by every id ever seen, retired ones included, plus what is outstanding), so an
  id that leaves for good keeps its steps in the sum;
- grants are cumulative per actor and never let all actors together exceed the limit
  (`CreditPolicy.limit`, at most the step budget), so the global step count ends exactly there;
- a batch beyond its actor's grant is refused and counted (`over_credit`); a repeated seq is a
  duplicate (dropped), a skipped one a gap (counted, the batch kept) - but only a gap the sender
  could have reached under its grant: every lost batch held at least one step, so a seq more than
  (granted - received - n) ahead is impossible for an honest sender, refused and counted
  (`implausible_seq`); a refused batch never moves the expected seq, so no message can make the
  ledger drop an actor's genuine batches as duplicates;
- credit goes only to actors that deliver (the lease): a new id gets at most `first_grant` steps;
  more only once it delivered all it holds or had a batch accepted within `lease_s`. A grant sat
  on for `lease_s` without an accepted batch lapses (void, re-granted to the others), and a lapsed
  id gets nothing more until a batch of it is accepted (a late one within its old grant still is,
  while the budget has room; a late batch that does not fit voids the lapsed grant, and a lapse with no late batch
  within another lease is voided too, so a sender whose batch was lost or refused resyncs instead of both sides
  waiting for good) or its token goes and comes back. A
  liveliness token that never delivers (a ghost) so costs at most one `first_grant`, for at most
  `lease_s`; and while the step `budget` has room, the unspent first grants of ids that have not
  delivered yet do not count against the pace limit, so ghosts do not slow the actors that deliver; once every
  step of the budget is granted and an actor that delivers waits for credit, the first grants of ids that never
  delivered lapse after `PROBATION_S` instead of
  `lease_s` (they were all that held the run's last steps back; a late batch within one is still taken
  while the budget has room);
- free steps are split evenly; the remainder of a split goes round robin (the next split starts after
  the ids that got it), never by sort order, so no id is always the one left out;
- a dead actor's unused grant is void (granted = received) and so is re-granted to the living; the seqs it
  could have sent under that grant are skipped, so that its batches still in flight are refused (`voided`)
  instead of being taken under a later grant, and its next grant (whose ``received_seq`` lies beyond every
  seq it sent) tells it to drop its old grant and continue at the learner's counts: a token that went and
  came back (a starved actor) is so never left holding a grant the learner no longer honours; back, an id that
  delivered before takes its share of the pace limit, never a first grant out of the budget (a token cycled every
  0.8 s took one per cycle); an id without a token (gone, or never declared) and unheard of for ``lease_s`` is
  retired from the books (only its received steps, next seq and counts are kept, for a comeback), and only ids
  with a token or a batch accepted within the lease get credit messages, so the work of every loop and the credit
  messages scale with the live ids;
- only ids that delivered count for the pace window: new tokens widen nothing until they deliver;
- a restarted actor with the same id continues the seqs and step count the ledger holds for it
  (its grants carry `received_seq` and `received_steps`).
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Callable

from spf_core.config import RunConfig
from spf_core.families import family
from services.protocol import messages


class Admission(Enum):
    """What the ledger did with a transition batch."""

    ACCEPTED = "accepted"
    WRONG_SENDER = "wrong_sender"  # the header's sender is not the actor of the key it came on
    DUPLICATE = "duplicate"        # a seq already received from this actor
    OVER_CREDIT = "over_credit"    # more steps than the actor's grant allows
    IMPLAUSIBLE_SEQ = "implausible_seq"  # a seq the sender could not have reached under its grant
    VOIDED = "voided"              # sent under a grant voided when its actor's token went


@dataclass
class ActorBook:
    """What the learner knows of one actor id."""

    received: int = 0
    granted: int = 0
    next_seq: int = 0
    gaps: int = 0
    duplicates: int = 0
    alive: bool = False
    rejected: int = 0            # batches refused (over credit, implausible seq)
    granted_at: float | None = None  # when its current outstanding grant was last raised
    accepted_at: float | None = None  # when a batch of it was last accepted
    lapsed_grant: int | None = None  # the grant that lapsed (None: not lapsed)
    gone_at: float | None = None  # when its liveliness token went (None: up, or never seen)
    voided_from: int | None = None  # the first seq skipped when its grant was last voided
    lapsed_at: float | None = None  # when its grant lapsed
    seen_at: float = 0.0  # when the ledger last heard of it (a batch, a token change)

    @property
    def is_new(self) -> bool:
        """Gets a first grant out of the budget: holds no grant and never delivered. An id that delivered before
        (a token back after a blink, a restarted process) takes from the pace like the others, or an id cycling its
        token would take a first grant per cycle."""
        return self.granted_at is None and not self.delivered

    @property
    def delivered(self) -> bool:
        """A batch of it was accepted once (a comeback from retirement counts: ``accepted_at`` = -inf)."""
        return self.accepted_at is not None

    @property
    def outstanding(self) -> int:
        return self.granted - self.received

    @property
    def holds_grant(self) -> bool:
        """Granted steps it has not sent yet, under a grant that has not lapsed."""
        return self.outstanding > 0 and self.lapsed_grant is None and self.granted_at is not None

    @property
    def held_grant(self) -> int:
        """The grant the actor may still be spending: its lapsed one while lapsed (a late batch within it is taken)."""
        return self.granted if self.lapsed_grant is None else self.lapsed_grant

    def lapse(self, now: float) -> None:
        """Void the unspent grant (kept in ``lapsed_grant``, so a late batch within it can still be taken)."""
        self.lapsed_grant, self.granted, self.lapsed_at = self.granted, self.received, now

    def void(self) -> None:
        """Its token went: void the grant it holds and skip every seq it could have sent under it (each batch
        holds at least one step), so no batch of the old grant is taken later, and its next grant tells it so.
        Back, it counts as a new id (a first grant): it may be a restarted process."""
        self.voided_from, self.next_seq = self.next_seq, self.next_seq + self.held_grant - self.received + 1
        self.granted, self.lapsed_grant, self.granted_at, self.lapsed_at = self.received, None, None, None

    def may_get_credit(self, now: float, lease_s: float) -> bool:
        """The lease: live, not lapsed, and new, or it delivered all it holds, or a batch within ``lease_s``."""
        if not self.alive or self.lapsed_grant is not None:
            return False
        if self.granted_at is None or self.outstanding == 0:
            return True
        return self.accepted_at is not None and now - self.accepted_at <= lease_s


class ActorBooks(dict[str, ActorBook]):
    """The books of every id ever seen: the live ones in full (this dict), the retired ones (``retired``: id ->
    (received, next_seq, gaps, duplicates)) by only what a comeback needs, so that the work of every loop and
    the credit messages scale with the live streams, not with every id ever seen."""

    def __init__(self) -> None:
        super().__init__()
        self.retired: dict[str, tuple[int, int, int, int]] = {}

    def book(self, actor: str) -> ActorBook:
        """The actor's book; a retired id comes back with its received steps, next seq and counts."""
        if actor not in self:
            received, next_seq, gaps, duplicates = self.retired.pop(actor, (0, 0, 0, 0))
            self[actor] = ActorBook(received=received, granted=received, next_seq=next_seq, gaps=gaps,
                                    duplicates=duplicates, accepted_at=float("-inf") if received else None)
        return self[actor]

    def retire_idle(self, now: float, lease_s: float) -> list[str]:
        """Retire the ids without a token and unheard of for ``lease_s`` (whether their token went or never came),
        holding nothing outstanding; returns them."""
        idle = [a for a, b in self.items() if not b.alive and b.outstanding == 0 and now - b.seen_at > lease_s]
        for actor in idle:
            b = self.pop(actor)
            self.retired[actor] = (b.received, b.next_seq, b.gaps, b.duplicates)
        return idle

    def reclaim_probation(self, now: float) -> list[str]:
        """With an actor that delivers waiting for credit, lapse the first grants that ids which never delivered
        have held for ``PROBATION_S`` (at the budget's end they hold the run's last steps); returns those ids."""
        if not any(b.alive and b.accepted_at is not None and b.outstanding == 0 for b in self.values()):
            return []
        lapsed = [a for a, b in self.items()
                  if b.accepted_at is None and b.holds_grant and now - b.granted_at > PROBATION_S]
        for actor in lapsed:
            self[actor].lapse(now)
        return lapsed

    def positions(self) -> dict[str, tuple[int, int]]:
        """(steps received, next seq) of every id ever seen, retired ones included (what a checkpoint keeps)."""
        out = {a: (r, n) for a, (r, n, _, _) in self.retired.items()}
        out.update({a: (b.received, b.next_seq) for a, b in self.items()})
        return out

    @property
    def outstanding(self) -> int:
        """Steps granted to the ids in the books and not received yet."""
        return sum(b.outstanding for b in self.values())

    @property
    def gaps(self) -> int:
        return sum(b.gaps for b in self.values()) + sum(r[2] for r in self.retired.values())

    @property
    def duplicates(self) -> int:
        return sum(b.duplicates for b in self.values()) + sum(r[3] for r in self.retired.values())


PROBATION_S = 2.0  # at the budget's end: how long an id that never delivered may hold its first grant


@dataclass(frozen=True)
class CreditPolicy:
    """How far ahead the actors may run: the numbers `limit` needs, taken from the run config."""

    total_steps: int
    warmup: int
    on_policy: bool  # spf_core.families: credit per rollout epoch, or paced by the RL updates done
    utd: float
    credit_window: int
    free_running: bool
    rollout_steps: int

    @classmethod
    def for_run(cls, rc: RunConfig, credit_window: int, free_running: bool) -> "CreditPolicy":
        train = rc.train
        return cls(total_steps=train.total_steps, warmup=min(train.warmup_steps, train.total_steps),
                   on_policy=family(rc.algo).on_policy, utd=rc.utd, credit_window=credit_window,
                   free_running=free_running, rollout_steps=rc.ppo.rollout_steps)

    def limit(self, *, pretrained: bool, env_steps: int, rl_updates: int, epoch_start: int, alive: int) -> int:
        """The most global env steps the actors may have taken by now.

        Before pre-training: the warm-up. On-policy (PPO): the current rollout. Off-policy: the steps the updates so far
        stand for at the update-to-data ratio, plus `credit_window` per live actor (free-running: that
        window ahead of what was received). The step budget is not this limit's to keep: the ledger's
        `CreditLedger.budget` is its one owner.
        """
        if not pretrained:
            return self.warmup
        if self.on_policy:
            return epoch_start + self.rollout_steps
        window = self.credit_window * max(1, alive)
        if self.free_running:
            return env_steps + window
        return self.warmup + int(rl_updates / self.utd) + window


def _split(n: int, parts: int) -> list[int]:
    """``n`` in ``parts`` near-equal shares, the first ones one larger."""
    if parts <= 0:
        return []
    share, extra = divmod(n, parts)
    return [share + (1 if i < extra else 0) for i in range(parts)]


class CreditLedger:
    """Per-actor books (`ActorBooks`), the global received-step count, and the grant decisions.

    ``budget``: the run's step budget, which all grants together never exceed; ``first_grant``: the most a
    new id is granted before it delivered; ``lease_s``: how long a grant may sit without an accepted batch
    before it lapses. Times are the caller's clock (``now``).
    """

    def __init__(self, budget: int, first_grant: int = 64, lease_s: float = 10.0) -> None:
        if budget < 0 or first_grant < 1 or lease_s <= 0:
            raise ValueError(f"budget must be >= 0, first_grant >= 1 and lease_s > 0, got {budget}, {first_grant}, "
                             f"{lease_s}")
        self.first_grant, self.lease_s, self.budget = first_grant, lease_s, budget
        self.actors = ActorBooks()
        self.env_steps = 0
        # Refused: batches (and the env steps they held) beyond their actor's grant, or sent under a grant voided
        # when their actor's token went; batches naming another sender or an unreachable seq. Grants lapsed.
        self.over_credit = self.over_credit_steps = self.voided = self.voided_steps = 0
        self.wrong_sender = self.implausible_seq = self.lapsed = 0
        self.turn = 0  # who gets the first (larger) share of a split next: a rotation, so no id is always last

    def retire_idle(self, now: float) -> list[str]:
        return self.actors.retire_idle(now, self.lease_s)  # see ActorBooks

    @property
    def committed(self) -> int:
        """Global env steps received or granted: what the budget and the pace limit bound. Received steps of
        every id ever seen count, retired ones included (a leaving id's steps stay in the budget's sum)."""
        return self.env_steps + self.actors.outstanding

    def admit(self, actor: str, msg: messages.TransitionBatch, now: float = 0.0) -> Admission:
        """Check a batch that arrived on ``actor``'s key; on ACCEPTED its steps are counted (and only then does
        the actor's expected seq move)."""
        if msg.header.sender != actor:
            self.wrong_sender += 1
            return Admission.WRONG_SENDER
        b = self.actors.book(actor)
        b.seen_at = now
        seq = msg.header.seq
        if seq < b.next_seq:
            return self.behind(b, msg)
        gap = seq - b.next_seq
        granted = b.held_grant
        if gap + msg.n > granted - b.received:
            if msg.n > granted - b.received:
                return self.refuse_over_credit(b, msg.n)
            b.rejected += 1
            self.implausible_seq += 1
            return Admission.IMPLAUSIBLE_SEQ
        if b.lapsed_grant is not None:  # a late batch within the lapsed grant: reinstated if the budget has room
            # The budget, not the pace limit: the lapsed grant went to the others, so the pace window is full when
            # a starved actor's late batch comes, and refusing it left that actor waiting for credit forever.
            if self.budget - self.committed < b.lapsed_grant - b.granted:
                # Void the lapsed grant too: the sender counts this batch as sent and would wait for credit
                # beyond it forever; its next grant skips the seqs and so tells it to resync.
                b.void()
                return self.refuse_over_credit(b, msg.n)
            b.granted, b.lapsed_grant = b.lapsed_grant, None
        b.gaps += gap
        b.next_seq = seq + 1
        b.received += msg.n
        b.accepted_at = now
        self.env_steps += msg.n
        return Admission.ACCEPTED

    def refuse_over_credit(self, b: ActorBook, n: int) -> Admission:
        b.rejected += 1
        self.over_credit, self.over_credit_steps = self.over_credit + 1, self.over_credit_steps + n
        return Admission.OVER_CREDIT

    def behind(self, b: ActorBook, msg: messages.TransitionBatch) -> Admission:
        """A seq below the expected one: sent under a voided grant (the void skipped it), or a duplicate."""
        if b.voided_from is not None and msg.header.seq >= b.voided_from:
            self.voided += 1
            self.voided_steps += msg.n
            return Admission.VOIDED
        b.duplicates += 1
        return Admission.DUPLICATE

    def set_alive(self, actor: str, alive: bool, now: float = 0.0) -> None:
        """An actor's liveliness token appeared or went; a gone actor's unused grant is void (`ActorBook.void`)."""
        b = self.actors.book(actor)
        b.alive, b.seen_at = alive, now
        b.gone_at = None if alive else now
        if not alive:
            b.void()

    def restart_leases(self, now: float) -> None:
        """Every outstanding grant's lease runs from ``now`` (PPO: new epoch weights were just published,
        and actors may not spend their grant before those arrive)."""
        for b in self.actors.values():
            if b.granted_at is not None and b.lapsed_grant is None:
                b.granted_at = now

    def expire_leases(self, now: float) -> list[str]:
        """Void the grants sat on for ``lease_s`` without an accepted batch; returns those actors."""
        lapsed = []
        for actor, b in self.actors.items():
            if b.holds_grant:
                since = max(b.granted_at, b.accepted_at if b.accepted_at is not None else b.granted_at)
                if now - since > self.lease_s:
                    b.lapse(now)
                    self.lapsed += 1
                    lapsed.append(actor)
            elif b.lapsed_at is not None and b.delivered and now - b.lapsed_at > self.lease_s:
                # No late batch came within another lease: what it sent under the grant is lost (a router lost
                # it, or a refusal). Void it so the id's next grant tells the sender to resync, and let it earn
                # credit again; else both sides wait for the other for good.
                b.void()
        return lapsed

    def reclaim_probation(self, now: float) -> list[str]:
        """At the budget's end (all of it granted): `ActorBooks.reclaim_probation`; returns the ids lapsed."""
        lapsed = self.actors.reclaim_probation(now) if self.committed >= self.budget else []
        self.lapsed += len(lapsed)
        return lapsed

    def grant(self, limit: int, now: float = 0.0) -> bool:
        """Share what is left below ``limit`` among the actors the lease allows (the remainder goes round
        robin; a new id at most ``first_grant``). Lapses expired leases first.

        Returns True if any grant changed.
        """
        self.expire_leases(now)
        self.reclaim_probation(now)
        self.retire_idle(now)
        eligible = sorted(a for a, b in self.actors.items() if b.may_get_credit(now, self.lease_s))
        if not eligible:
            return False
        # First grants come out of the budget, not out of the others' pace; many new ids split what is left.
        new = [a for a in eligible if self.actors[a].is_new]
        left = self.budget - self.committed
        changed = False
        for actor, n in zip(new, _split(max(left, 0), len(new))):
            if min(n, self.first_grant) > 0:
                self._raise(actor, min(n, self.first_grant), now)
                changed = True
        eligible = [a for a in eligible if a not in new]
        free = self.room(limit) - self.committed
        if free <= 0 or not eligible:
            return changed
        # A split's remainder goes to the first ids: the next split starts after them (round robin), so that no id
        # (a late-sorting one beside many others) is always the one left without the leftover steps.
        start = self.turn % len(eligible)
        eligible = eligible[start:] + eligible[:start]
        self.turn = start + free % len(eligible)
        for actor, n in zip(eligible, _split(free, len(eligible))):
            if n > 0:
                self._raise(actor, n, now)
        return True

    def room(self, limit: int) -> int:
        """What all grants together may reach: ``limit``, plus (within the budget) the unspent first grants
        of ids that never delivered, so that ghosts holding them do not hold back the others."""
        probation = sum(b.outstanding for b in self.actors.values() if b.accepted_at is None)
        return min(limit + probation, self.budget)

    def _raise(self, actor: str, n: int, now: float) -> None:
        b = self.actors[actor]
        if b.outstanding == 0:
            b.granted_at = now  # the lease runs from the grant it has not started spending
        b.granted += n

    def credits(self, stamp: Callable[[str], messages.Header], min_version: int = -1,
                now: float = 0.0) -> list[messages.Credits]:
        """The grant message of every id with a token up or a batch accepted within ``lease_s``; ``stamp(actor)``
        gives the header of its credits key."""
        return [messages.Credits(stamp(actor), actor=actor, granted=b.granted, received_seq=b.next_seq - 1,
                             received_steps=b.received, min_version=min_version)
                for actor, b in self.actors.items()
                if b.alive or (b.accepted_at is not None and now - b.accepted_at <= self.lease_s)]

    @property
    def outstanding(self) -> int:
        """Steps granted but not yet received, all actors together."""
        return self.actors.outstanding

    @property
    def alive(self) -> int:
        return sum(b.alive for b in self.actors.values())

    def delivering(self, now: float = 0.0) -> int:
        """Live actors that delivered and that the lease allows credit: what the pace window counts (a burst of new
        tokens widens nothing: the actors already delivering would take it)."""
        return sum(b.accepted_at is not None and b.may_get_credit(now, self.lease_s) for b in self.actors.values())

    @property
    def gaps(self) -> int:
        return self.actors.gaps

    @property
    def duplicates(self) -> int:
        return self.actors.duplicates

    def restore(self, env_steps: int, actors: dict[str, tuple[int, int]]) -> None:
        """After a restart from a checkpoint: per actor (received, next_seq). Grants not received are void."""
        self.env_steps = env_steps
        for actor, (received, next_seq) in actors.items():
            self.actors[actor] = ActorBook(received=received, granted=received, next_seq=next_seq, granted_at=0.0,
                                           accepted_at=0.0)  # it delivered before: not on probation
