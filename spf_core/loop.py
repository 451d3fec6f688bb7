"""The single-process reference loop: one env, one agent, no transport.

It is the paper's protocol read top to bottom, and the baseline the distributed system is
measured against. SAC: `warmup_steps` uniform-random steps, `pretrain_updates` aux updates on
them, then per env step one aux update and one SAC update (each on its own minibatch). PPO:
random warm-up and pre-training the same way (so every variant spends the same env steps), then
rollouts of `rollout_steps`, with K2 aux updates every K2 env steps while collecting.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .agent import Agent
from .buffers import ReplayBuffer
from .config import RunConfig
from .analysis import evaluate_policy
from .envs import EnvRunner, Step, clip_action, env_dims, step_columns, uniform_policy
from .runtime import apply_threads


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
    seconds: float = 0.0


Progress = Callable[[dict], None]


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
        self.agent = Agent(cfg, self.obs_dim, self.act_dim)
        self.buffer = ReplayBuffer(cfg.train.replay_size, self.obs_dim, self.act_dim)
        self.runner = EnvRunner(cfg.train.env_id, cfg.train.seed)
        self.random_policy = uniform_policy(np.random.default_rng(cfg.train.seed + 1), self.act_dim)
        self.result = LocalResult(self.agent)
        self.progress = progress or (lambda info: None)
        self.metrics: dict[str, float] = {}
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
        self.maybe_evaluate()
        return s

    def maybe_evaluate(self) -> None:
        step = int(self.agent.env_steps)
        if step % self.cfg.train.eval_interval != 0 and step != self.cfg.train.total_steps:
            return
        returns = evaluate_policy(self.agent.policy, self.cfg).returns
        point = EvalPoint(step, float(np.mean(returns)), returns)
        self.result.evals.append(point)
        self.progress({"env_steps": step, "eval_return": point.mean_return, "rl_updates": int(self.agent.rl_updates),
                       "elapsed": time.perf_counter() - self._t0, **self.metrics})

    def warmup(self) -> None:
        """Uniform-random collection, then encoder pre-training on it."""
        for _ in range(min(self.cfg.train.warmup_steps, self.cfg.train.total_steps)):
            self.env_step(self.random_policy)
        if len(self.buffer):
            self.metrics.update(self.agent.pretrain(self.buffer, self.cfg.train.pretrain_updates))

    def run_sac(self) -> None:
        debt = 0.0
        while int(self.agent.env_steps) < self.cfg.train.total_steps:
            self.env_step(self.policy)
            debt += self.cfg.sac.utd
            while debt >= 1.0:
                self.metrics.update(self.agent.sac_step(self.buffer))
                debt -= 1.0

    def run_ppo(self) -> None:
        cfg = self.cfg.ppo
        while int(self.agent.env_steps) < self.cfg.train.total_steps:
            rows: list[Step] = []
            for _ in range(min(cfg.rollout_steps, self.cfg.train.total_steps - int(self.agent.env_steps))):
                rows.append(self.env_step(self.policy))
                if len(rows) % cfg.aux_interval == 0:
                    for _ in range(cfg.aux_interval):
                        self.metrics.update(self.agent.aux_step(self.buffer, recent=len(rows)))
            self.metrics.update(self.agent.ppo_update([rollout_segment(rows)]))

    def run(self) -> LocalResult:
        self.warmup()
        self.run_sac() if self.cfg.algo == "sac" else self.run_ppo()
        self.result.seconds = time.perf_counter() - self._t0
        self.runner.close()
        return self.result


def rollout_segment(rows: list[Step]) -> dict[str, np.ndarray]:
    """One actor's consecutive steps as the GAE segment `Agent.ppo_update` takes."""
    columns = step_columns(rows)
    return {k: columns[k] for k in ("obs", "act", "logp", "rew", "next_obs", "terminated", "truncated")}


def run_local(cfg: RunConfig, progress: Progress | None = None) -> LocalResult:
    return LocalTrainer(cfg, progress).run()
