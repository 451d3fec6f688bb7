"""The one owner of a run's training state: the replay, the agent, the schedule, the env-step count, the trace.

`spf local` (`spf_core.loop`), the learner role (`services.learner.role`) and `spf reproduce`
(`services.offline.reproduce`) all drive a `Trainer`: they differ only in where transitions come from (an env
in-process, actors over the network, a recording) and who decides when to train (the schedule after each step,
the schedule sliced to keep a learner live, the recorded trace). Every change of the training state goes
through `store` or `apply` and appends a typed entry to `trace` (`spf_core.trace`), so the recorded trace and
the recorded transitions determine the final weights bit for bit.

The env-step count is the agent's `env_steps` (checkpointed with it): the steps stored, whatever sent them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import trace
from .agent import make_agent
from .buffers import ReplayBuffer
from .config import RunConfig
from .envs import clip_action
from .schedule import Aux, Op, Pretrain, RlUpdates, Rollout, TrainingSchedule

ROLLOUT_COLUMNS = ("obs", "act", "logp", "rew", "next_obs", "terminated", "truncated")


@dataclass
class Rows:
    """What the trainer stores: consecutive transitions of one actor (`spf local`'s steps; a wire
    `TransitionBatch` has these fields and is stored as it is). ``act`` is the raw sample (the env saw it clipped;
    PPO's log-prob is the raw one's); ``policy_version``: PPO updates of the weights they were taken with."""

    obs: np.ndarray
    act: np.ndarray
    rew: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    episode: np.ndarray
    logp: np.ndarray | None
    policy_version: int

    @property
    def n(self) -> int:
        return len(self.rew)


@dataclass(frozen=True)
class Collected:
    """Rows as the schedule's rollout holds them: by whom, at which seq, which digest."""

    actor: str
    seq: int
    digest: str | None
    rows: Any  # Rows

    @property
    def n(self) -> int:
        return self.rows.n

    @property
    def logp(self) -> np.ndarray | None:
        return self.rows.logp

    @property
    def policy_version(self) -> int:
        return self.rows.policy_version


class Trainer:
    def __init__(self, rc: RunConfig, obs_dim: int, act_dim: int, device: str | None = None,
                 free_running: bool = False):
        self.rc = rc
        self.agent = make_agent(rc, obs_dim, act_dim, device=device)
        self.buffer = ReplayBuffer(rc.train.replay_size, obs_dim, act_dim)
        self.schedule = TrainingSchedule.for_run(rc, free_running=free_running)
        self.streams: dict[str, int] = {}
        self.trace: list[trace.Entry] = []
        self.metrics: dict[str, float] = {}
        self.nonfinite_updates = 0  # updates with a step skipped as non-finite (spf_core.optim.step)
        self.consecutive_nonfinite = 0

    @property
    def env_steps(self) -> int:
        return int(self.agent.env_steps)

    @property
    def rl_updates(self) -> int:
        return int(self.agent.rl_updates)

    def stream(self, actor: str) -> int:
        """A stable replay stream index per actor id (keeps each actor's episodes linked)."""
        return self.streams.setdefault(actor, len(self.streams))

    def store(self, rows: Rows, actor: str, seq: int, digest: str | None = None) -> None:
        """Rows into the replay (and, after pre-training, into an on-policy family's rollout)."""
        self.buffer.add(rows.obs, clip_action(rows.act), rows.rew, rows.next_obs, rows.terminated, rows.truncated,
                        rows.episode, self.stream(actor))
        self.agent.observe(rows.obs)
        self.agent.env_steps += rows.n
        self.trace.append(trace.Ingest(actor, seq, digest))
        if self.schedule.on_policy and self.schedule.pretrained:
            self.schedule.collected(Collected(actor, seq, digest, rows), self.rl_updates)

    def due(self, max_updates: int, outstanding: int = 0) -> list[Op]:
        """The schedule's ops due now (at most ``max_updates`` updates; ``outstanding``: credit not yet received)."""
        return self.schedule.due(self.env_steps, self.rl_updates, len(self.buffer), max_updates, outstanding)

    def finished(self) -> bool:
        return self.schedule.finished(self.env_steps, self.rl_updates, len(self.buffer))

    def apply(self, op: Op) -> None:
        """Do one of the schedule's ops (a rollout's batches as `Collected`) and trace it."""
        agent = self.agent
        match op:
            case Pretrain(n):
                self.record(agent.pretrain(self.buffer, n))
            case RlUpdates(n):
                for _ in range(n):
                    self.record(agent.rl_step(self.buffer))
            case Aux(n, recent):
                for _ in range(n):
                    self.record(agent.aux_step(self.buffer, recent))
            case Rollout(batches):
                self.record(agent.ppo_update(rollout_segments(batches)))
        self.trace.append(op)

    def record(self, metrics: dict[str, float]) -> None:
        """Keep an update's metrics; a NaN loss means one of its optimiser steps was skipped as non-finite."""
        skipped = any(not math.isfinite(v) for k, v in metrics.items() if k.endswith("loss"))
        self.nonfinite_updates += skipped
        self.consecutive_nonfinite = self.consecutive_nonfinite + 1 if skipped else 0
        self.metrics.update(metrics)

    def take_trace(self) -> list[list]:
        """The entries since the last call, encoded for the wire."""
        entries, self.trace = self.trace, []
        return [trace.encode(e, self.rc.algo) for e in entries]


def rollout_segments(batches: list[Collected]) -> list[dict[str, np.ndarray]]:
    """Each actor's consecutive batches (by seq) concatenated into time-ordered GAE segments."""
    by_actor: dict[str, list[Collected]] = {}
    for b in batches:
        by_actor.setdefault(b.actor, []).append(b)
    segments = []
    for run in by_actor.values():
        run.sort(key=lambda b: b.seq)
        start = 0
        for i in range(1, len(run) + 1):
            if i == len(run) or run[i].seq != run[i - 1].seq + 1:
                rows = run[start:i]
                segments.append({c: np.concatenate([getattr(b.rows, c) for b in rows]) for c in ROLLOUT_COLUMNS})
                start = i
    return segments


@dataclass
class EvalGrid:
    """The env steps a run is evaluated at, the same for `spf local` and the learner: every `interval` steps, and
    the last step of the run (once, if it is off the grid).

    A point is due once the steps stored reach it and the updates due there are done: a point inside the
    warm-up evaluates the initial policy, one at or past it waits for pre-training, and the point at the budget
    waits for the run's end (updates still due when the last step arrives change the policy). A learner that
    lags behind its actors labels an evaluation with its grid point, not the steps received by then."""

    interval: int
    budget: int
    warmup: int
    next_at: int  # the next periodic point (checkpointed)
    last: int = -1

    @classmethod
    def for_run(cls, rc: RunConfig) -> "EvalGrid":
        t = rc.train
        return cls(t.eval_interval, t.total_steps, min(t.warmup_steps, t.total_steps), next_at=t.eval_interval)

    def due(self, env_steps: int, pretrained: bool, final: bool = False) -> list[int]:
        """The points that fall due now, in order (``final``: the run is over)."""
        points = []
        while env_steps >= self.next_at and (final or self.next_at < self.budget) and (
                pretrained or self.next_at < self.warmup):
            points.append(self.next_at)
            self.next_at += self.interval
        if final and (points[-1] if points else self.last) != env_steps:
            points.append(env_steps)
        self.last = points[-1] if points else self.last
        return points
