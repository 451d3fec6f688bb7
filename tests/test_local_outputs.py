"""`spf local` leaves what `spf up` leaves: the final checkpoint at <out>/<run id>/checkpoints/latest.pt (read back by
`spf_core.inference.load_policy`, its agent the one the last evaluation scored) and, with --tensorboard DIR, event
files in DIR/<run id>/ with `spf up --tensorboard`'s tags, read with TensorBoard's own EventAccumulator."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from spf_core.analysis import agent_from_checkpoint, evaluate_policy
from spf_core.inference import load_policy
from tests.recorded_run import REPO
from tests.test_experiments import tensorboard_scalars

TINY = ["--env", "Pendulum-v1", "--aux", "raw", "--steps", "300", "--set", "train.warmup_steps=100",
        "--set", "train.eval_interval=150", "--set", "train.eval_episodes=2"]


def spf_local(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", "local", *map(str, args)], capture_output=True,
                          text=True, timeout=180, cwd=REPO)


@pytest.mark.slow
def test_spf_local_writes_the_final_checkpoint_and_tensorboard_events_as_spf_up(tmp_path):
    done = spf_local(*TINY, "--run-id", "local-0", "--out", tmp_path / "runs", "--tensorboard", tmp_path / "tb")
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    run = tmp_path / "runs" / "local-0"
    evals = json.loads((run / "evals.json").read_text())["evals"]
    assert [e["env_steps"] for e in evals] == [150, 300]

    policy = load_policy(run / "checkpoints" / "latest.pt")
    env = policy.make_env()
    obs, _ = env.reset(seed=0)
    assert policy.env_id == "Pendulum-v1" and env.action_space.contains(policy.act(obs))
    agent, _ = agent_from_checkpoint(run / "checkpoints" / "latest.pt")
    assert int(agent.env_steps) == 300
    assert evaluate_policy(agent.policy, agent.cfg).returns == evals[-1]["returns"]  # the final agent, scored last

    scalars = tensorboard_scalars(tmp_path / "tb" / "local-0")
    assert [(step, round(value, 2)) for step, value in scalars["eval/mean_return"]] == \
           [(e["env_steps"], round(np.float32(e["mean_return"]), 2)) for e in evals]
    assert [step for step, _ in scalars["learner/critic_loss"]] == [150, 300]
    assert scalars["episodes/0/return"][0][0] == 200 and scalars["episodes/0/length"][0][1] == 200  # Pendulum's 200

    again = spf_local(*TINY, "--run-id", "local-0", "--out", tmp_path / "runs")
    assert again.returncode == 2 and "run id 'local-0' is taken" in again.stderr  # no run replaces another's
