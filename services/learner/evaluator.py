"""The learner's evaluations: deterministic episodes of a published policy, in a background thread.

One evaluation runs at a time, in order of the env steps at which they fell due: the points of
`spf_core.trainer.EvalGrid`, the grid `spf local` evaluates on. After pre-training the loop publishes weights
first and hands their copy here, so the evaluated policy is exactly the recorded weights of that version; a
point inside the warm-up evaluates the initial policy (weights version 0, never sent: the actors keep their
uniform warm-up policy).
The thread only touches this object's own results (under its lock), never the learner's state.
"""
from __future__ import annotations

import threading
from typing import Callable

import numpy as np

from spf_core.agent import Policy, make_policy
from spf_core.analysis import evaluate_policy
from spf_core.config import RunConfig
from spf_core.trainer import EvalGrid

Publish = Callable[[int, int, list[float], list[int]], None]  # (at env steps, version, returns, lengths)


class Evaluator:
    def __init__(self, rc: RunConfig, obs_dim: int, act_dim: int):
        self.rc, self.obs_dim, self.act_dim = rc, obs_dim, act_dim
        self.grid = EvalGrid.for_run(rc)  # its next_at is checkpointed
        self._queue: list[int] = []
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._evals = 0
        self._last_return: float | None = None

    def schedule(self, env_steps: int, pretrained: bool, final: bool = False) -> None:
        """Queue the grid's evaluations due at ``env_steps`` (``final``: the run is over)."""
        self._queue += self.grid.due(env_steps, pretrained, final)

    @property
    def ready(self) -> bool:
        """An evaluation is queued and none is running."""
        return bool(self._queue) and not self.running

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def pending(self) -> bool:
        return bool(self._queue) or self.running

    def start(self, source: Policy, version: int, publish: Publish) -> None:
        """Evaluate a copy of ``source`` (weights ``version``) for the oldest queued point, in a thread."""
        at = self._queue.pop(0)
        policy = make_policy(self.rc, self.obs_dim, self.act_dim)  # (its init draws nothing the agent trains with)
        policy.load_state_dict(source.state_dict())
        self._thread = threading.Thread(target=self._run, args=(policy, version, at, publish), daemon=True,
                                        name="evaluator")
        self._thread.start()

    def _run(self, policy: Policy, version: int, at: int, publish: Publish) -> None:
        summary = evaluate_policy(policy, self.rc)
        with self._lock:
            self._evals += 1
            self._last_return = float(np.mean(summary.returns))
        publish(at, version, summary.returns, summary.lengths)

    def join(self) -> None:
        if self._thread is not None:
            self._thread.join()

    def metrics(self) -> dict[str, float]:
        """``eval_return`` of the latest finished evaluation (nothing before the first)."""
        with self._lock:
            return {} if self._last_return is None else {"eval_return": self._last_return}

    @property
    def evals(self) -> int:
        """Evaluations finished so far."""
        with self._lock:
            return self._evals
