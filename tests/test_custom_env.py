"""A user's own task, by gymnasium's ``module:EnvId`` id (tests/tiny_env.py, registered when imported),
through the start-up check, `spf local`, `spf up` (the learner and the actors import the module themselves)
and a sweep's plan."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from services.experiments.sweep_plan import SweepSpec, plan, validate
from services.recording.reader import open_recording
from spf_core.envs import check_env
from spf_core.inference import load_policy
from tests.recorded_run import REPO

CUSTOM = "tests.tiny_env:TinyReach-v0"
SMALL = ["--set", "train.warmup_steps=100", "--set", "train.pretrain_updates=10", "--set", "train.eval_interval=300",
         "--set", "train.eval_episodes=1"]


def spf(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    """`spf` as a user runs it from the checkout, where the task's module is importable."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, env=env)


@pytest.mark.quick
def test_a_module_env_id_passes_the_start_up_check_and_a_bad_one_is_named():
    check_env(CUSTOM)
    with pytest.raises(ValueError, match="cannot import module 'tests.no_such_module'"):
        check_env("tests.no_such_module:TinyReach-v0")
    with pytest.raises(ValueError, match="unknown env id 'tests.tiny_env:TinyRaech-v0'; "
                                         "closest registered ids: TinyReach-v0"):
        check_env("tests.tiny_env:TinyRaech-v0")


def test_a_sweep_plans_and_validates_runs_of_a_module_env_id():
    spec = SweepSpec(env=CUSTOM, algos=["sac"], auxes=["raw"], seeds=[0], steps=300)
    (run,) = plan(spec)
    assert run.run_id == "tests-tiny_env-TinyReach-v0-sac-raw-s0"
    assert validate(spec) == {run.run_id: 300}


@pytest.mark.slow
def test_spf_local_trains_on_a_module_env_id(tmp_path):
    out = spf("local", "--env", CUSTOM, "--algo", "sac", "--aux", "raw", "--steps", "300", "--out", str(tmp_path),
              *SMALL)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert "final eval return" in out.stdout


@pytest.mark.slow
def test_spf_up_runs_a_module_env_id_with_the_actors_importing_it(tmp_path):
    out = spf("up", "--env", CUSTOM, "--algo", "sac", "--aux", "raw", "--steps", "400", "--actors", "1",
              "--run-id", "custom", "--out", str(tmp_path), *SMALL)
    logs = {p.name: p.read_text()[-1500:] for p in (tmp_path / "custom" / "logs").glob("*.log")}
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:] + str(logs)
    (mcap,) = (tmp_path / "custom").glob("*.mcap")
    assert open_recording(mcap).run_config().train.env_id == CUSTOM
    policy = load_policy(tmp_path / "custom" / "checkpoints" / "latest.pt")
    env = policy.make_env()
    obs, _ = env.reset(seed=0)
    assert obs.shape == (2,) and env.action_space.high[0] == 3.0
    assert np.all(np.abs([policy.act(obs, deterministic=False) for _ in range(10)]) <= 3.0)
