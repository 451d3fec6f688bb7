"""Scalar rows from the metrics, episode and evaluation streams: what TensorBoard and CSV exports hold.

One ``Row`` per message: the run, a group (the service that sent it: ``learner``, ``actor-0``; or
``episodes/<actor>``, ``eval``), the global env step it belongs to, the wall time, and its named values.
TensorBoard tags are ``<group>/<name>`` (so TensorBoard groups them by service). Learner metrics and
evaluations carry the global env-step count themselves; actor metrics and episodes are stepped by the
learner's latest count seen before them (``GlobalSteps``), since actors only know their own steps.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.protocol import wire

SCALAR_STREAMS = ("metrics", "episodes", "eval")


@dataclass(frozen=True)
class Row:
    run: str
    group: str
    step: int
    wall_s: float
    values: dict[str, float]

    def tags(self) -> dict[str, float]:
        """``{"<group>/<name>": value}``: the TensorBoard scalars of this row."""
        return {f"{self.group}/{name}": value for name, value in self.values.items()}


@dataclass
class GlobalSteps:
    """The latest global env-step count per run, from the learner's metrics."""

    latest: dict[str, int] = field(default_factory=dict)

    def see(self, run: str, steps: float) -> int:
        self.latest[run] = max(self.latest.get(run, 0), int(steps))
        return self.latest[run]

    def now(self, run: str) -> int:
        return self.latest.get(run, 0)


def row_of(key: str, msg: wire.Metrics | wire.Episode | wire.Eval, steps: GlobalSteps, wall_s: float) -> Row | None:
    """The row of one decoded message on ``key`` (None for an evaluation without episodes)."""
    run, stream, who = wire.parse_key(key)
    if isinstance(msg, wire.Metrics):
        values = {k: float(v) for k, v in msg.values.items() if np.isfinite(v)}
        step = steps.see(run, values["env_steps"]) if who == "learner" and "env_steps" in values else steps.now(run)
        return Row(run, str(who), step, wall_s, values)
    if isinstance(msg, wire.Episode):
        return Row(run, f"episodes/{who}", steps.now(run), wall_s,
                   {"return": float(msg.ret), "length": float(msg.length), "policy_version": float(msg.policy_version),
                    "actor_env_steps": float(msg.env_steps)})
    if isinstance(msg, wire.Eval):
        if not msg.returns:
            return None
        returns = np.asarray(msg.returns, np.float64)
        return Row(run, "eval", int(msg.env_steps), wall_s,
                   {"mean_return": float(returns.mean()), "std_return": float(returns.std()),
                    "min_return": float(returns.min()), "max_return": float(returns.max()),
                    "mean_length": float(np.mean(msg.lengths)) if msg.lengths else 0.0,
                    "episodes": float(len(returns)), "policy_version": float(msg.policy_version)})
    return None
