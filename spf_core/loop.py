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

from .agent import Agent, make_agent
from .buffers import ReplayBuffer
from .config import RunConfig
from .analysis import evaluate_policy
from .envs import EnvRunner, Step, clip_action, env_dims, step_columns, uniform_policy
from .runtime import apply_threads
from .schedule import Aux, Op, Pretrain, RlUpdates, Rollout, TrainingSchedule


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


@dataclass
class Collected:
    """A step as the schedule's PPO batch: one row, taken with the weights of `policy_version` PPO updates."""

    step: Step
    policy_version: int
    n: int = 1

    @property
    def logp(self) -> float:
        return self.step.logp


def store(buffer: ReplayBuffer, s: Step) -> None:
    # The env saw the clipped action; PPO keeps the raw sample only for its log-prob.
    c = step_columns([s])
    buffer.add(c["obs"], clip_action(c["act"]), c["rew"], c["next_obs"], c["terminated"], c["truncated"], c["episode"])


class LocalTrainer:
    """State of one local run; `run()` drives it to `train.total_steps`."""

    def __init__(self, cfg: RunConfig, progress: Progress | None = None):
        apply_threads(cfg.train)
        self.cfg = cfg
        self.obs_dim, self.act_dim = env_dims(cfg.train.env_id)
        self.agent = make_agent(cfg, self.obs_dim, self.act_dim)
        self.buffer = ReplayBuffer(cfg.train.replay_size, self.obs_dim, self.act_dim)
        self.runner = EnvRunner(cfg.train.env_id, cfg.train.seed)
        self.random_policy = uniform_policy(np.random.default_rng(cfg.train.seed + 1), self.act_dim)
        self.result = LocalResult(self.agent)
        self.progress = progress or (lambda info: None)
        self.metrics: dict[str, float] = {}
        self.schedule = TrainingSchedule.for_run(cfg)
        self.schedule.published(0, 0)
        self.trace: list[tuple[int, Op]] = []  # the updates done, in order, with the env steps taken by then
        self._t0 = time.perf_counter()

    def policy(self, obs: np.ndarray) -> tuple[np.ndarray, float]:
        a, logp = self.agent.act(obs)
        return a, float(logp)

    def env_step(self, act_fn) -> Step:
        s = self.runner.step(act_fn)
        self.agent.env_steps += 1
        self.agent.observe(s.obs[None])
        store(self.buffer, s)
        if s.episode_return is not None:
            self.result.episode_returns.append(s.episode_return)
            self.result.episodes.append((int(self.agent.env_steps), float(s.episode_return),
                                         int(s.episode_length or 0)))
        return s

    def maybe_evaluate(self) -> None:
        """Evaluate the agent after the updates due at this step, so that the last evaluation is of the final
        agent (what the run's checkpoint holds), as the distributed learner's is."""
        step = int(self.agent.env_steps)
        if step % self.cfg.train.eval_interval != 0 and step != self.cfg.train.total_steps:
            return
        returns = evaluate_policy(self.agent.policy, self.cfg).returns
        point = EvalPoint(step, float(np.mean(returns)), returns)
        self.result.evals.append(point)
        self.progress({"env_steps": step, "eval_return": point.mean_return, "rl_updates": int(self.agent.rl_updates),
                       "elapsed": time.perf_counter() - self._t0, **self.metrics})

    def run(self) -> LocalResult:
        self.train_due()  # without warm-up the schedule starts pre-trained
        while int(self.agent.env_steps) < self.cfg.train.total_steps:
            s = self.env_step(self.policy if self.schedule.pretrained else self.random_policy)
            if self.schedule.on_policy and self.schedule.pretrained:
                self.schedule.collected(Collected(s, int(self.agent.rl_updates)), int(self.agent.rl_updates))
            self.train_due()
            self.maybe_evaluate()
        self.result.seconds = time.perf_counter() - self._t0
        self.runner.close()
        return self.result

    def train_due(self) -> None:
        for op in self.schedule.due(int(self.agent.env_steps), int(self.agent.rl_updates), len(self.buffer),
                                    ALL_AT_ONCE):
            self.trace.append((int(self.agent.env_steps), op))
            self.do(op)

    def do(self, op: Op) -> None:
        match op:
            case Pretrain(n):
                self.metrics.update(self.agent.pretrain(self.buffer, n))
            case RlUpdates(n):
                for _ in range(n):
                    self.metrics.update(self.agent.rl_step(self.buffer))
            case Aux(n, recent):
                for _ in range(n):
                    self.metrics.update(self.agent.aux_step(self.buffer, recent=recent))
            case Rollout(batches):
                self.metrics.update(self.agent.ppo_update([rollout_segment([b.step for b in batches])]))
                self.schedule.published(int(self.agent.rl_updates), int(self.agent.rl_updates))


def rollout_segment(rows: list[Step]) -> dict[str, np.ndarray]:
    """One actor's consecutive steps as the GAE segment `Agent.ppo_update` takes."""
    columns = step_columns(rows)
    return {k: columns[k] for k in ("obs", "act", "logp", "rew", "next_obs", "terminated", "truncated")}


def run_local(cfg: RunConfig, progress: Progress | None = None) -> LocalResult:
    return LocalTrainer(cfg, progress).run()
