"""Acting and the TD target leave every module's train/eval flag as they found it.

The policy shares phi_s with the auxiliary task. Acting and `next_action` switch it to eval mode and back;
putting back the Policy's own flag instead of each submodule's turned an `aux.eval()` back into train mode,
and an evaluation-mode `predict` or `loss` then moved BatchNorm's running statistics.
"""
import numpy as np
import pytest
import torch

from spf_core.agent import make_agent
from spf_core.config import make_config
from tests.test_fidelity import random_buffer

pytestmark = pytest.mark.quick

OBS_DIM, ACT_DIM = 11, 3


def spf_agent():
    return make_agent(make_config("Hopper-v5", "sac", "spf", "small"), OBS_DIM, ACT_DIM, device="cpu")


def batchnorm_statistics(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in module.state_dict().items() if "running" in k or "num_batches" in k}


def moved(before: dict[str, torch.Tensor], module: torch.nn.Module) -> list[str]:
    return [k for k, v in batchnorm_statistics(module).items() if not torch.equal(before[k], v)]


def test_eval_mode_predict_and_loss_after_acting_leave_batchnorm_statistics_alone():
    agent, buffer = spf_agent(), random_buffer(256, OBS_DIM, ACT_DIM)
    agent.aux_step(buffer)  # a train-mode update first: the statistics have moved once, as in a run
    agent.aux.eval()
    agent.act(np.zeros(OBS_DIM, np.float32))
    before = batchnorm_statistics(agent.aux)
    assert before, "the small SAC preset has BatchNorm"
    with torch.no_grad():
        batch = agent.sample(buffer, 64)
        agent.aux.predict(batch.obs, batch.act)
        assert moved(before, agent.aux) == []
        for seed in range(3):  # held-out batches: the TD target calls next_action, which acts
            held_out = random_buffer(64, OBS_DIM, ACT_DIM, seed=seed + 1).gather(np.arange(64))
            agent.aux.loss(agent.normalize(held_out), agent.next_action)
    assert moved(before, agent.aux) == []
    assert not any(m.training for m in agent.aux.modules())


def test_acting_is_in_eval_mode_whatever_the_policy_flag_says():
    """The reverse: the Policy in eval mode but the encoder in train mode (as `aux.update` leaves it) still acts
    in eval mode, and leaves the encoder in train mode."""
    agent = spf_agent()
    agent.eval()
    agent.aux.train()
    before = batchnorm_statistics(agent.aux)
    agent.act(np.zeros((4, OBS_DIM), np.float32))
    agent.next_action(torch.zeros(4, OBS_DIM))
    assert moved(before, agent.aux) == []
    assert all(m.training for m in agent.aux.modules()) and not agent.policy.training
