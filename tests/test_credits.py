"""The credit decisions as specifications, driven in-process in milliseconds (no bus, no env).

The learner's ledger (`services.learner.credits`) and the actor's credit state
(`services.actor.credits`) take and return wire messages (`services.protocol.messages`); here several
actors, deaths, restarts, duplicates, gaps, PPO versions and a replaced learner are played against them
directly. The subprocess tests (test_faults, test_netns, test_up_e2e) check the same rules end to end.
"""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from services.actor.credits import NO_GRANT, CreditState
from services.learner.credits import PROBATION_S, Admission, CreditLedger, CreditPolicy
from services.protocol import codec, messages
from spf_core.config import make_config

RUN = "credits"
BUDGET = 1_000_000  # the run's step budget, well beyond the limits these tests grant up to


def batch(actor: str, seq: int, n: int, sender: str | None = None) -> messages.TransitionBatch:
    return messages.TransitionBatch(
        messages.Header(RUN, sender or actor, seq, 0.0), policy_version=-1, first_step=0,
        obs=np.zeros((n, 2), np.float32), act=np.zeros((n, 1), np.float32), rew=np.zeros(n, np.float32),
        next_obs=np.zeros((n, 2), np.float32), terminated=np.zeros(n, bool), truncated=np.zeros(n, bool),
        episode=np.zeros(n, np.int64))


def sac_policy(total: int = 1000, warmup: int = 100, window: int = 50, free_running: bool = False) -> CreditPolicy:
    return CreditPolicy(total_steps=total, warmup=warmup, on_policy=False, utd=1.0, credit_window=window,
                        free_running=free_running, rollout_steps=200)


class Stamps:
    """Credit headers as the learner's Outbox issues them: one seq counter per actor key."""

    def __init__(self, start: int = 0):
        self.seqs: dict[str, itertools.count] = {}
        self.start = start

    def __call__(self, actor: str) -> messages.Header:
        seq = self.seqs.setdefault(actor, itertools.count(self.start))
        return messages.Header(RUN, "learner", next(seq), 0.0)


def grants_of(ledger: CreditLedger, min_version: int = -1, stamps: Stamps | None = None) -> dict[str, messages.Credits]:
    return {c.actor: c for c in ledger.credits(stamps or Stamps(), min_version)}


# ---- the learner's ledger -------------------------------------------------------------------------------------
def test_global_step_budget_is_exact_with_three_actors_sending_all_they_may():
    policy = sac_policy(total=1003, warmup=100, window=37)
    ledger = CreditLedger(policy.total_steps)  # the budget's one owner
    for actor in ("a", "b", "c"):
        ledger.set_alive(actor, True)
    seqs = dict.fromkeys("abc", 0)
    rl_updates = 0
    for _ in range(200):
        pretrained = ledger.env_steps >= policy.warmup
        limit = policy.limit(pretrained=pretrained, env_steps=ledger.env_steps, rl_updates=rl_updates,
                             epoch_start=0, alive=ledger.alive)
        ledger.grant(limit)
        assert ledger.committed <= policy.total_steps
        for actor, credit in grants_of(ledger).items():  # each actor sends everything it may, in batches of 7
            room = credit.granted - ledger.actors[actor].received
            while room > 0:
                n = min(7, room)
                assert ledger.admit(actor, batch(actor, seqs[actor], n)) is Admission.ACCEPTED
                seqs[actor] += 1
                room -= n
        if pretrained:
            rl_updates = ledger.env_steps - policy.warmup  # the learner keeps its 1:1 ratio
    assert ledger.env_steps == 1003
    assert sum(b.received for b in ledger.actors.values()) == 1003
    assert sum(b.granted for b in ledger.actors.values()) == 1003
    assert ledger.over_credit == 0 and ledger.gaps == 0 and ledger.duplicates == 0


def test_grants_share_the_free_steps_among_live_actors_only_and_never_exceed_the_limit():
    ledger = CreditLedger(BUDGET, first_grant=1)
    ledger.set_alive("a", True)
    ledger.set_alive("b", True)
    ledger.actors.book("c")  # known but not alive
    assert ledger.grant(101) is True  # first grants, out of the budget
    ledger.admit("a", batch("a", 0, 1))
    ledger.admit("b", batch("b", 0, 1))
    assert ledger.grant(101) is True
    assert {a: b.granted for a, b in ledger.actors.items()} == {"a": 51, "b": 50, "c": 0}
    assert ledger.grant(101) is False  # nothing free: no change
    assert ledger.grant(90) is False  # a lower limit takes nothing back
    assert ledger.grant(103) is True
    assert {a: b.granted for a, b in ledger.actors.items()} == {"a": 52, "b": 51, "c": 0}
    assert ledger.grant(104) is True  # a single free step is granted too, to the other one this time (in turn)
    assert {a: b.granted for a, b in ledger.actors.items()} == {"a": 52, "b": 52, "c": 0}


def test_no_live_actor_gets_nothing():
    ledger = CreditLedger(BUDGET)
    ledger.actors.book("a")
    assert ledger.grant(100) is False and ledger.actors["a"].granted == 0


def test_a_new_id_gets_its_first_grant_and_no_more_before_it_delivered():
    ledger = CreditLedger(BUDGET, first_grant=16)
    ledger.set_alive("a", True)
    assert ledger.grant(1000) is True and ledger.actors["a"].granted == 16
    assert ledger.grant(1000) is False and ledger.actors["a"].granted == 16  # the lease: deliver first
    ledger.admit("a", batch("a", 0, 16))
    assert ledger.grant(1000) is True and ledger.actors["a"].granted == 1000


def test_new_ids_split_only_what_is_left_of_the_budget():
    ledger = CreditLedger(100, first_grant=64)
    ledger.set_alive("a", True)
    ledger.grant(90)
    ledger.admit("a", batch("a", 0, 64))
    ledger.grant(90)
    ledger.set_alive("b", True)
    ledger.set_alive("c", True)
    assert ledger.grant(90) is True
    assert {a: b.granted for a, b in ledger.actors.items()} == {"a": 90, "b": 5, "c": 5}  # 10 left, split


