"""`spf sweep plan`: a sweep's runs as one `spf up` line each, for a SLURM job array or any batch system. The lines
start exactly the configs the sweep would run, and a line run by a shell makes a run folder `spf sweep report` reads."""
from __future__ import annotations

import csv
import os
import shlex
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from services.cli import app
from services.experiments.sweep_plan import SPEC_FILE, SweepSpec, parse_grid, plan, recipe
from services.experiments.sweep_report import EvalPoint, RunResult, mark_finished
from services.settings import load_settings
from tests.recorded_run import REPO

SWEEP = ["--env", "Pendulum-v1", "--aux", "raw,spf+mse", "--seeds", "0,3", "--steps", "300", "--actors", "1",
         "--grid", "sac.utd=0.25,0.5", "--set", "encoder.block=mlp", "--checkpoint-every", "100"]
SPEC = SweepSpec(env="Pendulum-v1", algos=["sac"], auxes=["raw", "spf+mse"], seeds=[0, 3], steps=300, actors=1,
                 sets=["encoder.block=mlp"], checkpoint_every=100, grid=parse_grid(["sac.utd=0.25,0.5"]))
TINY = ["--set", "train.warmup_steps=100", "--set", "train.eval_interval=150", "--set", "train.eval_episodes=1"]


def started_config(line: str, monkeypatch):
    """What `spf up` would start from one line: its SPF_* assignments and flags through the real command,
    stopped before the topology starts."""
    import services.cli.up as up

    words = shlex.split(line)
    assignments = dict(w.split("=", 1) for w in words[:next(i for i, w in enumerate(words) if "=" not in w)])
    args = words[len(assignments):]
    assert args[:2] == ["spf", "up"], line
    started = {}
    monkeypatch.setattr(up, "run_topology", lambda cfg, base, actors, *rest: started.update(cfg=cfg, base=base,
                                                                                             actors=actors) or 0)
    result = CliRunner().invoke(app, args[1:], env=assignments)
    assert result.exit_code == 0, result.output
    return started


@pytest.mark.quick
def test_the_lines_start_the_runs_of_the_sweeps_plan(tmp_path, monkeypatch):
    for name in [k for k in os.environ if k.startswith("SPF_")]:
        monkeypatch.delenv(name)
    monkeypatch.chdir(tmp_path)  # the lines' runs folder, runs/<name>, is relative: where the job runs
    commands = tmp_path / "commands.txt"
    result = CliRunner().invoke(app, ["sweep", "plan", *SWEEP, "--name", "pend", "-o", str(commands)])
    assert result.exit_code == 0, result.output
    lines = commands.read_text().splitlines()
    runs = plan(SPEC)
    assert len(lines) == len(runs) == 8
    for line, run in zip(lines, runs):
        started = started_config(line, monkeypatch)
        want = load_settings(None, recipe(SPEC, run))  # what `spf sweep` gives this run's spf up --config
        assert started["cfg"].run_id == run.run_id and started["cfg"].agent == want.agent, line
        assert started["cfg"].agent.variant_fields == ["sac.utd"] and started["actors"] == 1
        assert started["cfg"].learner.checkpoint_every == 100
        assert started["base"].resolve() == (tmp_path / "runs" / "pend" / run.run_id).resolve()


@pytest.mark.slow
def test_a_line_run_by_a_shell_makes_a_run_the_report_reads(tmp_path):
    out = subprocess.run([sys.executable, "-m", "services.cli", "sweep", "plan", "--env", "Pendulum-v1", "--aux", "raw",
                          "--seeds", "0", "--steps", "300", "--actors", "1", "--grid", "sac.utd=0.5,1", *TINY,
                          "--runs", str(tmp_path / "node-a"), "-o", str(tmp_path / "commands.txt")],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 0, out.stderr[-2000:]
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPF_")}
    bin_dir = tmp_path / "bin"  # `spf` on PATH, as an installed spf is, running this checkout
    bin_dir.mkdir()
    (bin_dir / "spf").write_text(f'#!/bin/sh\nexec {shlex.quote(sys.executable)} -m services.cli "$@"\n')
    (bin_dir / "spf").chmod(0o755)
    job = 'sed -n "${SLURM_ARRAY_TASK_ID}p" commands.txt | bash'  # the job of docs/experiments.md's array
    done = subprocess.run(["bash", "-c", job], capture_output=True, text=True, timeout=240, cwd=tmp_path,
                          env={**env, "SLURM_ARRAY_TASK_ID": "1", "PYTHONPATH": str(REPO),
                               "PATH": f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"})
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    report = subprocess.run([sys.executable, "-m", "services.cli", "sweep", "report", str(tmp_path / "node-a"), "-o",
                             str(tmp_path / "report")], capture_output=True, text=True, timeout=120, cwd=REPO, env=env)
    assert report.returncode == 0, report.stdout[-2000:] + report.stderr[-2000:]
    with open(tmp_path / "report" / "runs.csv") as f:
        (row,) = csv.DictReader(f)
    assert (row["run"], row["variant"], row["seed"]) == ("Pendulum-v1-sac-raw-sac-utd-0-5-s0",
                                                         "SAC-RAW (sac.utd=0.5)", "0")


@pytest.mark.quick
def test_in_a_folder_of_spf_up_runs_a_run_stopped_short_of_its_budget_is_in_progress(tmp_path):
    def run(name: str, last_eval_at: int) -> RunResult:
        evals = [EvalPoint(step, 1, -100.0, -100.0, -100.0, 1) for step in range(150, last_eval_at + 1, 150)]
        return RunResult(name, "Pendulum-v1", "SAC-RAW", 0, [], evals, 1.0, eval_interval=150, total_steps=300)

    results = [run("done", 300), run("preempted", 150), run("no-eval-yet", 0)]
    mark_finished(tmp_path, results)  # no sweep.json: the lines of `spf sweep plan`, run by a batch system
    assert [r.finished for r in results] == [True, False, False]
    (tmp_path / SPEC_FILE).write_text("{}")  # a sweep's folder: its done markers decide
    mark_finished(tmp_path, results)
    assert [r.finished for r in results] == [False, False, False]
