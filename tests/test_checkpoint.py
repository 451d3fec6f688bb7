"""Checkpoint round trip: a restored agent continues identically; unsafe files are refused."""
import pickle

import numpy as np
import pytest
import torch

from spf_core.agent import Agent, make_agent
from spf_core.checkpoint import load_checkpoint, restore, save_checkpoint
from spf_core.config import make_config
from spf_core.envs import env_dims
from tests.test_core_updates import filled_buffer


def run_updates(agent: Agent, buffer, n: int) -> None:
    for _ in range(n):
        if agent.cfg.algo == "sac":
            agent.rl_step(buffer)
        else:
            agent.aux_step(buffer)


@pytest.mark.parametrize("algo,aux", [("sac", "spf"), ("sac", "raw"), ("ppo", "spf")])
def test_checkpoint_round_trip_continues_identically(tmp_path, algo, aux):
    env = "Hopper-v5"
    cfg = make_config(env, algo, aux, "small", overrides={"aux": {"target_interval": 3}})
    buffer = filled_buffer(env, 400)
    agent = make_agent(cfg, *env_dims(env), device="cpu")
    agent.observe(buffer.obs[:400])
    run_updates(agent, buffer, 5)
    path = save_checkpoint(tmp_path / "agent.pt", agent, buffer, extra={"env_steps": 400})

    run_updates(agent, buffer, 4)
    expected = agent.state_dict()

    clone = make_agent(cfg, *env_dims(env), device="cpu")
    restored_buffer = type(buffer)(buffer.capacity, *env_dims(env))
    extra = restore(clone, load_checkpoint(path), restored_buffer)
    assert extra == {"env_steps": 400}
    np.testing.assert_array_equal(restored_buffer.next_slot, buffer.next_slot)
    run_updates(clone, restored_buffer, 4)
    got = clone.state_dict()
    assert expected.keys() == got.keys()
    for key in expected:
        assert torch.equal(expected[key], got[key]), key


class Boom:
    def __reduce__(self):
        return (exec, ("raise SystemExit('pwned')",))


def test_malicious_checkpoint_is_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"agent": Boom()}, path)
    with pytest.raises(ValueError, match="refusing checkpoint"):
        load_checkpoint(path)
    path.write_bytes(pickle.dumps(Boom()))
    with pytest.raises(ValueError, match="refusing checkpoint"):
        load_checkpoint(path)


def test_wrong_dims_checkpoint_names_the_mismatch(tmp_path):
    cfg = make_config("Hopper-v5", "sac", "raw", "small")
    path = save_checkpoint(tmp_path / "a.pt", make_agent(cfg, *env_dims("Hopper-v5"), device="cpu"))
    other = make_agent(make_config("Walker2d-v5", "sac", "raw", "small"), *env_dims("Walker2d-v5"), device="cpu")
    with pytest.raises(ValueError, match="obs dim 11"):
        restore(other, load_checkpoint(path))


WRITER = """
import sys, torch
from spf_core.agent import Agent, make_agent
from spf_core.buffers import ReplayBuffer
from spf_core.checkpoint import save_checkpoint
from spf_core.config import make_config
agent = make_agent(make_config("Hopper-v5", "sac", "raw", "small"), 11, 3)
import numpy as np
n = 200_000  # a full-size ring: each write takes long enough to be hit
buffer = ReplayBuffer(n, 11, 3)
buffer.add(np.zeros((n, 11), np.float32), np.zeros((n, 3), np.float32), np.zeros(n, np.float32),
           np.zeros((n, 11), np.float32), np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, np.int64))
version = 0
while True:
    version += 1
    save_checkpoint(sys.argv[1], agent, buffer, {"version": version})
    print(version, flush=True)
"""


def test_a_kill_during_a_checkpoint_write_leaves_the_previous_one_usable(tmp_path):
    """SIGKILL a process that keeps rewriting a checkpoint, at several moments: latest.pt always loads."""
    import signal
    import subprocess
    import sys
    import time

    path = tmp_path / "latest.pt"
    for delay in (0.05, 0.2, 0.45):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True)
        first = proc.stdout.readline()  # one checkpoint is complete
        assert first.strip(), "the writer died before its first checkpoint"
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        state = load_checkpoint(path)
        assert state["extra"]["version"] >= 1 and state["replay"]["size"] == 200_000