def test_batch_beyond_credit_is_refused_counted_and_not_counted_as_steps():
    ledger = CreditLedger(10)  # the budget, all of it granted (a run's end)
    ledger.set_alive("a", True)
    ledger.grant(10)
    assert ledger.admit("a", batch("a", 0, 8)) is Admission.ACCEPTED
    assert ledger.admit("a", batch("a", 1, 3)) is Admission.OVER_CREDIT  # 8 + 3 > 10
    assert ledger.over_credit == 1
    assert ledger.env_steps == 8 and ledger.actors["a"].received == 8
    assert ledger.admit("a", batch("a", 1, 2)) is Admission.ACCEPTED  # exactly up to the grant is fine
    assert ledger.env_steps == 10 and ledger.over_credit == 1
    assert ledger.actors["a"].gaps == 0  # the refused batch did not move the expected seq
    assert ledger.admit("a", batch("a", 3, 1)) is Admission.OVER_CREDIT
    assert ledger.over_credit == 2 and ledger.over_credit_steps == 4 and ledger.env_steps == 10


def test_a_dead_actors_unused_credit_is_regranted_to_the_living():
    ledger = CreditLedger(100)  # the budget, all of it granted (a run's end)
    ledger.set_alive("a", True)
    ledger.set_alive("b", True)
    ledger.grant(100)  # 50 each
    ledger.admit("a", batch("a", 0, 20))
    ledger.admit("b", batch("b", 0, 10))
    ledger.set_alive("a", False)
    assert ledger.actors["a"].granted == 20  # its 30 unused steps are void
    assert ledger.outstanding == 40  # only b's grant is outstanding
    assert ledger.grant(100) is True
    assert ledger.actors["b"].granted == 80 and ledger.actors["a"].granted == 20
    assert sum(b.granted for b in ledger.actors.values()) == 100


def test_a_restarted_actor_with_the_same_id_continues_the_seqs_and_steps():
    ledger = CreditLedger(BUDGET)
    ledger.set_alive("a", True)
    ledger.grant(100)
    for seq in range(3):
        ledger.admit("a", batch("a", seq, 10))
    ledger.set_alive("a", False)
    ledger.set_alive("a", True)  # the same id comes back
    ledger.grant(100)
    credit = grants_of(ledger)["a"]
    # Its 3 batches are seqs 0-2; the void skipped the 34 + 1 seqs its first grant of 64 could have covered, and
    # back it is not a new id (it delivered): it takes its share of the pace limit, not a first grant out of the
    # budget (else an id that cycles its token takes a first grant per cycle).
    assert (credit.received_seq, credit.received_steps, credit.granted) == (37, 30, 100)
    state = CreditState()
    state.on_credits(credit)
    assert state.start() == 38  # its first batch continues the learner's seq count ...
    assert state.sent_steps == 30  # ... and its step count
    assert ledger.admit("a", batch("a", 38, 10)) is Admission.ACCEPTED
    assert ledger.actors["a"].gaps == 0 and ledger.actors["a"].duplicates == 0


def test_duplicates_are_dropped_and_gaps_counted_with_the_batch_kept():
    ledger = CreditLedger(BUDGET)
    ledger.set_alive("a", True)
    ledger.grant(1000)
    assert ledger.admit("a", batch("a", 0, 5)) is Admission.ACCEPTED
    assert ledger.admit("a", batch("a", 0, 5)) is Admission.DUPLICATE
    assert ledger.admit("a", batch("a", 4, 5)) is Admission.ACCEPTED  # seqs 1..3 lost: a gap of 3
    assert ledger.admit("a", batch("a", 2, 5)) is Admission.DUPLICATE  # late, behind the newest: dropped
    book = ledger.actors["a"]
    assert (book.duplicates, book.gaps, book.received, book.next_seq) == (2, 3, 10, 5)
    assert (ledger.duplicates, ledger.gaps, ledger.env_steps) == (2, 3, 10)
    ledger.admit("a", batch("a", 7, 5))  # seqs 5 and 6 lost too: the gaps add up
    assert (book.gaps, book.received, book.next_seq) == (5, 15, 8)


def test_a_batch_whose_sender_is_not_its_keys_actor_is_refused():
    ledger = CreditLedger(BUDGET)
    ledger.set_alive("a", True)
    ledger.grant(100)
    assert ledger.admit("a", batch("a", 0, 5, sender="b")) is Admission.WRONG_SENDER
    assert ledger.wrong_sender == 1 and ledger.env_steps == 0 and "b" not in ledger.actors
    assert ledger.actors["a"].next_seq == 0
    ledger.admit("a", batch("a", 1, 5, sender="c"))
    assert ledger.wrong_sender == 2


def test_credit_messages_carry_the_learner_counts_and_the_weights_version():
    ledger = CreditLedger(40)  # the budget, all of it granted (a run's end)
    ledger.set_alive("a", True)
    ledger.grant(40)
    ledger.admit("a", batch("a", 0, 16))
    (credit,) = ledger.credits(Stamps(), min_version=7)
    assert (credit.actor, credit.granted, credit.received_seq, credit.received_steps, credit.min_version) == \
        ("a", 40, 0, 16, 7)
    assert codec.decode(codec.encode(credit), messages.Credits, RUN).granted == 40
    ledger.set_alive("b", True)
    stamps = Stamps()
    ledger.credits(stamps)
    assert [c.header.seq for c in ledger.credits(stamps)] == [1, 1]  # one seq count per actor's credits key


def test_credit_limit_follows_warmup_then_updates_and_the_ledger_holds_the_budget():
    policy = sac_policy(total=1000, warmup=100, window=50)
    limit = lambda **kw: policy.limit(**{"pretrained": True, "env_steps": 0, "rl_updates": 0,  # noqa: E731
                                         "epoch_start": 0, "alive": 1, **kw})
    assert limit(pretrained=False, env_steps=500) == 100  # warm-up only until pre-training
    assert limit() == 150
    assert limit(alive=3) == 250  # a window per live actor
    assert limit(alive=0) == 150  # at least one window
    assert limit(rl_updates=400) == 550
    assert limit(rl_updates=5000) == 5150  # the budget is the ledger's: it grants no more than 1000
    ledger = CreditLedger(policy.total_steps, first_grant=10)
    ledger.set_alive("a", True)
    ledger.grant(limit(rl_updates=5000))
    ledger.admit("a", batch("a", 0, 10))
    ledger.grant(limit(rl_updates=5000))
    assert ledger.committed == 1000
    half = CreditPolicy(total_steps=1000, warmup=100, on_policy=False, utd=0.5, credit_window=50, free_running=False,
                        rollout_steps=0)
    assert half.limit(pretrained=True, env_steps=0, rl_updates=100, epoch_start=0, alive=1) == 350
    free = sac_policy(free_running=True)
    assert free.limit(pretrained=True, env_steps=300, rl_updates=0, epoch_start=0, alive=2) == 400
    assert free.limit(pretrained=True, env_steps=990, rl_updates=0, epoch_start=0, alive=2) == 1090


