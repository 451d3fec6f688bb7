"""An actor's K env streams as specifications, in-process (no bus, no env): each env is its own sender,
with its own credit and seqs, so the learner's ledger counts a K-env actor exactly as K actors."""
from __future__ import annotations

import pytest

from services.actor.streams import Streams, stream_ids
from services.learner.credits import Admission, CreditLedger
from services.protocol import wire
from spf_core.envs import Step

from tests.test_credits import RUN, Stamps, batch, grants_of


def row() -> Step:
    return Step(None, None, 0.0, 0.0, None, False, False, 0)


def play(streams: Streams, ledger: CreditLedger, stamps: Stamps, seqs: dict[str, int], batch_rows: int,
         limit: int, rounds: int = 10_000) -> list[int]:
    """Run one actor's loop against the ledger until nothing moves; returns how many envs stepped per iteration."""
    stepped = []
    for _ in range(rounds):
        ledger.grant(limit)
        for msg in grants_of(ledger, stamps=stamps).values():
            streams.on_credits(msg)
        for k, first_seq in streams.start_granted():
            seqs.setdefault(streams.list[k].id, first_seq)
        plan = streams.plan()
        for k in plan.step:
            streams.list[k].rows.append(row())
        send = streams.to_send(batch_rows)
        for k in send:
            s = streams.list[k]
            assert ledger.admit(s.id, batch(s.id, seqs[s.id], len(s.rows))) is Admission.ACCEPTED
            seqs[s.id] += 1
            s.credits.sent(len(s.rows))
            s.rows = []
        if not plan.step and not send:
            break
        stepped.append(len(plan.step))
    return stepped


def test_one_env_keeps_the_actor_id_and_k_envs_are_id_dash_k():
    assert stream_ids("0", 1) == ["0"]
    assert stream_ids("a", 3) == ["a-0", "a-1", "a-2"]
    with pytest.raises(ValueError, match="env stream id"):
        stream_ids("x" * 63, 16)  # "x...x-15" is longer than a name may be
    with pytest.raises(ValueError):
        stream_ids("a", 0)


def test_k_env_actors_reach_the_exact_budget_with_per_env_seqs_and_never_exceed_their_grant():
    ledger, stamps = CreditLedger(), Stamps()
    actors = {a: Streams(stream_ids(a, 4)) for a in ("0", "1")}
    for streams in actors.values():
        for s in streams.list:
            ledger.set_alive(s.id, True)
    seqs: dict[str, int] = {}
    limit = 0
    for limit in (100, 537, 1001):  # the limit grows as the learner updates; never a multiple of 8 envs
        for streams in actors.values():
            play(streams, ledger, stamps, seqs, batch_rows=16, limit=limit)
            granted = sum(ledger.actors[s.id].granted for s in streams.list)
            assert streams.sent_steps <= granted  # the process's credit is the sum of its envs' and never exceeded
    assert ledger.env_steps == limit and ledger.over_credit == 0 and ledger.gaps == 0 and ledger.duplicates == 0
    assert sorted(ledger.actors) == sorted(s for streams in actors.values() for s in streams_ids(streams))
    for stream, book in ledger.actors.items():
        assert book.next_seq == seqs[stream]  # each env's seqs run 0, 1, ... on its own


def streams_ids(streams: Streams) -> list[str]:
    return [s.id for s in streams.list]


def test_envs_with_credit_step_together_in_one_batch():
    ledger, stamps = CreditLedger(), Stamps()
    streams = Streams(stream_ids("a", 8))
    for s in streams.list:
        ledger.set_alive(s.id, True)
    stepped = play(streams, ledger, stamps, {}, batch_rows=64, limit=8 * 64)
    assert stepped == [8] * 64  # every iteration: all 8 envs in one forward


def test_a_restarted_k_env_actor_continues_each_envs_seqs_and_steps():
    ledger, stamps = CreditLedger(), Stamps()
    first = Streams(stream_ids("a", 2))
    for s in first.list:
        ledger.set_alive(s.id, True)
    seqs: dict[str, int] = {}
    play(first, ledger, stamps, seqs, batch_rows=10, limit=50)
    for s in first.list:
        ledger.set_alive(s.id, False)
        ledger.set_alive(s.id, True)
    again = Streams(stream_ids("a", 2))
    for msg in grants_of(ledger, stamps=stamps).values():
        again.on_credits(msg)
    assert {again.list[k].id: seq for k, seq in again.start_granted()} == seqs
    assert again.sent_steps == 50


def test_weights_are_taken_when_any_env_accepts_and_adopted_by_all():
    streams = Streams(stream_ids("a", 3))
    assert streams.accepts_weights(0)
    streams.adopt_weights(4)
    assert streams.version == 4 and not streams.accepts_weights(3)
    streams.list[1].credits.learner_gone()  # one env saw the new learner first (its credit seq restarted)
    assert streams.accepts_weights(1)
    streams.adopt_weights(1)
    assert all(s.credits.version == 1 and not s.credits.any_version for s in streams.list)


def test_a_ppo_grant_without_its_weights_waits_instead_of_stepping():
    streams = Streams(stream_ids("a", 2))
    for s in streams.list:
        streams.on_credits(wire.Credits(wire.Header(RUN, "learner", 0, 0.0), actor=s.id, granted=10,
                                        received_seq=-1, received_steps=0, min_version=3))
    streams.start_granted()
    plan = streams.plan()
    assert plan.step == [] and plan.lacks_weights
    streams.adopt_weights(3)
    assert streams.plan().step == [0, 1]


def test_a_grant_for_another_actor_is_ignored():
    streams = Streams(stream_ids("a", 2))
    msg = wire.Credits(wire.Header(RUN, "learner", 0, 0.0), actor="b-0", granted=10, received_seq=-1,
                       received_steps=0, min_version=-1)
    assert streams.on_credits(msg) is False and not streams.has_grant


@pytest.mark.parametrize("algo,aux", [("sac", "spf"), ("ppo", "raw")])
def test_the_traced_batched_policy_acts_exactly_as_the_policy_and_follows_copied_weights(algo, aux):
    import numpy as np
    import torch

    from services.actor.process import TracedPolicy
    from services.protocol.policy_sync import copy_weights
    from services.settings import AgentRecipe
    from spf_core.agent import make_policy, policy_tensors

    cfg = AgentRecipe(env="HalfCheetah-v5", algo=algo, aux=aux, preset="small").resolve()
    policy, other = make_policy(cfg, 17, 6).eval(), make_policy(cfg, 17, 6)
    traced = TracedPolicy(policy)
    for n in (16, 3):
        obs = np.random.default_rng(n).normal(size=(n, 17)).astype(np.float32)
        traced(obs)  # the first call of a batch size traces it
        if n == 3:  # new weights reach the traces (they share the policy's tensors)
            tensors = {k: v.numpy() for k, v in policy_tensors(other).items()}
            copy_weights(policy, wire.Weights(wire.Header(RUN, "learner", 0, 0.0), version=1, updates=0, env_steps=0,
                                              obs_dim=17, act_dim=6, algo=algo, aux=aux, tensors=tensors))
        torch.manual_seed(0)
        a, logp = traced(obs)
        torch.manual_seed(0)
        b, logq = policy.act(obs)
        assert a.shape == (n, 6) and np.array_equal(a, b) and np.array_equal(logp, logq)
