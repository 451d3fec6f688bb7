"""The paper's training schedule, pure: which updates are due after the env steps taken so far.

One `TrainingSchedule` drives both the single-process loop (`spf_core.loop`) and the distributed learner
(`services.learner.process`); the two differ only in where transitions come from and where weights go.
Each asks `due(...)` after new steps arrived and carries out the ops it returns, in order:

    warm-up    `warmup` env steps of the uniform policy, no updates
    pre-train  `pretrain_updates` aux updates on the warm-up data, in slices of at most `max_updates`
               (a learner stays live through the paper's 10,000)
    replay     (SAC, TD3) RL updates until rl_updates == (env steps - warmup) * utd (the paper's 1:1), or one
               update per call when free-running; each RL update does its aux update too (Agent.rl_step)
    rollouts   (PPO) `aux_interval` aux updates per `aux_interval` steps collected, sampled from the current
               rollout; a PPO update once the epoch's rollout is complete (`rollout_steps` rows, or the
               epoch's whole credit received: the last, shorter epoch); batches collected with weights more
               than `max_policy_lag` PPO updates old, or without behaviour log-probs, are dropped and counted
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

from .config import RunConfig
from .families import family


@dataclass(frozen=True)
class Pretrain:
    n: int


@dataclass(frozen=True)
class RlUpdates:
    n: int


@dataclass(frozen=True)
class Aux:
    n: int
    recent: int | None = None  # sampled from the last `recent` rows (PPO: the current rollout); None: all


@dataclass(frozen=True)
class Rollout:
    batches: list  # the rollout's batches, in arrival order


Op = Pretrain | RlUpdates | Aux | Rollout


class Batch(Protocol):
    """What the PPO side reads of a collected batch (messages.TransitionBatch, or the loop's steps)."""

    n: int
    logp: Any
    policy_version: int


@dataclass
class TrainingSchedule:
    on_policy: bool               # spf_core.families: rollouts (PPO) or replay at the update-to-data ratio
    total_steps: int
    warmup: int
    pretrain_updates: int
    utd: float
    rollout_steps: int
    aux_interval: int
    max_policy_lag: int
    free_running: bool = False
    pretrained: bool = False
    pretrain_done: int = 0        # pre-training updates so far
    epoch_start: int = 0          # PPO: the env steps when the current rollout began
    rollout: list = field(default_factory=list)
    rollout_rows: int = 0         # PPO: the rows of `rollout` (kept, not summed: a local run adds one row a step)
    aux_debt: int = 0             # PPO: collected steps not yet paid for with aux updates
    stale: int = 0                # PPO: batches dropped (weights too old, or no behaviour log-probs)
    version_updates: dict[int, int] = field(default_factory=dict)  # weights version -> RL updates at publication

    @classmethod
    def for_run(cls, rc: RunConfig, free_running: bool = False) -> "TrainingSchedule":
        return cls(on_policy=family(rc.algo).on_policy, total_steps=rc.train.total_steps,
                   warmup=min(rc.train.warmup_steps, rc.train.total_steps), pretrain_updates=rc.train.pretrain_updates,
                   utd=rc.utd, rollout_steps=rc.ppo.rollout_steps, aux_interval=rc.ppo.aux_interval,
                   max_policy_lag=rc.ppo.max_policy_lag, free_running=free_running)

    # what is due
    def due(self, env_steps: int, rl_updates: int, buffered: int, max_updates: int, outstanding: int = 0) -> list[Op]:
        """The ops to do now, given the env steps received, the RL updates done, the replay rows and the
        credit granted but not yet received (``outstanding``; 0 in a single process)."""
        if not self.pretrained:
            return self.pretrain_due(env_steps, buffered, max_updates)
        if not self.on_policy:
            n = min(self.rl_updates_due(env_steps, rl_updates, buffered), max_updates)
            return [RlUpdates(n)] if n > 0 else []
        return self.ppo_due(env_steps, outstanding)

    def pretrain_due(self, env_steps: int, buffered: int, max_updates: int) -> list[Op]:
        if env_steps < self.warmup:
            return []
        todo = (self.pretrain_updates if buffered else 0) - self.pretrain_done
        n = min(todo, max_updates)
        self.pretrain_done += max(n, 0)
        if n == todo:
            self.pretrained = True
            self.epoch_start = env_steps
        return [Pretrain(n)] if n > 0 else []

    def rl_updates_due(self, env_steps: int, rl_updates: int, buffered: int) -> int:
        """RL updates owed to the received env steps (free-running: one whenever there is data)."""
        if self.free_running:
            return 1 if buffered else 0
        return int((env_steps - self.warmup) * self.utd) - rl_updates

    def finished(self, env_steps: int, rl_updates: int, buffered: int) -> bool:
        """The budget is received and nothing more is owed to it: the off-policy updates for its last steps, PPO's
        last rollout (free-running, nothing is owed at the end)."""
        if env_steps < self.total_steps:
            return False
        if not self.on_policy:
            return self.free_running or self.rl_updates_due(env_steps, rl_updates, buffered) <= 0
        return not self.rollout

    def ppo_due(self, env_steps: int, outstanding: int) -> list[Op]:
        blocks, self.aux_debt = divmod(self.aux_debt, self.aux_interval)
        ops: list[Op] = [Aux(self.aux_interval, env_steps - self.epoch_start) for _ in range(blocks)]
        if self.rollout_complete(env_steps, outstanding):
            if self.rollout:
                ops.append(Rollout(self.rollout))
            self.rollout, self.rollout_rows = [], 0
            self.epoch_start = env_steps
        return ops

    def epoch_limit(self) -> int:
        """PPO: the most global env steps this epoch's rollout may reach."""
        return min(self.epoch_start + self.rollout_steps, self.total_steps)

    def rollout_complete(self, env_steps: int, outstanding: int) -> bool:
        """A full rollout, or the epoch's whole credit received (the last, shorter epoch)."""
        return self.rollout_rows >= self.rollout_steps or (
            env_steps >= self.epoch_limit() and outstanding == 0 and env_steps > self.epoch_start)

    # PPO's rollout
    def collected(self, batch: Batch, rl_updates: int) -> None:
        """A PPO batch received after pre-training: into the rollout, or counted stale."""
        if batch.logp is None or self.policy_lag(batch.policy_version, rl_updates) > self.max_policy_lag:
            self.stale += 1
        else:
            self.rollout.append(batch)
            self.rollout_rows += batch.n
        self.aux_debt += batch.n

    def published(self, version: int, rl_updates: int) -> None:
        """Weights ``version`` went out after ``rl_updates``; versions already too old to train on are forgotten
        (an unknown version counts as too old), so the table stays as small as the versions still young enough."""
        self.version_updates[version] = rl_updates
        self.version_updates = {v: u for v, u in self.version_updates.items()
                                if rl_updates - u <= self.max_policy_lag}

    def policy_lag(self, version: int, rl_updates: int) -> float:
        """PPO updates since weights ``version`` were published (unknown versions are infinitely old)."""
        if version not in self.version_updates:
            return float("inf")
        return rl_updates - self.version_updates[version]

    # checkpoints
    def position(self) -> dict[str, int | bool]:
        return {"pretrained": self.pretrained, "pretrain_done": self.pretrain_done, "epoch_start": self.epoch_start}

    def restore(self, extra: dict) -> None:
        self.pretrained, self.epoch_start = bool(extra["pretrained"]), int(extra["epoch_start"])
        self.pretrain_done = int(extra.get("pretrain_done", 0))
