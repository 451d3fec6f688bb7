"""The learner's training state and the operations it is changed by, each one traced.

`TrainingCore` is shared by the online learner (which decides *when* to do what, from credits,
clocks and arrivals) and by `spf reproduce` (which replays the recorded decisions). Every
state change goes through one of its methods and appends an op to `trace`, so the recorded
trace plus the recorded transitions determine the final weights bit for bit (same machine,
same torch build and thread count).
"""
from __future__ import annotations

import hashlib
import math

import numpy as np

from spf_core.agent import make_agent
from spf_core.buffers import ReplayBuffer
from spf_core.config import RunConfig
from spf_core.envs import clip_action
from spf_core.schedule import Aux, Op, Pretrain, RlUpdates, Rollout
from services.protocol import messages


class TrainingCore:
    def __init__(self, rc: RunConfig, obs_dim: int, act_dim: int, device: str | None = None):
        self.rc = rc
        self.agent = make_agent(rc, obs_dim, act_dim, device=device)
        self.buffer = ReplayBuffer(rc.train.replay_size, obs_dim, act_dim)
        self.streams: dict[str, int] = {}
        self.trace: list[list] = []
        self.metrics: dict[str, float] = {}
        self.nonfinite_updates = 0  # updates with a step skipped as non-finite (spf_core.optim.step)
        self.consecutive_nonfinite = 0

    def stream(self, actor: str) -> int:
        """A stable replay stream index per actor id (keeps each actor's episodes linked)."""
        return self.streams.setdefault(actor, len(self.streams))

    def store(self, msg: messages.TransitionBatch) -> None:
        actor = msg.header.sender
        act = clip_action(msg.act)  # the env saw the clipped action; PPO keeps the raw one for logp
        self.buffer.add(msg.obs, act, msg.rew, msg.next_obs, msg.terminated, msg.truncated, msg.episode,
                        self.stream(actor))
        self.agent.observe(msg.obs)
        self.agent.env_steps += msg.n
        self.trace.append(["ingest", actor, msg.header.seq, batch_digest(msg)])

    def apply(self, op: Op) -> None:
        """Do one of the schedule's ops."""
        match op:
            case Pretrain(n):
                self.pretrain(n)
            case RlUpdates(n):
                self.rl(n)
            case Aux(n, recent):
                self.aux(n, recent=recent)
            case Rollout(batches):
                self.ppo(batches)

    def pretrain(self, n: int | None = None) -> None:
        """`n` aux updates on the warm-up data (default: the config's, none without warm-up data)."""
        if n is None:
            n = self.rc.train.pretrain_updates if len(self.buffer) else 0
        self.record(self.agent.pretrain(self.buffer, n))
        self.trace.append(["pretrain", n])

    def rl(self, n: int) -> None:
        for _ in range(n):
            self.record(self.agent.rl_step(self.buffer))
        self.trace.append([self.rc.algo, n])  # the off-policy family's name (spf_core.families)

    def aux(self, n: int, recent: int | None = None) -> None:
        """`n` aux updates; PPO samples them from the `recent` rows of its current rollout."""
        for _ in range(n):
            self.record(self.agent.aux_step(self.buffer, recent))
        self.trace.append(["aux", n] if recent is None else ["aux", n, recent])

    def ppo(self, batches: list[messages.TransitionBatch]) -> None:
        self.record(self.agent.ppo_update(rollout_segments(batches)))
        self.trace.append([self.rc.algo, [[m.header.sender, m.header.seq, batch_digest(m)] for m in batches]])

    def record(self, metrics: dict[str, float]) -> None:
        """Keep an update's metrics; a NaN loss means one of its optimiser steps was skipped as non-finite."""
        skipped = any(not math.isfinite(v) for k, v in metrics.items() if k.endswith("loss"))
        self.nonfinite_updates += skipped
        self.consecutive_nonfinite = self.consecutive_nonfinite + 1 if skipped else 0
        self.metrics.update(metrics)

    def take_trace(self) -> list[list]:
        ops, self.trace = self.trace, []
        return ops


def batch_digest(msg: messages.TransitionBatch) -> str:
    """A short hash of what a batch holds (header and every field), for the trace: several batches may arrive at
    one arrival key and seq (a refused one moves no seq), and the trace names the one that was taken."""
    h = hashlib.blake2b(digest_size=8)
    h.update(f"{msg.header.sender}/{msg.header.seq}/{msg.header.t!r}/{msg.policy_version}/{msg.first_step}".encode())
    for name in ("obs", "act", "rew", "next_obs", "terminated", "truncated", "episode", "logp"):
        values = getattr(msg, name)
        if values is not None:
            h.update(f"{name}{values.dtype.str}{values.shape}".encode())
            h.update(np.ascontiguousarray(values).tobytes())
    return h.hexdigest()


def rollout_segments(batches: list[messages.TransitionBatch]) -> list[dict[str, np.ndarray]]:
    """Concatenate each actor's consecutive batches (by seq) into time-ordered GAE segments."""
    by_actor: dict[str, list[messages.TransitionBatch]] = {}
    for m in batches:
        by_actor.setdefault(m.header.sender, []).append(m)
    segments = []
    for msgs in by_actor.values():
        msgs.sort(key=lambda m: m.header.seq)
        run: list[messages.TransitionBatch] = []
        for m in msgs:
            if run and m.header.seq != run[-1].header.seq + 1:
                segments.append(_concat(run))
                run = []
            run.append(m)
        segments.append(_concat(run))
    return segments


def _concat(msgs: list[messages.TransitionBatch]) -> dict[str, np.ndarray]:
    names = ("obs", "act", "logp", "rew", "next_obs", "terminated", "truncated")
    return {n: np.concatenate([getattr(m, n) for m in msgs]) for n in names}
