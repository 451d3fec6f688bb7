"""The sweep's live view of its runs: per run the env steps, steps/s, last evaluation and ETA, fed by the
learner metrics and evaluations every run publishes on the sweep's router; the table, and what outlives it.

Every PROGRESS_EVERY_S each running run's row is written to ``<run>/progress.json`` (what `spf sweep status`
reads from another shell); without a terminal the sweep also prints one plain line per running run.
"""
from __future__ import annotations

import json
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rich.table import Table

from services.launcher import format_duration
from services.protocol import codec, errors, keys, messages

PROGRESS_FILE = "progress.json"  # per run: the live table's row, rewritten every PROGRESS_EVERY_S
PROGRESS_EVERY_S = 10.0
PLAIN_PROGRESS_EVERY_S = 30.0  # without a terminal: one plain line per running run this often
SPS_WINDOW_S = 15.0


@dataclass
class RunProgress:
    total: int
    status: str = "pending"
    env_steps: int = 0
    eval_return: float | None = None
    eval_steps: int = 0
    started: float | None = None
    wall_s: float = 0.0
    note: str = ""
    updates_per_s: float = 0.0
    stalled_s: float = 0.0  # the learner's own count of seconds without an accepted batch (services/learner/stall.py)
    samples: deque = field(default_factory=lambda: deque(maxlen=256))
    # Zenoh's callback thread appends samples while the table reads them (iterating a deque that another
    # thread appends to raises "deque mutated during iteration": it ended a sweep once).
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def record(self, env_steps: int) -> None:
        with self.lock:
            self.env_steps = env_steps
            self.samples.append((time.monotonic(), env_steps))

    def sps(self) -> float | None:
        """Env steps per second over the last SPS_WINDOW_S seconds of learner metrics."""
        with self.lock:
            samples = list(self.samples)
        if len(samples) < 2:
            return None
        t1, s1 = samples[-1]
        t0, s0 = next(((t, s) for t, s in samples if t1 - t <= SPS_WINDOW_S), samples[0])
        return (s1 - s0) / (t1 - t0) if t1 > t0 and s1 > s0 else None

    def eta_s(self) -> float | None:
        rate = self.sps()
        return (self.total - self.env_steps) / rate if rate else None


class SweepBoard:
    """Every run's progress, fed by learner metrics and evaluations on the shared router."""

    def __init__(self, totals: dict[str, int]):
        self.runs = {run: RunProgress(total) for run, total in totals.items()}

    def on_message(self, key: str, payload: bytes) -> None:
        try:
            run, stream, who = keys.parse_key(key)
            progress = self.runs.get(run)
            if progress is None:
                return
            if stream == "metrics" and who == keys.LEARNER_SERVICE:
                values = codec.decode(payload, messages.Metrics, run).values
                progress.updates_per_s = float(values.get("updates_per_s", progress.updates_per_s))
                progress.stalled_s = float(values.get("stalled_s", 0.0))
                if values.get("env_steps") is not None:
                    progress.record(int(values["env_steps"]))
            elif stream == "eval":
                msg = codec.decode(payload, messages.Eval, run)
                if msg.returns:
                    progress.eval_return, progress.eval_steps = float(np.mean(msg.returns)), msg.env_steps
        except (ValueError, errors.WireError):
            pass  # the services count bad messages; the table skips them

    def eta_s(self, parallel: int) -> float | None:
        """The slowest running run's ETA, plus the pending runs' steps at the mean rate, ``parallel`` at once."""
        running = [r for r in self.runs.values() if r.status in ("running", "starting")]
        pending = [r for r in self.runs.values() if r.status == "pending"]
        if not running and not pending:  # all finished, or the rest stopped (unknown until resumed)
            return 0.0 if all(r.status in ("done", "skipped") for r in self.runs.values()) else None
        rates = [r.sps() for r in running if r.sps()]
        if not rates or len(rates) < len(running):
            return None
        return max(r.eta_s() for r in running) + sum(r.total for r in pending) / (float(np.mean(rates)) * parallel)

    def table(self, title: str, parallel: int) -> Table:
        done = sum(r.status in ("done", "skipped") for r in self.runs.values())
        t = Table(title=f"{title}: {done}/{len(self.runs)} done, ETA {format_duration(self.eta_s(parallel))}")
        for name, justify in (("run", "left"), ("status", "left"), ("env steps", "right"), ("steps/s", "right"),
                              ("eval return", "right"), ("ETA", "right")):
            t.add_column(name, justify=justify, no_wrap=True)
        for run, r in self.runs.items():
            sps = r.sps()
            running = r.status == "running"
            t.add_row(run, r.status + (f" ({r.note})" if r.note else ""),
                      f"{r.env_steps:,}/{r.total:,} {100 * r.env_steps / max(r.total, 1):3.0f}%",
                      "-" if sps is None or not running else f"{sps:.0f}",
                      "-" if r.eval_return is None else f"{r.eval_return:.1f} @{r.eval_steps:,}",
                      format_duration(r.eta_s()) if running else ("0s" if r.status in ("done", "skipped") else "-"))
        return t


def write_progress(folder: Path, progress: RunProgress) -> None:
    """The run's row to ``<run>/progress.json``, replaced whole: `spf sweep status` never reads half a file."""
    row = {"status": progress.status, "env_steps": progress.env_steps, "total": progress.total,
           "steps_per_s": progress.sps(), "updates_per_s": progress.updates_per_s, "eval_return": progress.eval_return,
           "eval_steps": progress.eval_steps, "eta_s": progress.eta_s(), "stalled_s": progress.stalled_s,
           "unix_s": time.time()}
    tmp = folder / (PROGRESS_FILE + ".tmp")
    tmp.write_text(json.dumps(row, indent=1))
    os.replace(tmp, folder / PROGRESS_FILE)


def progress_line(run_id: str, p: RunProgress) -> str:
    """``run 12,000/200,000 (6.0%) 15.2 steps/s 15.1 updates/s eval 312.4 @ 10,000 ETA 3h26m``."""
    sps = p.sps()
    evaluation = "-" if p.eval_return is None else f"{p.eval_return:.1f} @ {p.eval_steps:,}"
    return (f"{run_id} {p.env_steps:,}/{p.total:,} ({100 * p.env_steps / max(p.total, 1):.1f}%) "
            f"{'-' if sps is None else f'{sps:.1f}'} steps/s {p.updates_per_s:.1f} updates/s eval {evaluation} "
            f"ETA {format_duration(p.eta_s())}")