def test_ppo_limit_is_one_rollout_per_epoch():
    policy = CreditPolicy(total_steps=1000, warmup=100, on_policy=True, utd=1.0, credit_window=50, free_running=False,
                          rollout_steps=300)
    assert policy.limit(pretrained=True, env_steps=100, rl_updates=0, epoch_start=100, alive=2) == 400
    assert policy.limit(pretrained=True, env_steps=900, rl_updates=0, epoch_start=900, alive=2) == 1200  # ledger: 1000


def test_a_runs_credit_policy_is_read_from_its_config():
    rc = make_config("Pendulum-v1", "ppo", "raw", "small", overrides={  # SAC's pace is not PPO's
        "train": {"total_steps": 5000, "warmup_steps": 7000}, "sac": {"utd": 0.5}, "ppo": {"rollout_steps": 300}})
    policy = CreditPolicy.for_run(rc, credit_window=40, free_running=True)
    assert policy == CreditPolicy(total_steps=5000, warmup=5000, on_policy=True, utd=1.0, credit_window=40,
                                  free_running=True, rollout_steps=300)  # the warm-up never beyond the budget


def test_restore_voids_grants_not_received():
    ledger = CreditLedger(BUDGET)
    ledger.restore(70, {"a": (50, 4), "b": (20, 2)})
    assert ledger.env_steps == 70 and ledger.outstanding == 0
    assert (ledger.actors["a"].granted, ledger.actors["a"].next_seq) == (50, 4)
    assert ledger.admit("a", batch("a", 3, 1)) is Admission.DUPLICATE  # already held before the restart


def test_a_seq_the_sender_could_not_have_reached_is_refused_and_never_moves_the_expected_seq():
    ledger = CreditLedger(BUDGET, first_grant=100)
    ledger.set_alive("a", True)
    ledger.grant(100)
    assert ledger.admit("a", batch("a", 0, 10)) is Admission.ACCEPTED
    assert ledger.admit("a", batch("a", 10**9, 1)) is Admission.IMPLAUSIBLE_SEQ  # 1e9 batches under 90 steps
    book = ledger.actors["a"]
    assert (book.next_seq, book.gaps, ledger.implausible_seq, ledger.env_steps) == (1, 0, 1, 10)
    assert ledger.admit("a", batch("a", 1, 10)) is Admission.ACCEPTED  # the genuine next batch is still taken
    assert ledger.admit("a", batch("a", 5, 10)) is Admission.ACCEPTED  # 3 lost batches + 10 steps fit the 80 left
    assert (book.gaps, book.next_seq, ledger.env_steps) == (3, 6, 30)
    assert ledger.admit("a", batch("a", 6 + 70, 1)) is Admission.IMPLAUSIBLE_SEQ  # 70 lost + 1 > 70 left
    assert ledger.implausible_seq == 2
    assert ledger.admit("a", batch("a", 6 + 69, 1)) is Admission.ACCEPTED  # 69 lost batches of 1 + 1: possible


def test_a_new_id_gets_one_small_grant_and_more_only_once_it_delivers():
    ledger = CreditLedger(BUDGET, first_grant=16, lease_s=10.0)
    ledger.set_alive("a", True)
    assert ledger.grant(1000, now=0.0) and ledger.actors["a"].granted == 16
    assert ledger.grant(1000, now=1.0) is False  # nothing delivered yet: no more
    ledger.admit("a", batch("a", 0, 8), now=2.0)
    assert ledger.grant(1000, now=2.0) and ledger.actors["a"].granted == 1000  # delivering: the rest


def test_twenty_ghost_tokens_cost_at_most_one_small_grant_each_and_do_not_slow_the_real_actor():
    budget = 100 + 50 * 59
    ledger = CreditLedger(first_grant=16, lease_s=10.0, budget=budget)
    ledger.set_alive("real", True)
    ledger.grant(100, now=0.0)
    ledger.admit("real", batch("real", 0, 16), now=0.5)
    for i in range(20):
        ledger.set_alive(f"ghost-{i}", True)
    seq, most_held = 1, dict.fromkeys(range(20), 0)
    for t in range(1, 60):  # a minute of loop: the limit keeps growing, the real actor spends what it gets
        limit = 100 + 50 * t
        ledger.grant(limit, now=float(t))
        room = ledger.actors["real"].outstanding
        if room:
            assert ledger.admit("real", batch("real", seq, room), now=float(t)) is Admission.ACCEPTED
            seq += 1
        assert ledger.env_steps == limit  # the real actor ran exactly at the pace limit, ghosts or not
        for i in range(20):
            most_held[i] = max(most_held[i], ledger.actors[f"ghost-{i}"].granted)
    assert all(0 < g <= 16 for g in most_held.values())  # each ghost held at most one first grant ...
    assert all(ledger.actors[f"ghost-{i}"].granted == 0 for i in range(20))  # ... which lapsed after the lease
    assert ledger.lapsed == 20 and ledger.delivering(60.0) == 1
    assert ledger.env_steps == budget and sum(b.granted for b in ledger.actors.values()) == budget


def test_ghost_grants_never_take_the_total_beyond_the_budget():
    ledger = CreditLedger(first_grant=16, lease_s=10.0, budget=100)
    for actor in ("real", *(f"ghost-{i}" for i in range(20))):
        ledger.set_alive(actor, True)
    for t in range(30):
        ledger.grant(100, now=float(t))
        assert sum(b.granted for b in ledger.actors.values()) <= 100
        room = ledger.actors["real"].outstanding
        if room:
            ledger.admit("real", batch("real", ledger.actors["real"].next_seq, room), now=float(t))
    assert ledger.env_steps == 100  # after the ghosts' grants lapsed, the real actor got the whole budget


