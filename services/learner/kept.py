"""Checkpoints kept beside ``latest.pt`` (which a resume continues from, replay buffer included):

- ``best.pt``: the agent whose evaluation scored the highest mean return so far (``learner.keep_best``);
- ``step-<env steps>.pt``: the last ``learner.keep_checkpoints`` checkpoints, one per checkpoint the learner
  writes (periodic and final).

Both hold the agent and its positions, not the replay buffer (as Stable-Baselines3's checkpoints leave it
out by default): they are for acting, evaluating and comparing (`spf eval --checkpoint`, `spf_core.inference`),
and they stay small. An evaluation runs in the evaluator's thread on a copy of the policy; the agent it
evaluates is copied when the evaluation starts, so ``best.pt`` is exactly the agent of the scoring version.
"""
from __future__ import annotations

import copy
import math
import threading
from pathlib import Path
from typing import Callable

import numpy as np

import torch

from spf_core.agent import Agent
from spf_core.checkpoint import save_checkpoint

BEST = "best.pt"
STEP_PREFIX = "step-"


class BestCheckpoint:
    """Writes best.pt when an evaluation beats every earlier one (the best score is a checkpointed position)."""

    def __init__(self, folder: Path, enabled: bool):
        self.path, self.enabled = folder / BEST, enabled
        self.best = -math.inf
        self._lock = threading.Lock()  # results come from the evaluator's thread

    def candidate(self, agent: Agent, extra: dict) -> "Candidate | None":
        """A copy of ``agent`` as it is now, to keep if its evaluation turns out the best (None: not kept)."""
        if not self.enabled:
            return None
        return Candidate(self, copy.deepcopy(agent.state_dict_full()), extra)

    def offer(self, mean_return: float, state: dict, extra: dict) -> None:
        with self._lock:
            if not mean_return > self.best:
                return
            self.best = mean_return
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_suffix(".pt.tmp")
            torch.save({"agent": state, "extra": {**extra, "eval_return": mean_return}}, tmp)
            tmp.replace(self.path)  # atomic, as every checkpoint


class Candidate:
    def __init__(self, keeper: BestCheckpoint, state: dict, extra: dict):
        self.keeper, self.state, self.extra = keeper, state, extra

    def scored(self, mean_return: float) -> None:
        self.keeper.offer(mean_return, self.state, self.extra)


def keeping_the_best(publish: Callable, candidate: Candidate | None) -> Callable:
    """The evaluator's publish callback that also offers the evaluated agent to best.pt."""
    if candidate is None:
        return publish

    def publish_and_offer(at: int, version: int, returns: list[float], lengths: list[int]) -> None:
        publish(at, version, returns, lengths)
        candidate.scored(float(np.mean(returns)))

    return publish_and_offer


def keep_step_checkpoint(folder: Path, keep: int, agent: Agent, extra: dict) -> None:
    """step-<env steps>.pt of this checkpoint (no replay buffer), and only the newest ``keep`` of them."""
    if keep <= 0:
        return
    save_checkpoint(folder / f"{STEP_PREFIX}{int(extra['env_steps']):09d}.pt", agent, None, extra)
    for old in sorted(folder.glob(f"{STEP_PREFIX}*.pt"))[:-keep]:  # zero-padded: name order is step order
        old.unlink()
