"""Checkpoint round trip: a restored agent continues identically; unsafe files are refused."""
import pickle

import numpy as np
import pytest
import torch

from spf_core.agent import Agent
from spf_core.checkpoint import load_checkpoint, restore, save_checkpoint
from spf_core.config import make_config
from spf_core.envs import env_dims
from tests.test_core_updates import filled_buffer


def run_updates(agent: Agent, buffer, n: int) -> None:
    for _ in range(n):
        if agent.cfg.algo == "sac":
            agent.sac_step(buffer)
        else:
            agent.aux_step(buffer)


@pytest.mark.parametrize("algo,aux", [("sac", "spf"), ("sac", "raw"), ("ppo", "spf")])
def test_checkpoint_round_trip_continues_identically(tmp_path, algo, aux):
    env = "Hopper-v5"
    cfg = make_config(env, algo, aux, "small", overrides={"aux": {"target_interval": 3}})
    buffer = filled_buffer(env, 400)
    agent = Agent(cfg, *env_dims(env), device="cpu")
    agent.observe(buffer.obs[:400])
    run_updates(agent, buffer, 5)
    path = save_checkpoint(tmp_path / "agent.pt", agent, buffer, extra={"env_steps": 400})

    run_updates(agent, buffer, 4)
    expected = agent.state_dict()

    clone = Agent(cfg, *env_dims(env), device="cpu")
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
    path = save_checkpoint(tmp_path / "a.pt", Agent(cfg, *env_dims("Hopper-v5"), device="cpu"))
    other = Agent(make_config("Walker2d-v5", "sac", "raw", "small"), *env_dims("Walker2d-v5"), device="cpu")
    with pytest.raises(ValueError, match="obs dim 11"):
        restore(other, load_checkpoint(path))