def test_an_id_whose_batches_are_all_rejected_gets_no_more_credit():
    ledger = CreditLedger(BUDGET, first_grant=16, lease_s=10.0)
    ledger.set_alive("bad", True)
    ledger.grant(1000, now=0.0)
    for seq in range(50):
        assert ledger.admit("bad", batch("bad", seq, 100), now=1.0) is Admission.OVER_CREDIT
    assert ledger.grant(1000, now=5.0) is False and ledger.actors["bad"].granted == 16
    ledger.grant(1000, now=11.0)
    assert ledger.actors["bad"].granted == 0 and ledger.actors["bad"].rejected == 50
    assert ledger.grant(1000, now=100.0) is False  # lapsed: nothing until a batch is accepted


def test_a_slow_actors_late_batch_within_its_lapsed_grant_is_still_taken():
    ledger = CreditLedger(BUDGET, first_grant=16, lease_s=10.0)
    ledger.set_alive("slow", True)
    ledger.grant(1000, now=0.0)
    ledger.grant(1000, now=11.0)  # lapsed
    assert ledger.actors["slow"].granted == 0
    assert ledger.admit("slow", batch("slow", 0, 16), now=12.0) is Admission.ACCEPTED
    assert ledger.grant(1000, now=12.0) and ledger.actors["slow"].granted == 1000


def test_a_lapsed_batch_is_refused_when_the_others_took_the_budget():
    ledger = CreditLedger(32, first_grant=16, lease_s=10.0)
    ledger.set_alive("slow", True)
    ledger.grant(32, now=0.0)
    ledger.grant(32, now=11.0)  # slow lapses ...
    ledger.set_alive("fast", True)
    ledger.grant(32, now=11.0)
    ledger.admit("fast", batch("fast", 0, 16), now=11.5)
    ledger.grant(32, now=12.0)  # ... and fast holds all 32
    assert ledger.admit("slow", batch("slow", 0, 16), now=13.0) is Admission.OVER_CREDIT
    assert ledger.env_steps == 16 and sum(b.granted for b in ledger.actors.values()) == 32
    assert ledger.actors["slow"].rejected == 1 and ledger.over_credit == 1 and ledger.over_credit_steps == 16


def test_a_lapsed_batch_that_fits_the_budget_exactly_is_taken():
    ledger = CreditLedger(32, first_grant=16, lease_s=10.0)
    ledger.set_alive("slow", True)
    ledger.grant(16, now=0.0)
    ledger.grant(16, now=11.0)  # slow lapses
    ledger.set_alive("fast", True)
    ledger.grant(16, now=11.0)
    ledger.admit("fast", batch("fast", 0, 16), now=11.5)  # 16 of the budget's 32 granted: 16 left
    assert ledger.admit("slow", batch("slow", 0, 16), now=13.0) is Admission.ACCEPTED
    assert ledger.env_steps == 32 and ledger.actors["slow"].rejected == 0


def test_a_resumed_learner_takes_the_next_batch_of_an_actor_that_sent_batches_it_never_got():
    ledger = CreditLedger(budget=4000)
    ledger.restore(422, {"a": (422, 22)})  # the checkpoint holds seqs 0..21; the actor sent up to 24
    ledger.set_alive("a", True)
    ledger.grant(438, now=100.0)  # the pace allows only 16 more steps now
    state = CreditState()
    state.on_credits(credits_msg(0, 0))
    state.start()
    state.sent(422 + 136, 24)  # what it sent to the old learner, 3 batches of it lost with that learner
    state.learner_gone()
    credit = grants_of(ledger)["a"]
    state.on_credits(credit)
    assert state.resync() == 136
    room = credit.granted - state.sent_steps
    assert ledger.admit("a", batch("a", 25, room), now=101.0) is Admission.IMPLAUSIBLE_SEQ  # a gap of 3 > 16 - 16
    assert ledger.admit("a", batch("a", state.grant.received_seq + 1, room), now=101.0) is Admission.ACCEPTED
    assert ledger.actors["a"].gaps == 0 and ledger.env_steps == 438


class PlayedActor:
    """One actor lane's credit decisions as `services.actor.role.EnvLane` takes them: start at the first grant,
    resync when due, send batches of up to ``batch`` steps within the grant."""

    def __init__(self, actor: str, batch_steps: int = 8):
        self.id, self.state, self.seq, self.batch_steps = actor, CreditState(), None, batch_steps

    def send(self) -> messages.TransitionBatch | None:
        if self.seq is None:
            if not self.state.has_grant:
                return None
            self.seq = self.state.start()
        if self.state.resync() is not None:
            self.seq = self.state.grant.received_seq + 1
        n = min(self.batch_steps, self.state.granted - self.state.sent_steps)
        if n <= 0:
            return None
        self.state.sent(n, self.seq)
        self.seq += 1
        return batch(self.id, self.seq - 1, n)


@pytest.mark.parametrize("window", [64, 128])
def test_actors_whose_tokens_blink_with_batches_in_flight_deliver_the_whole_budget(window):
    """Starved actors miss Zenoh's lease: their tokens go and come back while they hold grants and two batches
    each are on the way. Before the void skipped seqs, each actor kept spending the old grant the learner had
    voided (the new one was smaller: the other took the freed steps), every batch beyond it was refused, and
    learner and actors each waited for the other: the run stopped for good (at 288 of 2,000 steps with this
    pace, over credit 8, lapsed 2; with a wider pace the last 64 steps never came)."""
    ledger, stamps = CreditLedger(budget=2000, first_grant=64, lease_s=10.0), Stamps()
    actors = {a: PlayedActor(a) for a in "ab"}
    for a in actors:
        ledger.set_alive(a, True, 0.0)
    in_flight: list[messages.TransitionBatch] = []
    for tick in range(600):
        now = tick * 0.1
        if tick in (10, 11):  # gone for one tick; what was sent before arrives after they are back
            for a in actors:
                ledger.set_alive(a, tick == 11, now)
        for msg in in_flight:  # a tick late
            ledger.admit(msg.header.sender, msg, now)
        ledger.grant(min(2000, ledger.env_steps + window), now)
        for credit in ledger.credits(stamps):
            actors[credit.actor].state.on_credits(credit)
        in_flight = [msg for actor in actors.values() for msg in (actor.send(), actor.send()) if msg is not None]
    assert ledger.env_steps == 2000
    assert (ledger.voided, ledger.over_credit, ledger.lapsed) == (4, 0, 0)  # the 4 batches on the way, refused
    assert all(actor.state.sent_steps == ledger.actors[a].received == 1000 for a, actor in actors.items())


