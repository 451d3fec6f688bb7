"""An actor's credit state: what it may step and send, and when it must wait. Pure, no bus, no threads.

The learner grants a cumulative number of env steps per actor (`messages.Credits`); the actor never steps
beyond it, so a slow or dead learner makes actors pause instead of filling Zenoh's queues.

- Grants only grow while one learner lives, but for one case: when this actor's liveliness token went
  (a crash, or a starved process missing Zenoh's lease), the learner voided its grant and skipped every
  seq it could have sent under it. Its next grant then names a ``received_seq`` beyond any seq this actor
  sent, which no grant can otherwise do: the actor adopts that grant whatever its size and resyncs to the
  learner's counts (what the void refused is lost), instead of spending an old grant the learner no longer
  honours (every batch refused, and both sides waiting for the other).
- When the learner goes (its liveliness token vanishes) the
  grant is void: a restarted (resumed) learner knows less than the old one did, so the actor waits
  for its first grant and adopts its counts (`resync`) and continues at its `received_seq + 1`;
  what that learner never got is lost (never sent twice), not a seq gap (the learner refuses a gap
  its grant could not cover).
- A replacement that comes up while a hung learner's token still stands is never seen to go (Zenoh
  merges the tokens of one key), so its first grant also counts as the old one going: a learner's
  credit seqs only grow, and a new learner's start again from 0.
- A grant may name the weights it is for (`min_version`, PPO): the actor spends it only while it
  holds weights of at least that version *from this learner*, so every rollout is collected by the
  epoch's policy. A new learner's versions restart from its checkpoint, so after a change of learner
  any version is taken once (`any_version`).
- A restarted actor with the same id starts from the learner's counts: its first seq is the grant's
  `received_seq + 1` and its sent steps the grant's `received_steps`.
"""
from __future__ import annotations

from services.protocol import messages

NO_GRANT = -1


class CreditState:
    def __init__(self) -> None:
        self.grant: messages.Credits | None = None  # the latest grant of the current learner (None: none yet, or void)
        self.last_credit_seq: int | None = None  # seq of the latest grant message: a new learner starts again from 0
        self.resync_pending = False  # the learner changed: adopt the next one's count of our steps
        self.sent_steps = 0          # env steps sent (or taken from the learner's count at a resync)
        self.last_seq: int | None = None  # the last transition seq sent, or the learner's at a (re)start
        self.version = -1            # weights version the policy holds (-1: uniform warm-up policy)
        self.any_version = False     # a new learner: its next weights are taken whatever their version

    @property
    def granted(self) -> int:
        """Cumulative env steps the learner allows (NO_GRANT: none yet, or void)."""
        return NO_GRANT if self.grant is None else self.grant.granted

    @property
    def min_version(self) -> int:
        """Weights the grant must be spent with (-1: any policy)."""
        return -1 if self.grant is None else self.grant.min_version

    @property
    def has_grant(self) -> bool:
        return self.grant is not None

    # from the learner
    def on_credits(self, msg: messages.Credits) -> bool:
        """Take a grant; True if it comes from a new learner (its credit seq went back)."""
        new_learner = self.last_credit_seq is not None and msg.header.seq < self.last_credit_seq
        if new_learner:
            self.learner_gone()
        self.last_credit_seq = msg.header.seq
        if self.voids_ours(msg):
            self.grant, self.resync_pending = msg, True  # before the first batch, `start` takes its counts
        elif msg.granted >= self.granted:  # grants only grow: a smaller one is late (reordered)
            self.grant = msg
        return new_learner

    def voids_ours(self, msg: messages.Credits) -> bool:
        """Does the learner count seqs past every one we sent (or past the grant we hold, before we start)?
        Only a learner that voided our grant does (`CreditLedger` skips the seqs it could have covered)."""
        if self.last_seq is not None:
            return msg.received_seq > self.last_seq
        return self.grant is not None and msg.received_seq > self.grant.received_seq

    def learner_gone(self) -> None:
        """The learner went: its grant is void, and its successor's weight versions start afresh."""
        self.grant, self.last_credit_seq = None, None
        self.resync_pending = True
        self.any_version = True

    def start(self) -> int:
        """At the first grant: continue the learner's counts. Returns the first transition seq to send."""
        self.sent_steps, self.last_seq = self.grant.received_steps, self.grant.received_seq
        self.resync_pending = False
        return self.last_seq + 1

    def resync(self) -> int | None:
        """After a change of learner (once the new one granted) or a void of our grant: adopt its counts.

        Returns the steps sent that it never got (lost), or None when there is nothing to do; the caller's
        next batch then has seq ``received_seq + 1``.
        """
        if not (self.resync_pending and self.has_grant):
            return None
        self.resync_pending = False
        lost = self.sent_steps - self.grant.received_steps
        self.sent_steps, self.last_seq = self.grant.received_steps, self.grant.received_seq
        return lost

    # weights
    def accepts_weights(self, version: int) -> bool:
        """Are weights ``version`` newer than the policy's (or from a new learner)?"""
        return version > self.version or self.any_version

    def adopt_weights(self, version: int) -> None:
        self.version = version
        self.any_version = False

    @property
    def holds_required_weights(self) -> bool:
        """May the grant be spent now? Only with weights of at least `min_version` from this learner."""
        return self.min_version < 0 or (self.version >= self.min_version and not self.any_version)

    # stepping and sending
    def may_step(self, buffered: int) -> bool:
        """One more env step fits in the grant (``buffered``: steps taken but not sent yet)."""
        return self.sent_steps + buffered < self.granted and self.holds_required_weights

    def out_of_credit(self, buffered: int) -> bool:
        return self.sent_steps + buffered >= self.granted

    def should_send(self, buffered: int, batch: int) -> bool:
        """Send the buffered steps: a full batch, or the last steps of the grant."""
        return buffered > 0 and self.has_grant and (buffered >= batch or self.sent_steps + buffered >= self.granted)

    @property
    def answered(self) -> bool:
        """Has the learner answered every batch we sent (its latest grant counts seqs up to our last one)?
        True with nothing sent; False while it holds no grant of ours (void, or gone)."""
        if self.last_seq is None or self.grant is None:
            return self.last_seq is None
        return self.grant.received_seq >= self.last_seq

    @property
    def delivered_steps(self) -> int:
        """Our steps the learner counts as received (its latest grant's count; 0 without one)."""
        return 0 if self.grant is None else self.grant.received_steps

    def sent(self, n: int, seq: int) -> None:
        """Batch ``seq`` of ``n`` steps goes out: counted before it is put, or a grant answering it at once would
        count a seq we had not sent yet and read as a void."""
        self.sent_steps += n
        self.last_seq = seq
