"""The learner role driven through fake ports (tests/fake_ports.py): ingest -> ledger -> train -> grant ->
publish, in-process, on a clock the test turns. Honest actors here send what their latest grant allows,
as real ones do; the subprocess tests (test_up_e2e, test_services_faults, test_attacks) check the same
rules end to end over Zenoh."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from services.learner.role import Learner
from services.protocol import codec, keys, messages
from services.protocol.policy_sync import load_weights
from services.settings import ServiceConfig
from spf_core.agent import make_policy
from spf_core.analysis import agent_from_checkpoint
from spf_core.checkpoint import load_checkpoint
from spf_core.inference import load_policy
from tests.fake_ports import FakeWorld, rows

RUN = "role"
QUIET = {"eval_interval": 10**6}  # no evaluation inside a test's steps (finish() still evaluates at the end)


class HonestActor:
    """Sends what its latest grant allows, ``batch`` rows at a time, with the newest weights it saw."""

    def __init__(self, world: FakeWorld, learner: Learner, actor: str, batch: int = 8, ppo: bool = False):
        self.world, self.learner, self.id, self.batch, self.ppo = world, learner, actor, batch, ppo
        self.seq = self.sent = 0

    def join(self) -> None:
        self.learner.intake.on_alive(keys.alive_key(RUN, keys.ACTOR_ROLE, self.id), True)

    def leave(self) -> None:
        self.learner.intake.on_alive(keys.alive_key(RUN, keys.ACTOR_ROLE, self.id), False)

    def act(self) -> None:
        grant, version = self.world.out.grants.get(self.id), self.world.out.version
        if grant is None or version < grant.min_version:
            return
        n = min(grant.granted - self.sent, self.batch)
        if n > 0:
            self.send(n, version)

    def send(self, n: int, version: int = 0) -> None:
        batch = rows(RUN, self.id, self.seq, n, first_step=self.sent, version=version, logp=self.ppo)
        self.world.inbox.put(keys.transitions_key(RUN, self.id), codec.encode(batch))
        self.seq, self.sent = self.seq + 1, self.sent + n


def learner_for(tmp_path, algo: str = "sac", steps: int = 300, learner: dict | None = None, **overrides) -> Learner:
    overrides.setdefault("train", {})
    overrides["train"] = {**QUIET, **overrides["train"]}
    cfg = ServiceConfig(run_id=RUN, learner={"checkpoint_dir": str(tmp_path), **(learner or {})},
                        agent={"env": "Pendulum-v1", "algo": algo, "aux": "raw", "steps": steps,
                               "overrides": overrides})
    return Learner(cfg)


def begin(tmp_path, **kwargs) -> tuple[Learner, FakeWorld]:
    learner = learner_for(tmp_path, **kwargs)
    world = FakeWorld(RUN)
    learner.begin(world.ports)
    return learner, world


def drive(learner: Learner, world: FakeWorld, actors: list[HonestActor], max_loops: int = 3000) -> int:
    """Loop passes until the learner is done (or ``max_loops``); 10 ms of fake time each."""
    for loop in range(max_loops):
        if learner.done:
            return loop
        learner.step()
        for actor in actors:
            actor.act()
        world.clock.t += 0.01
    return max_loops


SAC = {"train": {"warmup_steps": 60, "pretrain_updates": 0}, "sac": {"batch_size": 16, "utd": 0.25}}


def test_three_actors_take_exactly_the_budget_between_them(tmp_path):
    learner, world = begin(tmp_path, steps=300, **SAC)
    actors = [HonestActor(world, learner, a) for a in ("a", "b", "c")]
    for actor in actors:
        actor.join()
    assert drive(learner, world, actors) < 3000, "the run did not finish"
    assert learner.env_steps == sum(a.sent for a in actors) == 300
    assert learner.ledger.over_credit == 0 and learner.ledger.gaps == 0
    assert int(learner.agent.rl_updates) == (300 - 60) // 4  # the update-to-data ratio after the warm-up
    assert all(a.sent >= 60 for a in actors), [a.sent for a in actors]  # equal splits, not first come
    assert [learner.ledger.actors[a.id].received for a in actors] == [a.sent for a in actors]
    world.clock.t += 1.1
    learner.step()
    assert world.out.metrics_sent[-1]["actors_alive"] == 3 and world.out.metrics_sent[-1]["env_steps"] == 300


def test_a_dead_actors_unused_credit_goes_to_the_living(tmp_path):
    # no lease lapses in this test's few seconds: only the death can free the dead actor's grant
    learner, world = begin(tmp_path, steps=200, learner={"lease_s": 1e6}, **SAC)
    dying, living = HonestActor(world, learner, "dying"), HonestActor(world, learner, "living")
    dying.join(), living.join()
    learner.step()
    held = world.out.grants["dying"].granted
    dying.send(8)
    learner.step()
    dying.leave()
    assert held > 8, "the dying actor should hold unused credit when it goes"
    assert drive(learner, world, [living]) < 3000, "the living actor never got the dead one's credit"
    assert learner.env_steps == 200 and living.sent == 200 - 8
    assert learner.ledger.actors["dying"].granted == 8


def test_a_ppo_epoch_is_assembled_from_two_actors_with_the_epochs_weights(tmp_path):
    # first grants below the rollout's half, so the epoch's pace limit, not the new-id allowance, binds
    learner, world = begin(tmp_path, algo="ppo", steps=128, learner={"first_grant": 16},
                           train={"warmup_steps": 0, "pretrain_updates": 0},
                           ppo={"rollout_steps": 64, "epochs": 1, "minibatch": 16})
    actors = [HonestActor(world, learner, a, ppo=True) for a in ("a", "b")]
    for actor in actors:
        actor.join()
    assert drive(learner, world, actors) < 3000, "the run did not finish"
    epochs = [sorted(batch[:2] for batch in op[1]) for op in world.out.trace_ops if op[0] == "ppo"]  # (actor, seq)
    assert epochs == [[[a, seq] for a in ("a", "b") for seq in seqs] for seqs in (range(4), range(4, 8))]
    assert learner.env_steps == 128 and learner.schedule.stale == 0
    assert [w.version for w in world.out.weights_sent] == [1, 2, 3]  # pre-training done, after each epoch
    assert {g.min_version for g in world.out.grant_log} == {1, 2}  # each epoch's credit needs that epoch's weights


def test_a_batch_beyond_its_credit_is_refused_counted_and_the_next_one_taken(tmp_path):
    learner, world = begin(tmp_path, **SAC)
    actor = HonestActor(world, learner, "greedy")
    actor.join()
    learner.step()
    granted = world.out.grants["greedy"].granted
    actor.send(granted + 1)
    world.clock.t += 1.1  # a metrics message is due
    learner.step()
    assert learner.env_steps == 0 and len(learner.buffer) == 0
    assert learner.ledger.over_credit == 1 and world.out.metrics_sent[-1]["over_credit"] == 1
    actor.seq, actor.sent = 0, 0  # a refused batch does not move the expected seq
    actor.send(granted)
    learner.step()
    assert learner.env_steps == granted == len(learner.buffer)


def test_a_stop_on_control_finishes_the_run_off_the_evaluation_grid(tmp_path):
    learner = learner_for(tmp_path, **SAC)
    world = FakeWorld(RUN)
    stop = messages.Control(messages.Stamper(RUN, "operator")(), command="stop", reason="test")
    learner.on_control(keys.control_key(RUN), codec.encode(stop))
    assert learner.run(world.ports) == 0
    assert world.out.stops == ["interrupted"] and world.out.evals == []
    assert world.out.trace_ops[-1][0] == "final" and world.out.config is not None
    assert learner.ckpt_path.exists() and learner.ckpt_path.is_relative_to(tmp_path)


def finished_run(tmp_path, eval_interval: int, learner: dict) -> tuple[Learner, FakeWorld]:
    """A 300-step SAC run of two honest actors, evaluated every ``eval_interval`` steps, driven to its end."""
    learner, world = begin(tmp_path, steps=300, learner=learner,
                           train={"warmup_steps": 60, "pretrain_updates": 0, "eval_interval": eval_interval,
                                  "eval_episodes": 1}, sac={"batch_size": 16, "utd": 0.25})
    actors = [HonestActor(world, learner, a) for a in ("a", "b")]
    for actor in actors:
        actor.join()
    assert drive(learner, world, actors) < 3000, "the run did not finish"
    learner.finish()
    return learner, world


def test_the_last_evaluation_is_of_the_final_weights_the_checkpoint_holds(tmp_path):
    # one update per pass, so the updates trail the env steps: the budget is reached with updates still due
    learner, world = finished_run(tmp_path, eval_interval=150, learner={"max_updates_per_poll": 1})
    at, version = world.out.evals[-1][:2]
    saved = load_checkpoint(learner.ckpt_path)
    assert [e[0] for e in world.out.evals] == [150, 300]  # the end is evaluated once, on the grid point
    assert at == 300 and version == world.out.version == saved["extra"]["version"] == learner.version
    assert int(learner.agent.rl_updates) == (300 - 60) // 4  # every due update was done before the end
    evaluated = make_policy(learner.rc, 3, 1)
    load_weights(evaluated, world.out.weights_sent[-1], 3, 1)
    for name, tensor in learner.agent.policy.state_dict().items():  # the evaluated version is the final policy
        assert torch.equal(evaluated.state_dict()[name], tensor), name


def test_best_pt_is_the_agent_of_the_best_evaluation_and_only_the_newest_step_checkpoints_stay(tmp_path):
    learner, world = finished_run(tmp_path, eval_interval=60, learner={"keep_checkpoints": 2, "checkpoint_every": 10})
    at, version, returns, _ = max(world.out.evals, key=lambda e: np.mean(e[2]))  # the first of the best
    folder = learner.ckpt_path.parent
    saved = load_checkpoint(folder / "best.pt")["extra"]
    assert len(world.out.evals) == 5 and saved["eval_return"] == np.mean(returns) and saved["version"] == version
    assert load_checkpoint(learner.ckpt_path)["extra"]["best_eval"] == saved["eval_return"]  # a resume goes on from it
    best, _ = agent_from_checkpoint(folder / "best.pt")
    evaluated = make_policy(learner.rc, 3, 1)
    load_weights(evaluated, next(w for w in world.out.weights_sent if w.version == version), 3, 1)
    for name, tensor in evaluated.state_dict().items():  # best.pt holds the agent of the version that scored
        assert torch.equal(best.policy.state_dict()[name], tensor), name
    assert load_policy(folder / "best.pt").act(np.zeros(3, np.float32)).shape == (1,)
    steps = sorted(folder.glob("step-*.pt"))
    assert [p.name for p in steps][-1] == "step-000000300.pt" and len(steps) == 2
    assert "replay" not in torch.load(steps[-1], weights_only=True)  # small: the agent and its positions


pytestmark = pytest.mark.quick