def test_batches_sent_under_a_voided_grant_are_refused_and_the_next_grant_says_so():
    ledger = CreditLedger(BUDGET, first_grant=64)
    ledger.set_alive("a", True)
    ledger.grant(100)
    assert ledger.admit("a", batch("a", 0, 10)) is Admission.ACCEPTED
    ledger.set_alive("a", False)  # it holds 54 steps: seqs 1 to 54 could carry them
    credit = grants_of(ledger)["a"]
    assert (credit.granted, credit.received_steps, credit.received_seq) == (10, 10, 55)
    for seq in (1, 2, 54):  # on the way when the token went, or sent by the old grant afterwards
        assert ledger.admit("a", batch("a", seq, 1)) is Admission.VOIDED
    assert ledger.admit("a", batch("a", 0, 10)) is Admission.DUPLICATE  # received before: still a duplicate
    assert (ledger.voided, ledger.voided_steps, ledger.duplicates, ledger.gaps, ledger.env_steps) == (3, 3, 1, 0, 10)
    ledger.set_alive("a", True)
    ledger.grant(100)  # back: it delivered before, so it takes the pace limit's free steps, not a first grant
    assert grants_of(ledger)["a"].granted == 100
    assert ledger.admit("a", batch("a", 56, 64)) is Admission.ACCEPTED and ledger.actors["a"].gaps == 0


def test_an_id_whose_grant_lapsed_gets_credit_when_its_process_comes_back():
    """A lapsed id gets nothing until a batch of it is accepted; a restarted process of it (its token went and
    came back) holds no grant to send that batch under, so it waited for credit forever."""
    ledger = CreditLedger(BUDGET, first_grant=64, lease_s=10.0)
    ledger.set_alive("a", True, 0.0)
    ledger.grant(1000, 0.0)
    assert ledger.admit("a", batch("a", 0, 8), 1.0) is Admission.ACCEPTED
    ledger.grant(1000, 20.0)  # nothing more for the lease: its grant lapses
    assert ledger.actors["a"].lapsed_grant is not None and grants_of(ledger)["a"].granted == 8
    ledger.set_alive("a", False, 21.0)
    ledger.set_alive("a", True, 22.0)
    ledger.grant(1000, 22.0)
    credit = grants_of(ledger)["a"]
    assert (credit.granted, credit.received_steps) == (1000, 8)  # it delivered: the pace limit's share
    state = CreditState()
    state.on_credits(credit)
    assert ledger.admit("a", batch("a", state.start(), 64), 23.0) is Admission.ACCEPTED


# ---- the actor's credit state ---------------------------------------------------------------------------------
def credits_msg(seq: int, granted: int, received_seq: int = -1, received_steps: int = 0,
                min_version: int = -1) -> messages.Credits:
    return messages.Credits(messages.Header(RUN, "learner", seq, 0.0), actor="a", granted=granted,
                            received_seq=received_seq, received_steps=received_steps, min_version=min_version)


def test_actor_steps_and_sends_only_within_its_grant():
    state = CreditState()
    assert not state.has_grant and not state.may_step(0) and state.out_of_credit(0)
    state.on_credits(credits_msg(0, 10))
    state.start()
    assert state.may_step(9) and not state.may_step(10)
    assert not state.should_send(5, batch=8)  # neither a full batch nor the grant's end
    assert state.should_send(8, batch=8)
    state.sent(8, 0)
    assert state.may_step(1) and not state.may_step(2)
    assert state.should_send(2, batch=8)  # the last steps of the grant go out at once
    assert not state.should_send(0, batch=8)
    assert state.out_of_credit(2) and not state.out_of_credit(1)
    state.sent(2, 1)
    assert state.out_of_credit(0) and not state.may_step(0)
    assert not state.should_send(0, batch=8)  # nothing buffered: nothing to send, even at the grant's end


def test_a_batch_of_one_is_sent_at_once():
    state = CreditState()
    state.on_credits(credits_msg(0, 100))
    state.start()
    assert state.should_send(1, batch=1) and not state.should_send(1, batch=2)


def test_grants_only_grow_while_one_learner_lives():
    state = CreditState()
    state.on_credits(credits_msg(0, 100, received_steps=10))
    assert state.on_credits(credits_msg(1, 60)) is False  # a late, smaller grant (reordered) changes nothing
    assert state.granted == 100 and state.grant.received_steps == 10
    state.on_credits(credits_msg(2, 150, received_steps=40, received_seq=3))
    assert (state.granted, state.grant.received_steps, state.grant.received_seq) == (150, 40, 3)


def test_a_grant_that_counts_seqs_we_never_sent_is_taken_whatever_its_size_and_resyncs():
    state = CreditState()
    state.on_credits(credits_msg(0, 100))
    state.start()
    state.sent(40, 4)  # seqs 0-4
    assert state.on_credits(credits_msg(1, 30, received_seq=3, received_steps=30)) is False
    assert state.granted == 100 and state.resync() is None  # smaller, but within what we sent: a late grant
    state.on_credits(credits_msg(2, 30, received_seq=65, received_steps=30))  # the learner skipped past seq 4
    assert state.granted == 30 and state.resync() == 10  # 40 sent, 30 held: 10 lost
    assert state.sent_steps == 30 and state.last_seq == 65 and state.resync() is None
    state.on_credits(credits_msg(3, 50, received_seq=65, received_steps=30))
    assert state.may_step(19) and not state.may_step(20)


def test_before_its_first_batch_an_actor_starts_from_a_grant_that_voided_the_one_it_held():
    state = CreditState()
    state.on_credits(credits_msg(0, 64, received_seq=2, received_steps=24))
    state.on_credits(credits_msg(1, 24, received_seq=67, received_steps=24))  # its token went before it began
    assert state.start() == 68 and state.sent_steps == 24 and state.granted == 24 and state.resync() is None


