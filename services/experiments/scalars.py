"""Scalar rows from the metrics, episode and evaluation streams: what TensorBoard and CSV exports hold.

One ``Row`` per message: the run, a group (the service that sent it: ``learner``, ``actor-0``; or
``episodes/<actor>``, ``eval``), the global env step it belongs to, the wall time, and its named values.
TensorBoard tags are ``<group>/<name>`` (so TensorBoard groups them by service). Learner metrics and
evaluations carry the global env-step count themselves; actor metrics are stepped by the learner's
latest count seen before them (``GlobalSteps``), since actors only know their own steps. An episode is
stepped by the global env step at which it ended: ``EpisodeClock`` counts the transition batches (each
(actor, seq) once, in arrival order) and steps the episode by the batch holding its last actor-local step. Live
(`spf up --tensorboard`, which does not read transitions) it falls back to the learner's latest count.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from services.protocol import keys, messages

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


@dataclass
class EpisodeClock:
    """Steps each episode row by the global env step at which it ended, read off the transition batches.

    An actor publishes an episode when it ends and the batch holding its last step soon after, so an
    episode waits until a batch of its actor holds its last actor-local step (a restarted actor counts its
    local steps from 0 again: the batch that settles it is the next one, not a search over all of them).
    """

    received: dict[str, int] = field(default_factory=dict)  # run -> global env steps received so far
    seen: set[tuple[str, str, int]] = field(default_factory=set)  # (run, actor, seq): a batch counts once
    # (run, actor) -> first, end, global end
    last: dict[tuple[str, str], tuple[int, int, int]] = field(default_factory=dict)
    waiting: dict[tuple[str, str], list[Row]] = field(default_factory=dict)

    def batch(self, run: str, msg: messages.TransitionBatch) -> list[Row]:
        """Count one batch; returns the waiting episode rows it settles, stepped."""
        actor = msg.header.sender
        if (run, actor, msg.header.seq) in self.seen:
            return []
        self.seen.add((run, actor, msg.header.seq))
        self.received[run] = self.received.get(run, 0) + msg.n
        self.last[run, actor] = (msg.first_step, msg.first_step + msg.n, self.received[run])
        # the next batch holds a waiting episode's end, unless that batch was lost: then its fallback step
        return [self.stepped(r) or r for r in self.waiting.pop((run, actor), [])]

    def episode(self, row: Row) -> list[Row]:
        """An episode row: stepped now if its actor's last batch holds its end, else held for the next batch."""
        stepped = self.stepped(row)
        if stepped is not None:
            return [stepped]
        self.waiting.setdefault((row.run, actor_of(row)), []).append(row)
        return []

    def stepped(self, row: Row) -> Row | None:
        span = self.last.get((row.run, actor_of(row)))
        local = int(row.values["actor_env_steps"])
        if span is None or not span[0] < local <= span[1]:
            return None
        return replace(row, step=span[2] - (span[1] - local))

    def rest(self) -> list[Row]:
        """Episodes no batch settled (the run's last ones, or a lost batch's): at the learner's count then."""
        rows = [r for rs in self.waiting.values() for r in rs]
        self.waiting = {}
        return rows


def actor_of(row: Row) -> str:
    return row.group.removeprefix("episodes/")


def row_of(key: str, msg: messages.Metrics | messages.Episode | messages.Eval, steps: GlobalSteps,
           wall_s: float) -> Row | None:
    """The row of one decoded message on ``key`` (None for an evaluation without episodes)."""
    run, stream, who = keys.parse_key(key)
    if isinstance(msg, messages.Metrics):
        values = {k: float(v) for k, v in msg.values.items() if np.isfinite(v)}
        learner_steps = who == keys.LEARNER_SERVICE and "env_steps" in values
        step = steps.see(run, values["env_steps"]) if learner_steps else steps.now(run)
        return Row(run, str(who), step, wall_s, values)
    if isinstance(msg, messages.Episode):
        return Row(run, f"episodes/{who}", steps.now(run), wall_s,
                   {"return": float(msg.ret), "length": float(msg.length), "policy_version": float(msg.policy_version),
                    "actor_env_steps": float(msg.env_steps)})
    if isinstance(msg, messages.Eval):
        if not msg.returns:
            return None
        returns = np.asarray(msg.returns, np.float64)
        return Row(run, "eval", int(msg.env_steps), wall_s,
                   {"mean_return": float(returns.mean()), "std_return": float(returns.std()),
                    "min_return": float(returns.min()), "max_return": float(returns.max()),
                    "mean_length": float(np.mean(msg.lengths)) if msg.lengths else 0.0,
                    "episodes": float(len(returns)), "policy_version": float(msg.policy_version)})
    return None
