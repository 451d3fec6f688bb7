"""Where spf follows the authors' training rather than a reading of the paper's text.

Target networks normalise with the current batch's statistics; no target EMA during
pre-training; PPO-SPF's aux minibatches come from the current rollout; OFE predicts the first
27 / 292 state dims on Ant / Humanoid.
"""
import numpy as np
import torch

from spf_core.agent import make_agent
from spf_core.auxiliary import FourierSequence
from spf_core.buffers import ReplayBuffer
from spf_core.config import make_config


def small(**over):
    return make_config("Hopper-v5", "sac", "spf", "small", overrides=over)


def random_buffer(n: int, obs_dim: int = 11, act_dim: int = 3, seed: int = 0) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(n, obs_dim, act_dim)
    buf.add(rng.normal(3.0, 2.0, (n, obs_dim)).astype(np.float32), rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
            rng.normal(size=n).astype(np.float32), rng.normal(3.0, 2.0, (n, obs_dim)).astype(np.float32),
            np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, np.int64))
    return buf


def test_target_networks_normalise_with_batch_statistics():
    agent = make_agent(small(), 11, 3, device="cpu")
    aux: FourierSequence = agent.aux
    for target in (aux.target_encoder, aux.target_predictor, aux.target_projection):
        assert not [k for k in target.state_dict() if "running" in k or "num_batches" in k]
    batch = agent.sample(random_buffer(512), 256)
    a = torch.zeros(256, 3)
    with torch.no_grad():
        z = aux.target_encoder.state(batch.next_obs)
        first = aux.target_encoder.phi_s[0]
        pre = first.linear(batch.next_obs)
        normed = first.norm(pre)
    # The batch's own statistics: each feature of the normalised layer has mean 0 and variance 1.
    torch.testing.assert_close(normed.mean(0), torch.zeros(normed.shape[1]), atol=1e-5, rtol=0)
    torch.testing.assert_close(normed.var(0, unbiased=False), torch.ones(normed.shape[1]), atol=1e-3, rtol=0)
    # ... and the same in eval mode: no running statistic exists to switch to.
    aux.target_encoder.eval()
    with torch.no_grad():
        torch.testing.assert_close(aux.target_encoder.state(batch.next_obs), z)
    assert aux.td_target(batch, lambda s: a)[0].shape == (256, aux.rows, 11)


def test_pretraining_moves_no_target_and_the_main_loop_ema_counts_from_zero():
    K = 5
    agent = make_agent(small(aux={"target_interval": K, "tau": 0.5}), 11, 3, device="cpu")
    aux: FourierSequence = agent.aux
    buf = random_buffer(512)
    before = {k: v.clone() for k, v in aux.target_predictor.state_dict().items()}
    agent.pretrain(buf, 3 * K)
    assert all(torch.equal(before[k], v) for k, v in aux.target_predictor.state_dict().items())
    for _ in range(K - 1):
        agent.aux_step(buf)
    assert all(torch.equal(before[k], v) for k, v in aux.target_predictor.state_dict().items())
    agent.aux_step(buf)  # the K-th main-loop update applies the EMA
    assert not all(torch.equal(before[k], v) for k, v in aux.target_predictor.state_dict().items())


def test_ppo_aux_samples_only_the_current_rollout():
    agent = make_agent(make_config("Hopper-v5", "ppo", "spf", "small"), 11, 3, device="cpu")
    buf = ReplayBuffer(1000, 11, 3)
    old, new = np.zeros((700, 11), np.float32), np.full((100, 11), 7.0, np.float32)
    for obs in (old, new):
        n = len(obs)
        buf.add(obs, np.zeros((n, 3), np.float32), np.zeros(n, np.float32), obs, np.zeros(n, bool),
                np.zeros(n, bool), np.zeros(n, np.int64))
    idx = buf.sample_indices(4096, agent.rng, recent=100)
    assert set(np.unique(buf.obs[idx, 0])) == {7.0}
    assert len(np.unique(idx)) == 100  # every row of the rollout can be drawn
    # The ring wraps: the newest rows are found across the seam.
    newer = np.full((300, 11), 8.0, np.float32)
    buf.add(newer, np.zeros((300, 3), np.float32), np.zeros(300, np.float32), newer, np.zeros(300, bool),
            np.zeros(300, bool), np.zeros(300, np.int64))
    idx = buf.sample_indices(4096, agent.rng, recent=300)
    assert set(np.unique(buf.obs[idx, 0])) == {8.0} and len(np.unique(idx)) == 300


def test_ofe_predicts_the_first_27_dims_on_ant_and_292_on_humanoid():
    for env, dims in (("Ant-v5", 27), ("Humanoid-v5", 292), ("Hopper-v5", None)):
        cfg = make_config(env, "sac", "ofe", "small")
        assert cfg.aux.ofe_target_dims == dims, env
    agent = make_agent(make_config("Ant-v5", "sac", "ofe", "small"), 105, 8, device="cpu")
    assert agent.aux.head.out_features == 27
    assert np.isfinite(agent.aux_step(random_buffer(300, 105, 8))["aux_loss"])