def test_a_repeated_grant_updates_the_learner_counts_and_version():
    state = CreditState()
    state.on_credits(credits_msg(0, 100, received_steps=10))
    assert state.on_credits(credits_msg(0, 100, received_steps=10)) is False  # the same message twice: same learner
    assert state.on_credits(credits_msg(1, 100, received_steps=64, received_seq=0, min_version=4)) is False
    assert (state.grant.received_steps, state.grant.received_seq, state.min_version) == (64, 0, 4)


def test_a_fresh_actor_has_no_grant_and_acts_with_the_warmup_policy():
    state = CreditState()
    assert state.granted == NO_GRANT and not state.has_grant and state.sent_steps == 0
    assert state.version == -1 and state.holds_required_weights  # no grant names a version yet
    assert state.accepts_weights(1) and not state.accepts_weights(-1)
    assert state.resync() is None
    state.on_credits(credits_msg(0, 10))
    assert state.resync() is None  # a first grant is no change of learner


def test_every_change_of_learner_resyncs_once():
    state = CreditState()
    state.on_credits(credits_msg(5, 100, received_steps=0))
    state.start()
    state.sent(100, 9)
    for received, lost in ((70, 30), (40, 40)):  # two replacements in a row, each knowing less
        state.learner_gone()
        assert state.on_credits(credits_msg(0, received + 10, received_steps=received)) is False  # already gone
        assert state.resync() == lost
        assert state.sent_steps == received and state.resync() is None
        state.sent(10, 0)


def test_ppo_grant_waits_for_its_weights_version():
    state = CreditState()
    state.adopt_weights(2)
    state.on_credits(credits_msg(0, 100, min_version=3))
    state.start()
    assert not state.holds_required_weights and not state.may_step(0)  # credit held ...
    assert state.accepts_weights(3) and not state.accepts_weights(2)
    state.adopt_weights(3)  # ... until the named weights arrive
    assert state.holds_required_weights and state.may_step(0)
    state.adopt_weights(4)
    assert state.may_step(0)  # newer weights will do too
    state.on_credits(credits_msg(1, 200, min_version=5))
    assert not state.may_step(0)


def test_a_grant_without_a_version_may_be_spent_with_the_warmup_policy():
    state = CreditState()
    state.on_credits(credits_msg(0, 10))
    state.start()
    assert state.version == -1 and state.holds_required_weights and state.may_step(0)


def test_new_learner_is_recognised_by_its_credit_seq_restarting():
    state = CreditState()
    assert state.on_credits(credits_msg(0, 100)) is False
    state.start()
    for seq in range(1, 6):
        assert state.on_credits(credits_msg(seq, 100)) is False
    state.adopt_weights(9)
    state.sent(100, 9)
    # A replacement learner (resumed from a checkpoint holding 60 of our steps) starts its seqs at 0 again.
    assert state.on_credits(credits_msg(0, 80, received_seq=4, received_steps=60, min_version=2)) is True
    assert state.granted == 80  # its smaller grant is taken: the old one is void
    assert state.accepts_weights(2)  # its versions restart from its checkpoint: a lower version is taken once
    assert not state.holds_required_weights  # ... but not spent with the old learner's weights
    assert state.resync() == 40  # 100 sent, 60 held by the new learner: 40 lost (a seq gap), not resent
    assert state.sent_steps == 60 and state.resync() is None
    state.adopt_weights(2)
    assert state.holds_required_weights and not state.accepts_weights(2)
    assert state.may_step(0) and not state.may_step(20)


def test_learner_gone_voids_the_grant_and_the_actor_waits_for_the_next_one():
    state = CreditState()
    state.on_credits(credits_msg(0, 100))
    state.start()
    state.sent(30, 2)
    state.learner_gone()
    assert state.granted == NO_GRANT and not state.may_step(0) and state.out_of_credit(0)
    assert not state.should_send(5, batch=1)  # nothing goes out without a grant
    assert state.resync() is None  # no new grant yet
    state.on_credits(credits_msg(0, 50, received_steps=25, received_seq=1))
    assert state.resync() == 5 and state.sent_steps == 25
    assert state.may_step(24) and not state.may_step(25)


@pytest.mark.parametrize("held", [0, 7])
def test_first_grant_sets_the_first_seq_and_sent_steps(held):
    state = CreditState()
    state.on_credits(credits_msg(3, 100, received_seq=held - 1, received_steps=held * 10))
    assert state.start() == held and state.sent_steps == held * 10
    assert state.resync() is None


def test_publishing_epoch_weights_restarts_the_leases_so_waiting_for_them_never_lapses_a_grant():
    ledger = CreditLedger(lease_s=10.0, budget=1000)
    ledger.set_alive("a", True)
    ledger.grant(100, now=0.0)
    ledger.admit("a", batch("a", 0, 10), now=1.0)
    ledger.grant(500, now=1.0)  # more than it has spent: outstanding
    ledger.restart_leases(now=9.0)  # new PPO weights at t = 9: the actor waits for them until about then
    ledger.grant(500, now=15.0)
    assert ledger.lapsed == 0 and ledger.actors["a"].lapsed_grant is None
    ledger.grant(500, now=20.0)  # 11 s after the restart, still nothing delivered: now it lapses
    assert ledger.lapsed == 1


def test_leftover_credit_goes_round_robin_not_by_sort_order():
    """22 live ids pacing at 1 step of credit per update: with the remainder always given to the first ids in
    sort order, 'z9' (sorting last) got nothing for as long as the others kept taking every freed step."""
    ledger = CreditLedger(first_grant=1, lease_s=1e9, budget=10_000)
    ids = [f"a{i:02d}" for i in range(21)] + ["z9"]
    for actor in ids:
        ledger.set_alive(actor, True)
    ledger.grant(len(ids), now=0.0)  # first grants
    seq = dict.fromkeys(ids, 0)
    for step in range(1, 200):
        for actor in ids:  # each delivers what it holds
            b = ledger.actors[actor]
            if b.outstanding:
                assert ledger.admit(actor, batch(actor, seq[actor], b.outstanding), now=step) is Admission.ACCEPTED
                seq[actor] += 1
        ledger.grant(len(ids) + step * 3, now=step)  # 3 new steps per round for 22 ids: a remainder every time
    got = {a: ledger.actors[a].received for a in ids}
    assert max(got.values()) - min(got.values()) <= 2, got  # everyone within one round of the others


