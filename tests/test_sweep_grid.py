"""`spf sweep --grid section.field=a,b,c`: each value a variant of its own, in the run ids, the recipes the runs
start from, and the report's variant names."""
from __future__ import annotations

import csv
import os
import subprocess
import sys

import pytest

from services.experiments.sweep_plan import SweepSpec, parse_grid, plan, recipe, validate
from services.settings import load_settings


@pytest.mark.quick
def test_a_grid_makes_a_variant_per_value_named_in_run_ids_and_recipes():
    spec = SweepSpec(env="Pendulum-v1", algos=["sac"], auxes=["raw", "spf"], seeds=[0], steps=300,
                     grid=parse_grid(["sac.utd=0.25,0.5"]))
    runs = plan(spec)
    assert [r.run_id for r in runs] == ["Pendulum-v1-sac-raw-sac-utd-0-25-s0", "Pendulum-v1-sac-raw-sac-utd-0-5-s0",
                                        "Pendulum-v1-sac-spf-sac-utd-0-25-s0", "Pendulum-v1-sac-spf-sac-utd-0-5-s0"]
    assert set(validate(spec)) == {r.run_id for r in runs}  # every recipe resolves before anything starts
    cfg = load_settings(None, recipe(spec, runs[1]))
    assert cfg.agent.resolve().sac.utd == 0.5 and cfg.agent.variant_fields == ["sac.utd"]


@pytest.mark.quick
def test_two_grids_make_every_combination():
    grid = parse_grid(["sac.utd=0.25,0.5", "sac.batch_size=64,128"])
    spec = SweepSpec(env="Pendulum-v1", algos=["sac"], auxes=["raw"], seeds=[0, 1], grid=grid)
    assert len(plan(spec)) == 2 * 2 * 2 and grid == {"sac.utd": [0.25, 0.5], "sac.batch_size": [64, 128]}


@pytest.mark.quick
@pytest.mark.parametrize("text", ["sac.utd", "utd=0.5", "sac.utd=0.5,", "sac.utd=0.5,0.5"])
def test_a_malformed_grid_names_the_flag(text):
    with pytest.raises(ValueError, match="--grid .* must look like section.field=a,b,c"):
        parse_grid([text])


@pytest.mark.slow
def test_a_grid_sweep_reports_each_value_as_a_variant(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPF_")}
    out = subprocess.run([sys.executable, "-m", "services.cli", "sweep", "--env", "Pendulum-v1", "--aux", "raw",
                          "--seeds", "0", "--steps", "300", "--actors", "1", "--parallel", "2", "--out", str(tmp_path),
                          "--grid", "sac.utd=0.25,0.5", "--set", "train.warmup_steps=100",
                          "--set", "train.eval_interval=150", "--set", "train.eval_episodes=1"],
                         capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    with open(tmp_path / "results.csv") as f:
        variants = {row["variant"]: row for row in csv.DictReader(f)}
    assert set(variants) == {"SAC-RAW (sac.utd=0.25)", "SAC-RAW (sac.utd=0.5)"}, variants
    assert "| Pendulum-v1 | SAC-RAW (sac.utd=0.5) | 1 |" in (tmp_path / "results.md").read_text()
