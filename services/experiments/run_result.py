"""One run as a sweep report reads it: its evaluations on its grid, its score and what its curve misses."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FINAL_EVALS = 3  # a run's final return: the mean of its last 3 scheduled evaluations (each over train.eval_episodes)


@dataclass
class EvalPoint:
    env_steps: int
    policy_version: int
    mean_return: float
    min_return: float
    max_return: float
    episodes: int


@dataclass
class RunResult:
    run: str
    env_id: str
    variant: str
    seed: int
    files: list[Path]
    evals: list[EvalPoint]
    wall_s: float | None  # None: unknown (a run read back from a report that did not have it)
    codes: list[str] = field(default_factory=list)  # the code of each attempt (sweep runs); two or more: mixed
    finished: bool = True  # False: a sweep run without its done marker (still running or to be resumed)
    eval_interval: int | None = None  # the run's evaluation grid (None: unknown, every evaluation is scheduled)
    total_steps: int | None = None  # the run's step budget (None: unknown, a run read back from a report)

    @property
    def final(self) -> EvalPoint | None:
        return self.evals[-1] if self.evals else None

    @property
    def scheduled(self) -> list[EvalPoint]:
        """The evaluations on the run's grid, and its last one (the final evaluation at the budget)."""
        last = len(self.evals) - 1
        return [p for i, p in enumerate(self.evals)
                if self.eval_interval is None or p.env_steps % self.eval_interval == 0 or i == last]

    @property
    def missing_scheduled(self) -> list[int]:
        """The grid's env steps (every eval_interval up to the last evaluation) its curve has no evaluation at
        (a lost recording's stretch); none where the grid is unknown."""
        if self.eval_interval is None or not self.evals:
            return []
        have = {p.env_steps for p in self.evals}
        return [s for s in range(self.eval_interval, self.evals[-1].env_steps + 1, self.eval_interval) if s not in have]

    @property
    def final_return(self) -> float | None:
        """The run's score: the mean of its last FINAL_EVALS scheduled evaluations' mean returns (fewer if it
        has fewer)."""
        return float(np.mean([p.mean_return for p in self.scheduled[-FINAL_EVALS:]])) if self.evals else None

    @property
    def mean_over_run(self) -> float | None:
        """How fast the run learned: the area under its scheduled evaluations' curve (trapezoids over env steps,
        so a missing evaluation is interpolated) over the steps it spans, i.e. its mean return along the run."""
        points = self.scheduled
        if not points:
            return None
        steps, returns = np.array([p.env_steps for p in points], float), np.array([p.mean_return for p in points])
        span = steps[-1] - steps[0]
        return float(returns[0] if span == 0 else np.sum((returns[1:] + returns[:-1]) / 2 * np.diff(steps)) / span)
