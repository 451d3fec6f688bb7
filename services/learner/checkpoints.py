"""What a learner checkpoint holds beside the agent and the replay buffer: the positions that let a
resumed run go on exactly where it stopped (env steps and each actor's seq and stream, the weights
version, the schedule's clocks, the next evaluation)."""
from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING

from spf_core.checkpoint import load_checkpoint, restore, state_hash
from spf_core.trace import Restore, Resumed

from .state import LearnerState

if TYPE_CHECKING:
    from services.settings import ServiceConfig

log = logging.getLogger("spf.learner")


def checkpoint_path(cfg: "ServiceConfig") -> Path:
    """``latest.pt`` in the checkpoint folder (in the run's own subfolder with ``checkpoint_per_run``)."""
    folder = Path(cfg.learner.checkpoint_dir)
    return (folder / cfg.run_id if cfg.learner.checkpoint_per_run else folder) / "latest.pt"


def positions(learner: LearnerState) -> dict:
    return {"env_steps": learner.env_steps, "version": learner.version, **learner.schedule.position(),
            "next_eval": learner.evaluator.grid.next_at,
            "best_eval": None if learner.best.best == -math.inf else learner.best.best,  # what best.pt scored
            "actors": {a: [learner.trainer.stream(a), received, next_seq]
                       for a, (received, next_seq) in learner.ledger.actors.positions().items()}}


def resume(learner: LearnerState) -> None:
    """The agent, the replay buffer and the positions of the last checkpoint (none yet: start fresh)."""
    if not learner.ckpt_path.exists():
        log.warning("learner: --resume but no checkpoint at %s; starting fresh", learner.ckpt_path)
        return
    restore_positions(learner, restore(learner.agent, load_checkpoint(learner.ckpt_path), learner.buffer))
    learner.trainer.trace.append(Resumed(state_hash(learner.agent)))  # a reproduction of this recording stops here
    log.info("learner: resumed %s at %d env steps, %d updates, weights v%d", learner.ckpt_path, learner.env_steps,
             int(learner.agent.rl_updates), learner.version)


def restore_positions(learner: LearnerState, extra: dict) -> None:
    learner.version = int(extra["version"])
    learner.schedule.restore(extra)
    learner.evaluator.grid.next_at = int(extra["next_eval"])
    if extra.get("best_eval") is not None:  # (a checkpoint from before best.pt has none)
        learner.best.best = float(extra["best_eval"])
    books = {}
    for actor, (stream, received, next_seq) in extra["actors"].items():
        learner.trainer.streams[actor] = int(stream)
        books[actor] = (int(received), int(next_seq))
    learner.ledger.restore(int(extra["env_steps"]), books)


def recover_from_nonfinite(learner: LearnerState) -> None:
    """After max_nonfinite_skips updates in a row were skipped as non-finite, reload the last checkpoint's agent."""
    if learner.trainer.consecutive_nonfinite < learner.cfg.learner.max_nonfinite_skips:
        return
    learner.trainer.consecutive_nonfinite = 0
    if not learner.ckpt_path.exists():
        log.error("learner: %d updates in a row were non-finite and skipped; no checkpoint to restore yet",
                  learner.cfg.learner.max_nonfinite_skips)
        return
    restore(learner.agent, load_checkpoint(learner.ckpt_path))  # the agent only: the replay data stays
    learner.restores += 1
    learner.trainer.trace.append(Restore(state_hash(learner.agent)))
    log.error("learner: %d updates in a row were non-finite and skipped; restored the agent of %s (%d updates)",
              learner.cfg.learner.max_nonfinite_skips, learner.ckpt_path, int(learner.agent.rl_updates))
