"""`spf sweep status`: where each run of a sweep stands, read from its folder alone (from any shell, while the
sweep runs or after it stopped): the done markers, the checkpoints a resume continues from, the progress.json
a running sweep rewrites, and each run's code.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from services.experiments.code_identity import run_codes
from services.experiments.sweep_plan import SPEC_FILE, SweepSpec, plan, run_state, validate
from services.experiments.sweep_progress import PROGRESS_EVERY_S, PROGRESS_FILE

LIVE_STATES = ("starting", "running")  # a progress.json of a run that stopped, failed or finished says so


@dataclass
class RunStatus:
    run: str
    state: str  # done, running, resumable, new
    env_steps: int  # of the checkpoint (what a resume continues from), or the live count while running
    total: int
    updates_per_s: float | None
    eta_s: float | None
    eval_return: float | None
    eval_steps: int
    codes: list[str]
    stalled_s: float = 0.0  # a running run's learner has accepted no batch for this long (its log has the books)


def load_spec(folder: Path) -> tuple[SweepSpec, dict | None]:
    """The spec a sweep folder was started with and its code; ValueError if it is not a sweep folder."""
    try:
        raw = json.loads((folder / SPEC_FILE).read_text())
    except (OSError, ValueError) as error:
        raise ValueError(f"{folder} is not a sweep folder (no readable {SPEC_FILE}: {error})") from None
    names = SweepSpec.__dataclass_fields__
    return SweepSpec(**{k: v for k, v in raw.items() if k in names}), raw.get("code")


def sweep_status(folder: Path) -> list[RunStatus]:
    """Per planned run: done / running (progress written in the last 30 s) / resumable / new, with its numbers."""
    from spf_core.checkpoint import load_checkpoint

    spec, _ = load_spec(folder)
    totals = validate(spec)
    rows = []
    for run in plan(spec):
        run_folder, total = folder / run.run_id, totals[run.run_id]
        try:
            live = json.loads((run_folder / PROGRESS_FILE).read_text())
        except (OSError, ValueError):
            live = {}
        state = {"done": "done", "resume": "resumable", "new": "new"}[run_state(folder, run.run_id)]
        steps = total if state == "done" else 0
        if state == "resumable":
            steps = int(load_checkpoint(run_folder / "checkpoints" / "latest.pt")["extra"]["env_steps"])
        fresh = time.time() - live.get("unix_s", 0) < 3 * PROGRESS_EVERY_S
        if state != "done" and live.get("status") in LIVE_STATES and fresh:
            state, steps = "running", int(live.get("env_steps", steps))
        rate = live.get("steps_per_s") if state == "running" else None  # a stopped run's last rate is no ETA
        updates_rate = live.get("updates_per_s") if state in ("running", "done") else None
        rows.append(RunStatus(run.run_id, state, steps, total, updates_rate,
                              (total - steps) / rate if rate else (0.0 if state == "done" else None),
                              live.get("eval_return"), int(live.get("eval_steps", 0)), run_codes(run_folder),
                              float(live.get("stalled_s", 0.0)) if state == "running" else 0.0))
    return rows
