"""The single-process reference loop: one env, one agent, no transport.

It is the paper's protocol read top to bottom, and the baseline the distributed system is
measured against. The updates are the ones `schedule.TrainingSchedule` says are due after each env
step, the same schedule the distributed learner drives: `warmup_steps` uniform-random steps,
`pretrain_updates` aux updates on them, then SAC: per env step one aux update and one SAC update (each
on its own minibatch); PPO: rollouts of `rollout_steps`, with K2 aux updates every K2 env steps while
collecting (the remainder carries over to the next rollout).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .agent import Agent
from .analysis import evaluate_policy
from .config import RunConfig
from .envs import EnvRunner, Step, env_dims, step_columns, uniform_policy
from .runtime import apply_threads
from .schedule import Rollout
from .trainer import EvalGrid, Rows, Trainer


@dataclass
class EvalPoint:
    env_steps: int
    mean_return: float
    returns: list[float]


@dataclass
class LocalResult:
    agent: Agent
    evals: list[EvalPoint] = field(default_factory=list)
    episode_returns: list[float] = field(default_factory=list)
    episodes: list[tuple[int, float, int]] = field(default_factory=list)  # (env steps at its end, return, length)
    seconds: float = 0.0


Progress = Callable[[dict], None]
ALL_AT_ONCE = 1 << 62  # a single process does every due update at once (a learner slices them to stay live)
LOCAL_ACTOR = "local"  # the trainer's name for the one env's stream


def step_rows(s: Step, policy_version: int) -> Rows:
    """One env step as the trainer's `Rows`."""
    return Rows(**step_columns([s]), policy_version=policy_version)


class LocalTrainer:
    """One env and a `Trainer`; `run()` drives it to `train.total_steps`."""

    def __init__(self, cfg: RunConfig, progress: Progress | None = None):
        apply_threads(cfg.train)
        self.cfg = cfg
        self.obs_dim, self.act_dim = env_dims(cfg.train.env_id)
        self.trainer = Trainer(cfg, self.obs_dim, self.act_dim)
        self.agent, self.schedule = self.trainer.agent, self.trainer.schedule
        self.grid = EvalGrid.for_run(cfg)
        self.runner = EnvRunner(cfg.train.env_id, cfg.train.seed)
        self.random_policy = uniform_policy(np.random.default_rng(cfg.train.seed + 1), self.act_dim)
        self.result = LocalResult(self.agent)
        self.progress = progress or (lambda info: None)
        self.schedule.published(0, 0)
        self._t0 = time.perf_counter()

    def policy(self, obs: np.ndarray) -> tuple[np.ndarray, float]:
        a, logp = self.agent.act(obs)
        return a, float(logp)

    def env_step(self, act_fn) -> Step:
        s = self.runner.step(act_fn)
        self.trainer.store(step_rows(s, self.trainer.rl_updates), LOCAL_ACTOR, self.trainer.env_steps)
        if s.episode_return is not None:
            self.result.episode_returns.append(s.episode_return)
            self.result.episodes.append((self.trainer.env_steps, float(s.episode_return), int(s.episode_length or 0)))
        return s

    def maybe_evaluate(self) -> None:
        """Evaluate the agent at the grid's points due after the updates of this step (the last is of the final
        agent, what the run's checkpoint holds), as the distributed learner does."""
        step = self.trainer.env_steps
        for at in self.grid.due(step, self.schedule.pretrained, final=step >= self.cfg.train.total_steps):
            returns = evaluate_policy(self.agent.policy, self.cfg).returns
            point = EvalPoint(at, float(np.mean(returns)), returns)
            self.result.evals.append(point)
            self.progress({"env_steps": at, "eval_return": point.mean_return, "rl_updates": self.trainer.rl_updates,
                           "elapsed": time.perf_counter() - self._t0, **self.trainer.metrics})

    def run(self) -> LocalResult:
        self.train_due()  # without warm-up the schedule starts pre-trained
        while self.trainer.env_steps < self.cfg.train.total_steps:
            self.env_step(self.policy if self.schedule.pretrained else self.random_policy)
            self.train_due()
            self.maybe_evaluate()
        self.result.seconds = time.perf_counter() - self._t0
        self.runner.close()
        return self.result

    def train_due(self) -> None:
        for op in self.trainer.due(ALL_AT_ONCE):
            self.trainer.apply(op)
            if isinstance(op, Rollout):
                self.schedule.published(self.trainer.rl_updates, self.trainer.rl_updates)
        self.traced(self.trainer.take_trace())

    def traced(self, ops: list[list]) -> None:
        """What the trainer did since the last call, as the learner records it (a local run keeps none)."""


def run_local(cfg: RunConfig, progress: Progress | None = None) -> LocalResult:
    return LocalTrainer(cfg, progress).run()
