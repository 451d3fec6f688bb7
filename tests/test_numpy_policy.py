"""The actors' numpy forward computes what the torch Policy computes, for every encoder, norm and actor head."""
import numpy as np
import pytest
import torch

from spf_core.agent import make_policy
from spf_core.config import make_config
from spf_core.numpy_policy import NumpyPolicy

VARIANTS = [("sac", "raw", {}), ("sac", "spf", {}), ("sac", "spf", {"block": "mlp"}),
            ("sac", "spf", {"block": "mlp-cat"}), ("sac", "spf", {"norm": "layer"}), ("sac", "spf", {"norm": "none"}),
            ("ppo", "raw", {}), ("ppo", "spf", {}), ("ppo", "spf", {"block": "mlp-cat", "norm": "batch"}),
            ("td3", "raw", {}), ("td3", "spf", {})]
OBS_DIM, ACT_DIM, N = 11, 3, 16


def scrambled_policy(algo: str, aux: str, encoder: dict, seed: int = 0):
    """A policy whose every floating-point state (BatchNorm statistics, normaliser, log std included) is random,
    so that a folding or normalisation mistake shows."""
    cfg = make_config("Hopper-v5", algo, aux, "small", overrides={"encoder": encoder} if encoder else None)
    policy = make_policy(cfg, OBS_DIM, ACT_DIM).eval()
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, t in policy.state_dict().items():
            if not t.is_floating_point():
                continue
            noise = torch.rand(t.shape, generator=gen, dtype=t.dtype)
            t.copy_(0.5 + noise if name.endswith(("var", "running_var")) else 2 * noise - 1)
    return policy


def observations(seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).normal(0, 2, (N, OBS_DIM)).astype(np.float32)


@pytest.mark.parametrize("algo,aux,encoder", VARIANTS)
def test_deterministic_actions_match_the_torch_policy(algo, aux, encoder):
    policy = scrambled_policy(algo, aux, encoder)
    obs = observations()
    a_torch, _ = policy.act(obs, deterministic=True)
    a_np, logp_np = NumpyPolicy(policy, seed=0).act(obs, deterministic=True)
    assert a_np.dtype == np.float32 and a_np.shape == (N, ACT_DIM) and logp_np.shape == (N,)
    np.testing.assert_allclose(a_np, a_torch, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("algo,aux,encoder", VARIANTS)
def test_sampled_actions_and_log_probs_match_the_torch_policy_on_the_same_noise(algo, aux, encoder, monkeypatch):
    policy = scrambled_policy(algo, aux, encoder)
    obs = observations()
    fast = NumpyPolicy(policy, seed=0)
    eps = np.random.default_rng(2).standard_normal((N, ACT_DIM)).astype(np.float32)
    monkeypatch.setattr(fast, "noise", lambda shape: eps)
    a_np, logp_np = fast.act(obs)
    with torch.no_grad():
        z = policy.phi_s(policy.obs_norm(torch.from_numpy(obs)))
        if algo in ("sac", "td3"):  # the same noise through the torch actor's own sampling code
            monkeypatch.setattr(torch, "randn_like", lambda t: torch.from_numpy(eps))
            a_torch, logp_torch = policy.actor(z)
        else:
            dist = policy.actor.distribution(z)
            a_torch = dist.mean + dist.stddev * torch.from_numpy(eps)
            logp_torch = dist.log_prob(torch.from_numpy(a_np)).sum(-1)
    np.testing.assert_allclose(a_np, a_torch.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(logp_np, logp_torch.numpy(), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("algo", ["sac", "ppo", "td3"])
def test_sampling_draws_its_own_noise_for_every_row_and_action_dimension(algo):
    """One draw per action element: the noise asked for has the actions' shape, so N copies of one observation get
    different actions (one draw for the whole batch, `noise(None)`, gave them all one)."""
    fast = NumpyPolicy(scrambled_policy(algo, "raw", {}), seed=0)
    asked, draw = [], fast.noise
    fast.noise = lambda shape: asked.append(shape) or draw(shape)
    a, logp = fast.act(np.repeat(observations()[:1], N, axis=0))
    assert asked == [(N, ACT_DIM)]
    assert a.shape == (N, ACT_DIM) and logp.shape == (N,) and a.dtype == logp.dtype == np.float32
    assert len({tuple(row) for row in a}) > N // 2  # TD3's clip at the bounds may make a few equal
    a, logp = fast.act(observations(), deterministic=True)
    assert a.dtype == logp.dtype == np.float32


def test_refresh_takes_new_weights_and_the_noise_is_seeded():
    policy = scrambled_policy("sac", "spf", {})
    obs = observations()
    fast = NumpyPolicy(policy, seed=0)
    before = fast.act(obs, deterministic=True)[0]
    with torch.no_grad():
        policy.phi_s[0].norm.running_mean.add_(1.0)
    np.testing.assert_array_equal(fast.act(obs, deterministic=True)[0], before)  # a snapshot until refreshed
    fast.refresh()
    np.testing.assert_allclose(fast.act(obs, deterministic=True)[0], policy.act(obs, deterministic=True)[0],
                               rtol=1e-4, atol=1e-5)
    assert not np.allclose(fast.act(obs, deterministic=True)[0], before)
    np.testing.assert_array_equal(NumpyPolicy(policy, seed=3).act(obs)[0], NumpyPolicy(policy, seed=3).act(obs)[0])


def test_an_unknown_module_is_refused_not_guessed():
    policy = scrambled_policy("sac", "spf", {})
    policy.phi_s[0].norm = torch.nn.GroupNorm(1, policy.phi_s[0].linear.out_features)
    with pytest.raises(TypeError, match="GroupNorm"):
        NumpyPolicy(policy, seed=0)


pytestmark = pytest.mark.quick  # sub-second unit tests: bash scripts/test.sh -m quick
