"""The actor role driven through fake ports: the learner's side is played by the test, which sends
credits, weights and liveliness changes through the actor's own callbacks (encoded, as Zenoh would hand
them over) and reads what the actor sent. Real Pendulum envs, no bus; the subprocess tests
(test_up_e2e, test_services_faults) check the same rules end to end over Zenoh."""
from __future__ import annotations

import numpy as np
import pytest

from services.actor.ports import ActorPorts
from services.actor.role import Actor, Wait, finish, leave
from services.protocol import codec, keys, messages
from services.settings import ServiceConfig
from spf_core.agent import policy_tensors
from tests.fake_ports import FakeActorOutbox, FakeClock

RUN = "actor-role"


class FakeLearner:
    """Grants and weights as a learner sends them: its credit messages stamped in order, like the real one."""

    def __init__(self, actor: Actor):
        self.actor, self.stamp = actor, messages.Stamper(RUN, "learner")

    def grant(self, stream: str, granted: int, received_seq: int = -1, received_steps: int = 0,
              min_version: int = -1) -> None:
        msg = messages.Credits(self.stamp(), actor=stream, granted=granted, received_seq=received_seq,
                           received_steps=received_steps, min_version=min_version)
        self.actor.on_credits(keys.credits_key(RUN, stream), codec.encode(msg))

    def weights(self, version: int, scale: float = 1.0, shapes_of=None) -> None:
        tensors = {k: v.numpy() * scale for k, v in policy_tensors(shapes_of or self.actor.policy).items()}
        cfg = self.actor.run_cfg
        msg = messages.Weights(self.stamp(), version=version, updates=0, env_steps=0, obs_dim=self.actor.obs_dim,
                           act_dim=self.actor.act_dim, algo=cfg.algo, aux=cfg.aux.kind, tensors=tensors)
        self.actor.on_weights(keys.weights_key(RUN), codec.encode(msg))


def actor_for(envs: int = 1, algo: str = "sac", batch: int = 8) -> tuple[Actor, FakeActorOutbox, FakeLearner]:
    cfg = ServiceConfig(run_id=RUN, actor={"id": "w", "envs": envs, "batch": batch},
                        agent={"env": "Pendulum-v1", "algo": algo, "aux": "raw", "steps": 10_000})
    actor, out = Actor(cfg), FakeActorOutbox()
    actor.begin(ActorPorts(out=out, clock=FakeClock()))
    return actor, out, FakeLearner(actor)


def step_until_waiting(actor: Actor, most: int = 500) -> Wait:
    for _ in range(most):
        wait = actor.step()
        if wait is not Wait.NOTHING:
            return wait
    raise AssertionError(f"still stepping after {most} steps")


def test_each_lane_steps_exactly_its_grant_and_sends_the_last_rows_short():
    actor, out, learner = actor_for(envs=2)
    learner.grant("w-0", 20)
    learner.grant("w-1", 12)
    assert step_until_waiting(actor) is Wait.CREDIT
    assert out.sizes("w-0") == [8, 8, 4] and out.seqs("w-0") == [0, 1, 2]
    assert out.sizes("w-1") == [8, 4] and out.seqs("w-1") == [0, 1]
    assert actor.env_steps == actor.sent_steps == 32
    assert [b.first_step for b in out.batches["w-0"]] == [0, 8, 16]  # rows are the lane's own env steps
    learner.grant("w-1", 20)  # more credit: the waiting lane goes on, the other stays
    assert step_until_waiting(actor) is Wait.CREDIT and out.sizes("w-1") == [8, 4, 8] and actor.env_steps == 40


def test_a_new_learner_is_recognised_and_its_counts_are_taken():
    actor, out, old = actor_for()
    old.grant("w", 8)
    old.grant("w", 16)  # (a learner repeats its grants every half second: its credit seqs run ahead)
    assert step_until_waiting(actor) is Wait.CREDIT and out.seqs("w") == [0, 1]
    new = FakeLearner(actor)  # a resumed learner: its credit seqs start again, it holds only the first batch
    new.grant("w", 24, received_seq=0, received_steps=8)
    assert step_until_waiting(actor) is Wait.CREDIT
    assert out.seqs("w") == [0, 1, 1, 2]  # continues at the new learner's seq: batch 1 is lost, not a gap
    assert actor.sent_steps == 24 and actor.env_steps == 32


