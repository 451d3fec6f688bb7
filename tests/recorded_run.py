"""One small real recorded run, shared by the tests that only read a finished run (offline tools, reproduce).

`spf up` (Pendulum, SAC-SPF, small preset, two actors) is run once per test process: the modules that use
it carry ``xdist_group(SHARED_RUN_GROUP)``, so under ``pytest -n`` they run in the worker that recorded it.
"""
from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RUN = "recorded"
RUN_STEPS = 1200
SHARED_RUN_GROUP = "recorded-run"


@dataclass(frozen=True)
class RecordedRun:
    run_id: str
    mcap: Path
    checkpoint: Path


def record_run(tmp_path_factory, run_id: str, seed: int) -> RecordedRun:
    """A real ~15 s SAC-SPF run on Pendulum: recording and final checkpoint."""
    base = tmp_path_factory.mktemp("recorded-run")
    done = run_up(run_id, base, seed, RUN_STEPS)
    logs = "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-2000:]}"
                     for p in (base / run_id / "logs").glob("*.log"))
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:] + logs
    mcaps = sorted((base / run_id).glob("*.mcap"))
    checkpoint = base / run_id / "checkpoints" / "latest.pt"
    assert mcaps and checkpoint.exists(), logs
    return RecordedRun(run_id, mcaps[-1], checkpoint)


def run_up(run_id: str, base: Path, seed: int, steps: int, *extra: str) -> subprocess.CompletedProcess:
    """`spf up` with the shared run's recipe (``extra``: e.g. ``--resume`` for a later attempt of it)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPF_")}
    cmd = [sys.executable, "-m", "services.cli", "up", "--env", "Pendulum-v1", "--algo", "sac", "--aux", "spf",
           "--preset", "small", "--steps", str(steps), "--actors", "2", "--run-id", run_id, "--out", str(base),
           "--seed", str(seed), "--set", "train.warmup_steps=400", "--set", "train.eval_interval=600",
           "--set", "train.eval_episodes=1", "--set", "train.pretrain_updates=50", "--set", "sac.utd=0.5", *extra]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=180)
