"""`spf sweep status` right after a sweep stopped: a run the sweep just stopped is not running, and has no ETA."""
from __future__ import annotations

import io
import subprocess
import sys
import time

import pytest
from rich.console import Console

from services.experiments.sweep import Running, Sweep
from services.experiments.sweep_plan import SweepSpec
from services.experiments.sweep_progress import RunProgress
from services.experiments.sweep_status import sweep_status


def test_a_run_the_sweep_just_stopped_shows_stopped_not_running_with_an_eta(tmp_path):
    spec = SweepSpec(env="Pendulum-v1", algos=["sac"], auxes=["raw"], seeds=[0], steps=1000)
    sweep = Sweep(spec, tmp_path, Console(file=io.StringIO()))
    sweep.write_spec()
    (run,) = sweep.runs
    (tmp_path / run.run_id).mkdir()
    progress = RunProgress(total=1000, status="running")
    progress.record(200)
    time.sleep(0.01)
    progress.record(300)  # it was stepping until the Ctrl-C
    up = subprocess.Popen([sys.executable, "-c", "raise SystemExit(130)"])  # spf up, interrupted
    up.wait()
    sweep.stopping = True
    sweep.finish(Running(run, up, tmp_path / run.run_id / "up.log", time.monotonic()), progress)
    (row,) = sweep_status(tmp_path)
    assert row.state == "new" and row.eta_s is None  # no checkpoint yet: it starts afresh when resumed


pytestmark = pytest.mark.quick