def sac_limit(ledger: CreditLedger, rl_updates: int, now: float, window: int = 256) -> int:
    policy = CreditPolicy(total_steps=1_000_000, warmup=0, on_policy=False, utd=1.0, credit_window=window,
                          free_running=False, rollout_steps=0)
    return policy.limit(pretrained=True, env_steps=ledger.env_steps, rl_updates=rl_updates, epoch_start=0,
                        alive=ledger.delivering(now))


def deliver_all(ledger: CreditLedger, ids, seq: dict, now: float) -> None:
    for actor in ids:
        b = ledger.actors[actor]
        if b.outstanding:
            assert ledger.admit(actor, batch(actor, seq.setdefault(actor, 0), b.outstanding), now) is Admission.ACCEPTED
            seq[actor] += 1


def test_silent_tokens_widen_no_window_and_the_delivering_actors_do_not_run_ahead():
    """100 tokens that never deliver appear beside 2 honest actors: the honest ones may still run at most their
    own two windows ahead of the updates (the tokens once widened the limit by 100 windows at once, which
    the honest actors took: 23.5k steps ahead, then nothing accepted for 114 s)."""
    ledger = CreditLedger(first_grant=64, lease_s=10.0, budget=1_000_000)
    honest, seq = ["0", "10"], {}
    for actor in honest:
        ledger.set_alive(actor, True)
    updates = 0
    for t in range(40):
        now = float(t)
        if t == 10:
            for i in range(100):
                ledger.set_alive(f"ghost-{i}", True, now)
        ledger.grant(sac_limit(ledger, updates, now), now)
        ahead = sum(ledger.actors[a].granted for a in honest) - updates
        assert ahead <= 2 * 256 + 2 * 64, (t, ahead)
        deliver_all(ledger, honest, seq, now)
        updates = ledger.env_steps - sum(ledger.actors[a].received for a in ledger.actors if a.startswith("ghost"))
    assert sum(ledger.actors[a].received for a in honest) > 20 * 256  # and they kept going at their pace


def test_five_thousand_one_shot_ids_are_retired_and_cost_no_credit_messages():
    ledger = CreditLedger(first_grant=1, lease_s=10.0, budget=1_000_000)
    ledger.set_alive("0", True)
    seq: dict = {}
    for i in range(5000):
        actor, now = f"x{i}", i * 0.01
        ledger.set_alive(actor, True, now)
        ledger.grant(10_000 + i, now)
        assert ledger.admit(actor, batch(actor, 0, 1), now) is Admission.ACCEPTED  # one 1-row batch ...
        ledger.set_alive(actor, False, now)  # ... and gone
        deliver_all(ledger, ["0"], seq, now)
    ledger.grant(20_000, now=100.0)
    assert set(ledger.actors) == {"0"} and len(ledger.actors.retired) == 5000
    assert [c.actor for c in ledger.credits(lambda a: messages.Header("r", "learner", 0, 0.0))] == ["0"]
    positions = ledger.actors.positions()
    assert len(positions) == 5001 and ledger.env_steps == sum(r for r, _ in positions.values())


def test_a_retired_id_that_comes_back_continues_its_seqs():
    ledger = CreditLedger(first_grant=8, lease_s=1.0, budget=1000)
    ledger.set_alive("a", True, 0.0)
    ledger.grant(100, 0.0)
    assert ledger.admit("a", batch("a", 0, 8), 0.0) is Admission.ACCEPTED
    ledger.set_alive("a", False, 1.0)
    ledger.grant(100, 5.0)
    assert "a" not in ledger.actors and ledger.actors.retired["a"][:2] == (8, 2)  # seq 1 skipped when its token went
    ledger.set_alive("a", True, 6.0)  # a restarted actor with the same id
    assert ledger.admit("a", batch("a", 0, 1), 6.0) is Admission.DUPLICATE  # seq 0 was received before it left
    ledger.grant(100, 6.0)
    assert ledger.admit("a", batch("a", 2, 1), 6.0) is Admission.ACCEPTED and ledger.actors["a"].received == 9


pytestmark = pytest.mark.quick  # sub-second unit tests: bash scripts/test.sh -m quick


def test_at_the_budgets_end_a_ghosts_first_grant_lapses_soon_when_a_delivering_actor_waits():
    """Silent tokens held the run's last steps for the whole lease (bench/attacks.py: a 3,000-step run stalled
    10 s at 2,872 steps); at the end of the budget they now hold them for PROBATION_S only."""
    ledger = CreditLedger(first_grant=64, lease_s=10.0, budget=1000)
    ledger.set_alive("real", True)
    ledger.grant(1000, now=0.0)
    ledger.admit("real", batch("real", 0, 64), now=0.1)
    ledger.set_alive("ghost", True)
    ledger.grant(1000, now=0.2)  # the ghost's first grant; the real actor gets the rest of the budget
    assert ledger.actors["ghost"].granted == 64 and ledger.actors["real"].granted == 936
    ledger.admit("real", batch("real", 1, 872), now=0.5)  # the real actor spent all it holds and waits
    ledger.grant(1000, now=0.5 + PROBATION_S / 2)
    assert ledger.actors["ghost"].granted == 64  # within the probation: still held
    ledger.grant(1000, now=0.2 + PROBATION_S + 0.1)
    assert ledger.actors["ghost"].granted == 0 and ledger.actors["real"].granted == 1000 and ledger.lapsed == 1


def test_a_first_grant_is_not_reclaimed_while_the_budget_has_room_or_nobody_waits():
    ledger = CreditLedger(first_grant=64, lease_s=10.0, budget=10_000)
    ledger.set_alive("real", True)
    ledger.grant(1000, now=0.0)
    ledger.admit("real", batch("real", 0, 64), now=0.1)
    ledger.set_alive("slow-starter", True)
    ledger.grant(1000, now=0.2)
    ledger.grant(1000, now=5.0)  # budget has room: the new id keeps its first grant for the lease
    assert ledger.actors["slow-starter"].granted == 64 and ledger.lapsed == 0


