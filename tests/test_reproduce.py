"""Exact reproduction: an asynchronous 2-actor run, re-run offline from its MCAP, ends with identical weights."""
import shutil
import subprocess
import sys

import pytest

from services.offline.reproduce import ReproduceError, read_recording, reproduce

pytestmark = pytest.mark.slow


def spf(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("repro")
    proc = spf("up", "--env", "Pendulum-v1", "--algo", "sac", "--aux", "spf", "--steps", "1600", "--actors", "2",
               "--run-id", "repro", "--run-dir", str(base), "--set", "train.warmup_steps=600",
               "--set", "train.pretrain_updates=50", "--set", "train.eval_interval=800", "--set", "train.eval_episodes=1")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    (mcap,) = (base / "repro").glob("*.mcap")
    return mcap, base / "repro" / "checkpoints" / "latest.pt"


def test_reproduce_gives_identical_final_weights(recorded_run):
    mcap, checkpoint = recorded_run
    out = spf("reproduce", str(mcap), "--checkpoint", str(checkpoint))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "identical" in out.stdout
    hashes = {line.split()[0]: line.split()[-1] for line in out.stdout.splitlines() if "sha256" in line}
    assert len(set(hashes.values())) == 1 and len(hashes) == 3, hashes


def test_reproduction_detects_a_recording_with_missing_messages(recorded_run, tmp_path):
    mcap, _ = recorded_run
    broken = tmp_path / "broken.mcap"
    shutil.copy(mcap, broken)
    with open(broken, "r+b") as f:  # a recorder killed mid-run: the tail and the footer are gone
        f.truncate(broken.stat().st_size // 2)
    fixed = tmp_path / "fixed.mcap"
    assert spf("recover", str(broken), "-o", str(fixed)).returncode == 0
    try:
        result = reproduce(fixed)
    except ReproduceError:
        return  # a trace or batch is missing: reported as such
    assert not result.identical  # or the run's end (and its final hash) is not in the file


def test_distributed_ppo_assembles_epochs_from_two_actors_and_reproduces(tmp_path):
    proc = spf("up", "--env", "InvertedPendulum-v5", "--algo", "ppo", "--aux", "spf", "--steps", "4000", "--actors", "2",
               "--run-id", "ppo", "--run-dir", str(tmp_path), "--set", "train.warmup_steps=1000",
               "--set", "train.pretrain_updates=20", "--set", "ppo.rollout_steps=1000", "--set", "train.eval_interval=2000",
               "--set", "train.eval_episodes=2")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    learner_log = (tmp_path / "ppo" / "logs" / "learner.log").read_text()
    assert "step budget reached at 4000 env steps, 3 updates" in learner_log  # (4000 - 1000) / 1000 epochs
    assert "stale 0" in learner_log
    (mcap,) = (tmp_path / "ppo").glob("*.mcap")
    result = reproduce(mcap)
    assert result.identical, (result.final_hash, result.recorded_hash)
    ppo_ops = [op for trace in read_recording(mcap)[3] for op in trace.ops if op[0] == "ppo"]
    assert len(ppo_ops) == 3
    assert all({actor for actor, _ in op[1]} == {"0", "1"} for op in ppo_ops)  # each epoch holds both actors' data
