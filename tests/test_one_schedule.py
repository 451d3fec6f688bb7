"""The single-process loop and the distributed learner do the same updates, in the same order, for the
same transitions: both drive `spf_core.schedule.TrainingSchedule`; they differ only in where transitions
come from and where weights go.

The loop runs a seeded task and keeps what it did; its transitions are then fed one by one, as actor "0"'s
batches through the learner's own ingest (decode, ledger, replay), and the learner trains after each
until nothing is due, in-process, no bus. Each side's ops are expanded to single updates stamped with the
env steps received when they ran.
"""
from __future__ import annotations

import pytest

from spf_core.envs import step_columns
from spf_core.loop import LocalTrainer
from services.learner.role import Learner
from services.protocol import codec, keys, messages
from services.settings import ServiceConfig

RUN = "one-schedule"
RECIPES = {
    "sac": {"steps": 150, "overrides": {"train": {"warmup_steps": 60, "pretrain_updates": 20, "eval_interval": 10**6},
                                        "sac": {"batch_size": 16}, "aux": {"batch_size": 16}}},
    # a rollout that is no multiple of the aux block: the remainder carries over in both
    "td3": {"steps": 150, "overrides": {"train": {"warmup_steps": 60, "pretrain_updates": 20, "eval_interval": 10**6},
                                        "td3": {"batch_size": 16}, "aux": {"batch_size": 16}}},
    "ppo": {"steps": 150, "overrides": {"train": {"warmup_steps": 40, "pretrain_updates": 10, "eval_interval": 10**6},
                                        "ppo": {"rollout_steps": 48, "aux_interval": 10, "epochs": 1,
                                                "minibatch": 16}, "aux": {"batch_size": 16}}},
}


def units(trace: list[list]) -> list[tuple]:
    """Traced entries (as the wire carries them) as single updates stamped with the env steps stored by then (a
    rollout names its rows by seq)."""
    out, env_steps = [], 0
    for op in trace:
        kind = op[0]
        if kind == "ingest":
            env_steps += 1
        elif kind in ("pretrain", "sac", "td3"):
            out += [(env_steps, kind)] * op[1]
        elif kind == "aux":
            out += [(env_steps, "aux", op[2])] * op[1]
        elif kind == "ppo":
            out.append((env_steps, "ppo", [pair[1] for pair in op[1]]))
    return out


def batch(step, seq: int, version: int) -> messages.TransitionBatch:
    c = step_columns([step])
    return messages.TransitionBatch(messages.Header(RUN, "0", seq, 0.0), policy_version=version, first_step=seq,
                                obs=c["obs"], act=c["act"], rew=c["rew"], next_obs=c["next_obs"],
                                terminated=c["terminated"], truncated=c["truncated"], episode=c["episode"],
                                logp=c["logp"])


class RecordingLoop(LocalTrainer):
    """The reference loop, keeping each step it took."""

    def __init__(self, cfg):
        super().__init__(cfg)
        self.steps, self.trace = [], []

    def traced(self, ops: list[list]) -> None:
        self.trace += ops

    def env_step(self, act_fn):
        s = super().env_step(act_fn)
        self.steps.append(s)
        return s


def drive_learner(learner: Learner, steps, algo: str) -> None:
    """Feed ``steps`` (seq = step index) through ingest, training until nothing is due after each."""
    learner.ledger.set_alive("0", True)
    ppo_updates = 0
    learner.schedule.published(0, 0)  # the first weights (the learner's publish, without the bus)
    for seq, step in enumerate(steps):
        learner.ledger.grant(learner.credit_limit(1.0), 1.0)
        assert learner.ledger.actors["0"].outstanding > 0, f"no credit for step {seq}: the learner is behind"
        learner.ingest(keys.transitions_key(RUN, "0"), codec.encode(batch(step, seq, ppo_updates)), 1.0)
        while learner.train():
            if algo == "ppo" and int(learner.agent.rl_updates) > ppo_updates:
                ppo_updates = int(learner.agent.rl_updates)
                learner.schedule.published(ppo_updates, ppo_updates)


@pytest.mark.parametrize("algo", ["sac", "ppo", "td3"])
def test_the_loop_and_the_learner_do_the_same_updates_in_the_same_order(algo, tmp_path):
    cfg = ServiceConfig(run_id=RUN, agent={"env": "Pendulum-v1", "algo": algo, "aux": "spf", **RECIPES[algo]},
                        learner={"checkpoint_dir": str(tmp_path), "max_updates_per_poll": 8})
    loop = RecordingLoop(cfg.agent.resolve())
    loop.run()
    learner = Learner(cfg)
    drive_learner(learner, loop.steps, algo)
    expected = units(loop.trace)
    assert learner.env_steps == len(loop.steps) == cfg.agent.steps
    assert {u[1] for u in expected} >= ({"pretrain", algo} if algo != "ppo" else {"pretrain", "aux", "ppo"})
    assert units(learner.trainer.take_trace()) == expected