def test_a_starved_actors_late_batch_is_taken_though_its_lapsed_grant_went_to_the_others():
    """Two nice-19 Hopper runs stalled for good: each actor held 8 steps through a lease (starved), its grant
    lapsed and went to the other actor, and its late batch was refused because the pace window was full; the
    actor, having sent all it held, then waited for credit that a lapsed id never gets."""
    ledger = CreditLedger(first_grant=64, lease_s=10.0, budget=10_000)
    for actor in ("a", "b"):
        ledger.set_alive(actor, True)
    ledger.grant(128, now=0.0)
    ledger.admit("b", batch("b", 0, 64), now=1.0)
    ledger.grant(128, now=11.0)  # a's grant lapses; its 64 steps go to b
    assert ledger.actors["a"].lapsed_grant == 64 and ledger.actors["b"].granted == 128
    assert ledger.admit("a", batch("a", 0, 64), now=12.0) is Admission.ACCEPTED  # late, within its old grant
    ledger.admit("b", batch("b", 1, 64), now=12.0)
    ledger.grant(256, now=12.0)
    assert ledger.actors["a"].outstanding > 0  # credit again: the actor goes on


def test_an_actor_restored_from_a_checkpoint_is_not_on_probation():
    """It delivered before the restart: its outstanding grant counts against the pace limit like any other's."""
    ledger = CreditLedger(BUDGET)
    ledger.restore(100, {"a": (100, 4)})
    ledger.set_alive("a", True)
    assert ledger.grant(150, now=1.0) and ledger.actors["a"].granted == 150
    assert ledger.room(150) == 150


@pytest.mark.parametrize("args", [dict(budget=-1), dict(budget=10, first_grant=0), dict(budget=10, lease_s=0.0)])
def test_a_ledger_with_an_impossible_setting_is_refused_naming_it(args):
    with pytest.raises(ValueError, match="budget must be >= 0, first_grant >= 1 and lease_s > 0"):
        CreditLedger(**args)


def test_a_zero_budget_is_a_ledger_that_grants_nothing():
    ledger = CreditLedger(0)
    ledger.set_alive("a", True)
    assert ledger.grant(100) is False and ledger.actors["a"].granted == 0


def test_an_id_retires_only_a_whole_lease_after_its_token_went():
    ledger = CreditLedger(BUDGET, lease_s=10.0)
    ledger.set_alive("a", True, now=100.0)
    ledger.set_alive("a", False, now=100.0)
    assert ledger.retire_idle(110.0) == [] and ledger.retire_idle(110.5) == ["a"]


def test_an_actor_that_leaves_for_good_keeps_its_received_steps_in_the_budget():
    """Retired after its token went, an id's received steps still count: before, they were granted again
    (1,200 steps on a 1,000 budget; in real runs 11,630 on 10,000)."""
    ledger = CreditLedger(1000, lease_s=10.0)
    for actor in ("a", "b"):
        ledger.set_alive(actor, True, 0.0)
    seqs = {"a": 0, "b": 0}
    for t in range(200):
        ledger.grant(1000, float(t))
        for actor in ("a", "b") if t < 5 else ("a",):
            b = ledger.actors.get(actor)
            n = b.granted - b.received if b is not None else 0
            if n > 0:
                assert ledger.admit(actor, batch(actor, seqs[actor], n), float(t)) is Admission.ACCEPTED
                seqs[actor] += 1
        if t == 5:
            ledger.set_alive("b", False, 5.0)
    assert "b" in ledger.actors.retired and ledger.env_steps == 1000


def test_a_lapsed_id_whose_late_batch_never_comes_is_voided_a_lease_later_and_resyncs():
    """Its batch was lost (a router restart) or refused: the sender counts it as sent and waits for credit beyond
    it, the learner waited for the batch; a lease after the lapse the grant is voided, and the next grant tells
    the sender to resync (its received_seq lies past every seq it sent)."""
    ledger = CreditLedger(BUDGET, lease_s=10.0)
    ledger.set_alive("a", True, 0.0)
    ledger.grant(100, 0.0)
    assert ledger.admit("a", batch("a", 0, 8), 1.0) is Admission.ACCEPTED
    ledger.grant(100, 1.0)
    state = CreditState()
    state.on_credits(grants_of(ledger)["a"])
    state.start()
    state.sent(state.granted - 8, 1)  # seq 1 goes out and is lost
    ledger.grant(100, 12.0)
    assert ledger.actors["a"].lapsed_grant is not None
    ledger.grant(100, 30.0)
    credit = grants_of(ledger)["a"]
    assert credit.granted > credit.received_steps == 8
    state.on_credits(credit)
    assert state.resync() is not None and state.may_step(0)


def test_a_late_batch_refused_for_the_budget_voids_its_lapsed_grant_so_the_sender_resyncs():
    ledger = CreditLedger(100, first_grant=50, lease_s=10.0)
    for actor in ("a", "b"):
        ledger.set_alive(actor, True, 0.0)
    ledger.grant(100, 0.0)
    ledger.admit("a", batch("a", 0, 10), 1.0)
    ledger.admit("b", batch("b", 0, 10), 1.0)
    ledger.grant(100, 1.0)
    ledger.grant(100, 12.0)  # both lapse; what they held goes back to the budget
    ledger.admit("b", batch("b", 1, 40), 12.5)  # b's late batch is taken back into the budget
    ledger.grant(100, 12.5)
    assert ledger.admit("a", batch("a", 1, 40), 13.0) is Admission.OVER_CREDIT
    credit = grants_of(ledger)["a"]
    assert ledger.actors["a"].lapsed_grant is None and credit.received_seq > 1  # seq 1 and beyond: resync


def test_ids_without_a_token_are_retired_after_the_lease_and_get_no_credit_messages():
    ledger = CreditLedger(BUDGET, lease_s=10.0)
    ledger.set_alive("a", True, 0.0)
    ledger.grant(100, 0.0)
    for k in range(50):  # names that send a batch but never declare a token
        ledger.admit(f"x{k}", batch(f"x{k}", 0, 1), 1.0)
    assert {c.actor for c in ledger.credits(Stamps(), now=20.0)} == {"a"}
    ledger.grant(100, 20.0)
    assert set(ledger.actors) == {"a"}
