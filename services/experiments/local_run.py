"""What `spf local` leaves behind, as `spf up` does: the run's folder ``<out>/<run id>/`` with the final checkpoint
``checkpoints/latest.pt`` (the agent, without the replay buffer: a local run does not resume) and the evaluation
history ``evals.json``; with ``--tensorboard DIR``, event files in ``DIR/<run id>/`` holding the tags of `spf up
--tensorboard` (``eval/mean_return``, ``learner/<loss>``, ``learner/steps_per_s``, ``episodes/0/return``), every
scalar stepped by env steps.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from spf_core.checkpoint import save_checkpoint
from spf_core.config import RunConfig
from spf_core.loop import LocalResult

from services.protocol import keys

from .export import tensorboard_writer, write_rows
from .scalars import Row

EVALS_FILE = "evals.json"
CHECKPOINT = Path("checkpoints") / "latest.pt"  # where `spf up` keeps a run's final checkpoint, under its folder
LOCAL_ACTOR = "0"  # a local run's one env stream, named as actor 0 of `spf up`
PROGRESS_KEYS = ("env_steps", "eval_return", "rl_updates", "elapsed")  # the loop's progress info beside the metrics


def place_local_run(out: Path, run_id: str | None) -> tuple[str, Path]:
    """The run id (a fresh time-stamped one when none is given) and its folder ``<out>/<run id>/``, created.

    Raises ValueError for an invalid run id, or one whose folder already holds a run (a fresh run would replace
    its checkpoint)."""
    run_id = keys.validate_id(run_id, "run id") if run_id else time.strftime("run-%Y%m%d-%H%M%S", time.gmtime())
    base = out / run_id
    held = [p for p in [base / CHECKPOINT, base / EVALS_FILE, *sorted(base.glob("*.mcap"))] if p.exists()]
    if held:
        raise ValueError(f"run id {run_id!r} is taken: {base} holds a run ({', '.join(map(str, held))}); start "
                         f"another with a new --run-id; nothing was started")
    base.mkdir(parents=True, exist_ok=True)
    return run_id, base


def save_local_run(base: Path, cfg: RunConfig, result: LocalResult) -> Path:
    """``checkpoints/latest.pt`` (what `spf eval --checkpoint` and ``spf_core.inference.load_policy`` read) and
    ``evals.json``; returns the checkpoint's path."""
    agent = result.agent
    checkpoint = save_checkpoint(base / CHECKPOINT, agent, extra={"env_steps": int(agent.env_steps),
                                                                  "rl_updates": int(agent.rl_updates)})
    history = {"config": cfg.model_dump(mode="json"), "evals": [asdict(e) for e in result.evals]}
    (base / EVALS_FILE).write_text(json.dumps(history, indent=1))
    return checkpoint


class LocalScalars:
    """A local run's scalars to TensorBoard, written at each evaluation (the loop's progress callback): the
    evaluation, the learner's latest losses and speed, and the episodes that ended since the last one."""

    def __init__(self, logdir: Path, run_id: str, result: LocalResult):
        self.writer = tensorboard_writer(logdir)
        self.run, self.result = run_id, result
        self.episodes_written = 0

    def __call__(self, info: dict) -> None:
        step, wall = int(info["env_steps"]), time.time()
        returns = np.asarray(self.result.evals[-1].returns, np.float64)
        rows = [Row(self.run, "eval", step, wall, {"mean_return": float(returns.mean()),
                                                   "std_return": float(returns.std()),
                                                   "min_return": float(returns.min()),
                                                   "max_return": float(returns.max()),
                                                   "episodes": float(len(returns))}),
                Row(self.run, keys.LEARNER_SERVICE, step, wall,
                    {"env_steps": float(step), "rl_updates": float(info["rl_updates"]),
                     "steps_per_s": step / max(info["elapsed"], 1e-9),
                     **{k: float(v) for k, v in info.items() if k not in PROGRESS_KEYS and np.isfinite(float(v))}})]
        ended = self.result.episodes[self.episodes_written:]
        rows += [Row(self.run, f"episodes/{LOCAL_ACTOR}", end, wall, {"return": ret, "length": float(length)})
                 for end, ret, length in ended]
        self.episodes_written += len(ended)
        write_rows(self.writer, rows)
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()
