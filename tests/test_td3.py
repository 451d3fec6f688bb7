"""TD3's target, delay, smoothing and EMA against independent computations, and TD3 through the agent.

The TD target of a terminated transition is its reward alone; a truncated one bootstraps from the *target*
critics' smaller Q at the *target* actor's action plus clipped smoothing noise; the actor and the targets move
only on every `policy_delay`-th update, the targets by exactly tau; the actor's gradient reaches the actor only.
"""
import numpy as np
import pytest
import torch

from spf_core.agent import make_agent, make_policy
from spf_core.buffers import ReplayBuffer
from spf_core.config import TD3Config, make_config
from spf_core.encoders import IdentityEncoder
from spf_core.td3 import TD3, DeterministicActor
from tests.test_rl_structure import ACT_DIM, OBS_DIM, random_batch, twin_q

pytestmark = pytest.mark.quick


def raw_td3(**cfg) -> tuple[TD3, IdentityEncoder]:
    torch.manual_seed(0)
    td3 = TD3(OBS_DIM, OBS_DIM + ACT_DIM, ACT_DIM, TD3Config(hidden=[32, 32], gamma=0.9, tau=0.1, **cfg))
    with torch.no_grad():  # online and target networks differ from here on
        for p in [*td3.critic.parameters(), *td3.actor.parameters()]:
            p.add_(0.3 * torch.randn_like(p))
    return td3, IdentityEncoder(OBS_DIM, ACT_DIM)


def mu(actor: DeterministicActor, obs: torch.Tensor) -> torch.Tensor:
    return torch.tanh(actor.net(obs))


def test_td3_target_uses_the_target_networks_and_drops_the_bootstrap_at_terminations():
    td3, enc = raw_td3(policy_noise=0.0)  # no smoothing: the target's action is the target actor's own
    batch = random_batch()
    with torch.no_grad():
        got = td3.target_q(batch, enc)
        a_next = mu(td3.target_actor, batch.next_obs)
        q_next = twin_q(td3.target_critic, torch.cat([batch.next_obs, a_next], -1)).min(0).values
    expected = batch.rew + 0.9 * batch.not_done * q_next
    torch.testing.assert_close(got, expected)
    terminated = batch.not_done == 0
    torch.testing.assert_close(got[terminated], batch.rew[terminated])


def test_td3_target_smoothing_noise_is_clipped(monkeypatch):
    td3, enc = raw_td3(policy_noise=10.0, noise_clip=0.05)  # the clip, not the std, bounds the noise
    batch = random_batch()
    draws = torch.tensor([1.0, -1.0]).repeat(len(batch.obs), ACT_DIM // 2)  # std 10: +-10 before the clip
    monkeypatch.setattr(torch, "randn_like", lambda t: draws)
    with torch.no_grad():
        got = td3.target_q(batch, enc)
        a_next = (mu(td3.target_actor, batch.next_obs) + torch.tensor([0.05, -0.05])).clamp(-1, 1)
        q_next = twin_q(td3.target_critic, torch.cat([batch.next_obs, a_next], -1)).min(0).values
    torch.testing.assert_close(got, batch.rew + 0.9 * batch.not_done * q_next)


def parameters(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def test_actor_and_targets_move_only_every_policy_delay_updates_and_the_targets_by_tau():
    td3, enc = raw_td3(policy_delay=2)
    batch = random_batch()
    actor0, target_actor0, target_critic0 = parameters(td3.actor), parameters(td3.target_actor), \
        parameters(td3.target_critic)
    metrics = td3.update(batch, enc)
    assert "actor_loss" not in metrics
    assert all(torch.equal(a, b) for a, b in zip(parameters(td3.actor), actor0))
    assert all(torch.equal(a, b) for a, b in zip(parameters(td3.target_critic), target_critic0))
    critic1 = parameters(td3.critic)
    td3.update(batch, enc)
    assert not all(torch.equal(a, b) for a, b in zip(parameters(td3.actor), actor0))
    for t, t0, o in zip(parameters(td3.target_critic), target_critic0, parameters(td3.critic)):
        torch.testing.assert_close(t, t0 + 0.1 * (o - t0))
    for t, t0, o in zip(parameters(td3.target_actor), target_actor0, parameters(td3.actor)):
        torch.testing.assert_close(t, t0 + 0.1 * (o - t0))
    assert not all(torch.equal(a, b) for a, b in zip(parameters(td3.critic), critic1))


def test_the_actor_loss_is_minus_the_first_critic_at_the_actors_action_and_moves_the_actor_only():
    td3, enc = raw_td3()
    obs = random_batch().obs
    loss = td3.actor_loss(obs, enc)
    with torch.no_grad():
        expected = -twin_q(td3.critic, torch.cat([obs, mu(td3.actor, obs)], -1))[0].mean()
    torch.testing.assert_close(loss, expected)
    loss.backward()
    assert all(p.grad is not None for p in td3.actor.parameters())
    assert all(p.grad is None for p in td3.target_actor.parameters())


def test_exploration_adds_clipped_gaussian_noise_and_evaluation_does_not():
    actor = DeterministicActor(OBS_DIM, ACT_DIM, [16], noise=0.1)
    obs = torch.randn(4096, OBS_DIM)
    with torch.no_grad():
        mean, logp = actor(obs, deterministic=True)
        torch.manual_seed(3)
        a, _ = actor(obs)
    torch.testing.assert_close(mean, mu(actor, obs))
    assert torch.all(logp == 0) and a.abs().max() <= 1.0
    inside = (mean.abs() < 0.5)
    assert abs(float((a - mean)[inside].std()) - 0.1) < 0.01


def test_td3_agents_update_through_the_shared_encoder_frozen_and_publish_the_actors_policy():
    cfg = make_config("Hopper-v5", "td3", "spf", "small",
                      overrides={"td3": {"batch_size": 8}, "aux": {"batch_size": 8}})
    agent = make_agent(cfg, OBS_DIM, ACT_DIM)
    buffer = ReplayBuffer(64, OBS_DIM, ACT_DIM)
    rng = np.random.default_rng(0)
    for _ in range(40):
        buffer.add(rng.normal(size=(1, OBS_DIM)), rng.uniform(-1, 1, (1, ACT_DIM)), rng.normal(size=1),
                   rng.normal(size=(1, OBS_DIM)), np.zeros(1, bool), np.zeros(1, bool), np.zeros(1, np.int64))
    phi = parameters(agent.aux.encoder)
    metrics = agent.rl_step(buffer)
    assert "critic_loss" in metrics and "actor_loss" not in metrics  # the actor waits for the delay
    assert int(agent.rl_updates) == 1 and int(agent.rl.critic_updates) == 1
    assert not all(torch.equal(a, b) for a, b in zip(parameters(agent.aux.encoder), phi))  # the aux update's
    policy = make_policy(cfg, OBS_DIM, ACT_DIM)
    assert set(policy.state_dict()) == set(agent.policy.state_dict())
