"""Every key, token and value an actor can send is refused and counted in-process; a non-finite update
is skipped, never applied, and repeated ones bring back the last checkpoint. No bus: the learner's
ingest and liveliness paths are called directly (tests/test_attacks.py does the same over Zenoh)."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from services.learner.checkpoints import recover_from_nonfinite
from services.learner.ports import LearnerPorts
from services.learner.role import Learner
from services.protocol import codec, errors, keys, messages, refusals
from services.settings import ServiceConfig
from spf_core.agent import make_agent
from spf_core.checkpoint import state_hash
from spf_core.optim import adam, step
from tests.test_core_updates import filled_buffer, small
from tests.test_services_faults import valid_batch

RUN = "refusals"
CHUNK = st.text(alphabet="ab01-_*$/#?.: ", min_size=0, max_size=12)


@pytest.fixture(scope="module")
def learner(tmp_path_factory):
    cfg = ServiceConfig(run_id=RUN, learner={"checkpoint_dir": str(tmp_path_factory.mktemp("ckpt"))},
                        agent={"env": "Pendulum-v1", "aux": "raw", "steps": 1000})
    return Learner(cfg)


def batch(sender: str, seq: int = 0, **values) -> messages.TransitionBatch:
    b = valid_batch(sender, seq, run=RUN)
    fields = {n: getattr(b, n) for n in ("obs", "act", "rew", "next_obs", "terminated", "truncated", "episode")}
    fields.update(values)
    return messages.TransitionBatch(b.header, policy_version=0, first_step=0, **fields)


@settings(max_examples=300, deadline=None)
@given(stream=st.sampled_from(["transitions", "alive/actor", "alive", "credits", "weights"]), chunk=CHUNK)
def test_any_key_or_token_is_parsed_or_refused_as_key(learner, stream, chunk):
    key = f"spf/{RUN}/{stream}/{chunk}"
    before = learner.intake.rejects.counts()["key"]
    learner.ingest(key, codec.encode(batch("1")), time.monotonic())  # never raises
    learner.intake.on_alive(key, True)
    learner.intake.apply_alive_events(time.monotonic())
    try:
        keys.parse_key(key)
        parsed = True
    except errors.WireError as error:
        assert error.kind == "key"
        parsed = False
    if not parsed:
        assert learner.intake.rejects.counts()["key"] >= before + 2  # the put and the token


@pytest.mark.parametrize("key", [f"spf/{RUN}/transitions/1-$*", f"spf/{RUN}/transitions/*", f"spf/{RUN}/transitions/**",
                                 f"spf/{RUN}/alive/actor/1-$*", f"spf/{RUN}/alive/actor/**"])
def test_wildcard_chunks_are_refused_wherever_an_id_is_read(learner, key):
    learner.intake.rejects = refusals.RejectCounter()  # the fuzz above filled the named-sender slots
    before = learner.intake.rejects.by_sender()
    learner.ingest(key, codec.encode(batch("1")), time.monotonic())
    learner.intake.on_alive(key, True)
    learner.intake.apply_alive_events(time.monotonic())
    sender = keys.sender_of_key(key)
    assert learner.intake.rejects.by_sender()[sender] == before.get(sender, 0) + 2
    assert not any("$" in a or "*" in a for a in learner.ledger.actors)


@pytest.mark.parametrize("field,value", [("rew", np.full(4, 3e38)), ("rew", np.full(4, -2e4)),
                                         ("obs", np.full((4, 3), 1e5, np.float32)),
                                         ("next_obs", np.full((4, 3), -1e5, np.float32)),
                                         ("act", np.full((4, 1), 1e3, np.float32))])
def test_finite_values_beyond_the_bounds_are_refused_before_the_replay(learner, field, value):
    before, stored = learner.intake.rejects.counts()["out_of_range"], len(learner.buffer)
    learner.intake.on_alive(keys.alive_key(RUN, "actor", "bounds"), True)
    learner.intake.apply_alive_events(time.monotonic())
    learner.ingest(keys.transitions_key(RUN, "bounds"), codec.encode(batch("bounds", **{field: value})),
                   time.monotonic())
    assert learner.intake.rejects.counts()["out_of_range"] == before + 1
    assert len(learner.buffer) == stored


def test_values_within_the_bounds_are_admitted(learner):
    stored = len(learner.buffer)
    learner.intake.on_alive(keys.alive_key(RUN, "actor", "honest"), True)
    learner.intake.apply_alive_events(time.monotonic())
    learner.ledger.grant(learner.credit_limit(time.monotonic()), time.monotonic())
    assert learner.ledger.actors["honest"].granted >= 4
    learner.ingest(keys.transitions_key(RUN, "honest"), codec.encode(batch("honest", rew=np.full(4, -16.0))),
                   time.monotonic())
    assert len(learner.buffer) == stored + 4


def test_a_non_finite_loss_or_gradient_skips_the_step_and_keeps_the_optimiser_state():
    w = torch.nn.Parameter(torch.ones(3))
    opt = adam([w], lr=0.1)
    assert step(opt, (w ** 2).sum()) == pytest.approx(3.0)  # a real step first: Adam has moments now
    moments = {k: v.clone() for k, v in opt.state[w].items()}
    weights = w.detach().clone()
    assert math.isnan(step(opt, (w * float("inf")).sum()))  # non-finite loss
    # finite loss 0, gradient 1 / (2 sqrt(0)) = inf: skipped where the gradient norm is computed (clipping)
    assert math.isnan(step(opt, torch.sqrt(w - w.detach()).sum(), max_grad_norm=0.5))
    assert torch.equal(w.detach(), weights)
    assert all(torch.equal(opt.state[w][k], v) for k, v in moments.items())


def test_a_poisoned_batch_costs_skipped_updates_not_the_weights():
    agent = make_agent(small(kind="raw", env="Pendulum-v1"), 3, 1)
    buffer = filled_buffer("Pendulum-v1", 300)
    buffer.rew[:] = 3e38  # what the learner's bounds refuse: here it reaches an update
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    metrics = agent.rl_step(buffer)
    assert math.isnan(metrics["critic_loss"])
    assert all(torch.isfinite(p).all() for p in agent.parameters())
    changed = [k for k, v in agent.state_dict().items() if k.startswith("rl.critic.") and not torch.equal(v, before[k])]
    assert changed == []


def test_repeated_non_finite_updates_restore_the_last_checkpoint(learner):
    learner.checkpoint()
    saved = state_hash(learner.agent)
    with torch.no_grad():
        for p in learner.agent.rl.actor.parameters():
            p.add_(1.0)
    assert state_hash(learner.agent) != saved
    learner.trainer.consecutive_nonfinite = learner.cfg.learner.max_nonfinite_skips - 1
    recover_from_nonfinite(learner)
    assert state_hash(learner.agent) != saved and learner.restores == 0  # not yet
    learner.trainer.consecutive_nonfinite += 1
    recover_from_nonfinite(learner)
    assert state_hash(learner.agent) == saved and learner.restores == 1
    assert learner.trainer.take_trace()[-1] == ["restore", saved]


def test_weights_that_fail_the_wire_checks_are_refused_not_fatal(learner):
    class Out:  # the outbox's stamp and weights, without a bus
        sent: list = []

        def stamp(self, stream):
            return messages.Header(RUN, "learner", 0, 0.0)

        def weights(self, msg):
            self.sent.append(msg)

    learner.ports, version = LearnerPorts(inbox=None, out=Out(), actors=None), learner.version
    with torch.no_grad():
        next(learner.agent.rl.actor.parameters()).fill_(float("nan"))
    learner.publish_weights()
    assert learner.version == version and learner.unpublishable == 1 and Out.sent == []


pytestmark = pytest.mark.quick  # sub-second unit tests: bash scripts/test.sh -m quick