def test_a_voided_grant_is_dropped_with_its_unsent_rows_and_the_lane_goes_on_at_the_learners_seq():
    actor, out, learner = actor_for()
    learner.grant("w", 100)
    for _ in range(20):
        actor.step()
    assert out.seqs("w") == [0, 1] and actor.lanes[0].buffered == 4
    # Its token went: the learner got batch 0 only, voided the grant and skipped seqs 1-14; back, 2 steps more.
    learner.grant("w", 10, received_seq=14, received_steps=8)
    assert step_until_waiting(actor) is Wait.CREDIT
    assert out.seqs("w") == [0, 1, 15] and out.sizes("w") == [8, 8, 2]  # the 4 rows of the old grant are gone
    assert out.batches["w"][-1].first_step == 20 and actor.sent_steps == 10


class AnsweringOutbox(FakeActorOutbox):
    """A learner that answers each batch before the put returns (Zenoh may run the callback first)."""

    learner: FakeLearner | None = None

    def transitions(self, msg: messages.TransitionBatch) -> None:
        super().transitions(msg)
        self.learner.grant("w", 40, received_seq=msg.header.seq, received_steps=sum(self.sizes("w")))


def test_a_grant_answering_a_batch_before_its_put_returns_is_no_void(caplog):
    actor, out, learner = actor_for()
    answering = AnsweringOutbox()
    answering.learner, actor.ports.out = learner, answering
    learner.grant("w", 40)
    with caplog.at_level("INFO", logger="spf.actor"):
        assert step_until_waiting(actor) is Wait.CREDIT
    assert answering.seqs("w") == [0, 1, 2, 3, 4] and actor.sent_steps == 40
    assert not any("the learner holds" in r.getMessage() for r in caplog.records)  # no resync, nothing dropped


def test_a_ppo_grant_is_spent_only_with_the_weights_it_names():
    actor, out, learner = actor_for(algo="ppo")
    learner.grant("w", 16, min_version=2)
    assert actor.step() is Wait.WEIGHTS and actor.env_steps == 0
    learner.weights(1)
    assert actor.step() is Wait.WEIGHTS and actor.version == 1 and actor.env_steps == 0
    learner.weights(2)
    assert step_until_waiting(actor) is Wait.CREDIT and actor.version == 2
    assert {b.policy_version for b in out.batches["w"]} == {2} and all(b.logp is not None for b in out.batches["w"])


def test_when_the_learner_goes_the_actor_pauses_with_credit_left_until_a_learner_grants():
    actor, out, learner = actor_for()
    learner.grant("w", 1000)
    for _ in range(10):
        actor.step()
    actor.on_learner_alive(keys.alive_key(RUN, *keys.LEARNER), False)
    taken = actor.env_steps
    assert actor.step() is Wait.CREDIT and actor.env_steps == taken  # the old grant is void
    FakeLearner(actor).grant("w", taken + 8, received_seq=out.seqs("w")[-1], received_steps=actor.sent_steps)
    assert step_until_waiting(actor) is Wait.CREDIT and actor.sent_steps == taken + 8


def test_weights_that_do_not_fit_the_policy_are_refused_counted_and_not_taken():
    actor, out, learner = actor_for()
    other, _, _ = actor_for(algo="ppo")  # a policy of other shapes (PPO's Gaussian head)
    learner.weights(5, shapes_of=other.policy)
    assert actor.rejects.counts()["shape"] == 1 and not actor.weights.pending
    learner.grant("w", 8)
    step_until_waiting(actor)
    assert actor.version == -1 and out.batches["w"][0].policy_version == -1
    learner.weights(6, scale=np.float32(0.5))
    actor.step()
    assert actor.version == 6


def test_the_final_metrics_count_what_was_sent():
    actor, out, learner = actor_for()
    learner.grant("w", 12)
    step_until_waiting(actor)
    finish(actor)
    assert out.metrics_sent[-1]["sent_steps"] == 12 and out.metrics_sent[-1]["env_steps"] == 12


pytestmark = pytest.mark.quick


def test_a_leave_sends_the_last_partial_batch_and_counts_as_voided_only_what_the_learner_did_not_count():
    actor, out, learner = actor_for(batch=8)
    actor.cfg.actor.leave_timeout_s = 0.0
    learner.grant("w", 100)
    for _ in range(13):  # one full batch sent, 5 rows buffered
        actor.step()
    assert out.sizes("w") == [8] and actor.lanes[0].buffered == 5
    learner.grant("w", 100, received_seq=0, received_steps=8)
    assert leave(actor) == (8, 5)  # the partial batch went out; the learner has not counted it yet
    assert out.sizes("w") == [8, 5] and out.seqs("w") == [0, 1] and actor.lanes[0].buffered == 0
    learner.grant("w", 100, received_seq=1, received_steps=13)
    assert leave(actor) == (13, 0)  # answered: all delivered, nothing more to send
    assert out.sizes("w") == [8, 5]
