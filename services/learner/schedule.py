"""The learner's training schedule: when SAC updates, aux updates and PPO epochs are due. Pure, no bus.

    SAC: updates until rl_updates == (global env steps - warm-up) * utd   (the paper's 1:1), or
         one update per look when free-running
    PPO: K2 aux updates per K2 ingested steps; a PPO update once the epoch's rollout is complete
         (rollout_steps rows, or the epoch's credit all received); batches of weights more than
         `max_policy_lag` PPO updates old (or without behaviour log-probs) are dropped and counted
"""
from __future__ import annotations

from dataclasses import dataclass, field

from services.protocol import wire


@dataclass(frozen=True)
class SacSchedule:
    warmup: int
    utd: float
    free_running: bool

    def updates_due(self, env_steps: int, rl_updates: int, buffered: int) -> int:
        """RL updates owed to the received env steps (free-running: one whenever there is data)."""
        if self.free_running:
            return 1 if buffered else 0
        return int((env_steps - self.warmup) * self.utd) - rl_updates


@dataclass
class PpoSchedule:
    rollout_steps: int
    aux_interval: int
    max_policy_lag: int
    rollout: list[wire.TransitionBatch] = field(default_factory=list)
    aux_debt: int = 0             # ingested steps not yet paid for with aux updates
    stale: int = 0                # batches dropped: weights too old, or no behaviour log-probs
    version_updates: dict[int, int] = field(default_factory=dict)  # weights version -> RL updates at publication

    def published(self, version: int, rl_updates: int) -> None:
        self.version_updates[version] = rl_updates

    def policy_lag(self, version: int, rl_updates: int) -> float:
        """PPO updates since weights ``version`` were published (unknown versions are infinitely old)."""
        if version not in self.version_updates:
            return float("inf")
        return rl_updates - self.version_updates[version]

    def add(self, msg: wire.TransitionBatch, rl_updates: int) -> None:
        """A batch ingested after pre-training: into the rollout, or counted stale."""
        if msg.logp is None or self.policy_lag(msg.policy_version, rl_updates) > self.max_policy_lag:
            self.stale += 1
        else:
            self.rollout.append(msg)
        self.aux_debt += msg.n

    def aux_blocks_due(self) -> int:
        """How many blocks of ``aux_interval`` aux updates are owed now; they count as paid."""
        blocks, self.aux_debt = divmod(self.aux_debt, self.aux_interval)
        return blocks

    def rollout_complete(self, env_steps: int, limit: int, outstanding: int, epoch_start: int) -> bool:
        """A full rollout, or the epoch's whole credit received (the last, shorter epoch)."""
        rows = sum(m.n for m in self.rollout)
        return rows >= self.rollout_steps or (env_steps >= limit and outstanding == 0 and env_steps > epoch_start)

    def take_rollout(self) -> list[wire.TransitionBatch]:
        batches, self.rollout = self.rollout, []
        return batches
