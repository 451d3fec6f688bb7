"""PPO's minibatch step against the textbook one: torch.distributions, torch.optim over every parameter
tensor, clip_grad_norm_. The fast step (one gathered table, hand-written Gaussian log-prob, FlatAdam)
must give the same losses, gradients and weights to float tolerance."""
import copy
import math

import numpy as np
import pytest
import torch
from torch import nn

from spf_core.config import PPOConfig
from spf_core.optim import FlatAdam
from spf_core.ppo import PPO, STATS

pytestmark = pytest.mark.quick


def rollout(n=256, obs=11, act=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, obs, generator=g), torch.rand(n, act, generator=g) * 2 - 1,
            torch.randn(n, generator=g) - 3, torch.randn(n, generator=g), torch.randn(n, generator=g))


def textbook_step(ppo: PPO, opt: torch.optim.Optimizer, z_s, act, logp_old, adv, ret) -> float:
    cfg = ppo.cfg
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    dist = torch.distributions.Normal(ppo.actor.mean(z_s), ppo.actor.log_std.exp())
    ratio = (dist.log_prob(act).sum(-1) - logp_old).exp()
    policy_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - cfg.clip, 1 + cfg.clip)).mean()
    value_loss = 0.5 * ((ppo.critic(z_s).squeeze(-1) - ret) ** 2).mean()
    loss = policy_loss + cfg.vf_coef * value_loss - cfg.ent_coef * dist.entropy().sum(-1).mean()
    opt.zero_grad()
    loss.backward()
    nn.utils.clip_grad_norm_(opt.param_groups[0]["params"], cfg.max_grad_norm)
    opt.step()
    return float(loss.detach())


@pytest.mark.parametrize("max_grad_norm", [0.05, 1000.0])  # every step clipped; none
def test_the_fast_minibatch_step_matches_the_textbook_one_over_many_steps(max_grad_norm):
    cfg = PPOConfig(ent_coef=0.01, max_grad_norm=max_grad_norm)
    fast = PPO(11, 3, cfg)
    with torch.no_grad():
        fast.actor.log_std.fill_(-0.3)  # a std other than 1, so the log-prob's scaling is exercised
    slow = copy.deepcopy(fast)
    slow_opt = torch.optim.Adam([*slow.actor.parameters(), *slow.critic.parameters()], lr=cfg.lr, eps=1e-5)
    z, a, lp, adv, ret = rollout()
    for i in range(40):
        rows = slice(64 * (i % 4), 64 * (i % 4 + 1))
        stats = fast.minibatch_step(z[rows], a[rows], lp[rows], adv[rows], ret[rows])
        expected = textbook_step(slow, slow_opt, z[rows], a[rows], lp[rows], adv[rows], ret[rows])
        assert float(stats[0]) == pytest.approx(expected, rel=1e-5, abs=1e-6), i
    for mine, theirs in zip(fast.state_dict().values(), slow.state_dict().values()):
        torch.testing.assert_close(mine, theirs, rtol=1e-4, atol=1e-6)
    assert not torch.equal(fast.actor.log_std, torch.full((3,), -0.3))  # the steps did move the weights


def test_the_gaussian_log_prob_and_entropy_are_normals():
    ppo = PPO(11, 3, PPOConfig())
    with torch.no_grad():
        ppo.actor.log_std.copy_(torch.tensor([-1.0, 0.2, 0.7]))
    z, a, *_ = rollout()
    dist = ppo.actor.distribution(z)
    torch.testing.assert_close(ppo.actor.log_prob(z, a), dist.log_prob(a).sum(-1))
    torch.testing.assert_close(ppo.actor.entropy().expand(len(z)), dist.entropy().sum(-1))


def test_flat_adam_keeps_the_parameters_views_of_one_tensor_and_refuses_a_move():
    net = nn.Sequential(nn.Linear(4, 5), nn.Tanh(), nn.Linear(5, 1))
    opt = FlatAdam(net.parameters(), lr=0.1)
    loss = net(torch.randn(8, 4)).square().mean()
    before = net[0].weight.detach().clone()
    assert opt.step(loss, max_grad_norm=1.0) == pytest.approx(float(loss.detach()))
    assert not torch.equal(net[0].weight, before) and net[0].weight.data_ptr() == opt.flat.data_ptr()
    for p in net.parameters():  # what Module.to(other device) does: new tensors in place of the views
        p.data = p.data.clone()
    with pytest.raises(RuntimeError, match="moved off its flat tensor"):
        opt.step(net(torch.randn(8, 4)).mean())


def test_flat_adam_is_torch_adam_and_their_states_load_in_each_other():
    """The written-out Adam against torch.optim.Adam on the same flat tensor, step for step, and across a
    state_dict handed from one to the other (a checkpoint of either resumes in the other)."""
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(4, 5), nn.Tanh(), nn.Linear(5, 2))
    opt = FlatAdam(net.parameters(), lr=0.01, betas=(0.8, 0.95), eps=1e-5)
    twin = nn.Parameter(opt.flat.detach().clone())
    ref = torch.optim.Adam([twin], lr=0.01, betas=(0.8, 0.95), eps=1e-5)
    grads = torch.randn(12, len(twin))
    for i, g in enumerate(grads):
        if i == 6:  # swap: each goes on from the other's state
            mine, theirs = opt.state_dict(), ref.state_dict()
            opt.load_state_dict(theirs)
            ref.load_state_dict(mine)
        opt.flat.grad.copy_(g)
        opt.adam_step()
        twin.grad = g.clone()
        ref.step()
        torch.testing.assert_close(opt.flat.detach(), twin.detach(), rtol=0, atol=1e-7)
    assert opt.steps == 12 and float(ref.state_dict()["state"][0]["step"]) == 12


def test_a_non_finite_loss_or_gradient_norm_skips_the_flat_step():
    net = nn.Linear(4, 1)
    opt = FlatAdam(net.parameters(), lr=0.1)
    with torch.no_grad():
        net.weight.fill_(1e-3), net.bias.zero_()
    before = [p.detach().clone() for p in net.parameters()]
    assert np.isnan(opt.step(net(torch.full((2, 4), float("nan"))).mean(), max_grad_norm=1.0))
    finite_loss_infinite_norm = net.weight.sum() * 3e38  # 1.2e36; each gradient 3e38, their norm overflows
    assert np.isnan(opt.step(finite_loss_infinite_norm, max_grad_norm=1.0))
    assert all(torch.equal(p, b) for p, b in zip(net.parameters(), before))
    assert not opt.state  # no Adam step was taken, so no moments either


def test_an_update_on_a_rollout_reports_its_statistics_by_name():
    ppo = PPO(11, 3, PPOConfig(epochs=2, minibatch=64))
    stats = ppo.update(*rollout(), rng=np.random.default_rng(0))
    assert set(stats) == {"loss", "policy_loss", "value_loss", "entropy", "clip_frac", "approx_kl"}
    assert all(np.isfinite(v) for v in stats.values())
    # log_std starts at 0 and moves by at most lr a step: the mean entropy of 8 steps is the start's, nearly
    assert stats["entropy"] == pytest.approx(3 * (0.5 + 0.9189385), abs=0.01)
    assert 0.0 <= stats["clip_frac"] <= 1.0 and stats["approx_kl"] >= 0.0 and stats["value_loss"] > 0.0


def tanh_mlp(net: nn.Sequential, z: torch.Tensor) -> torch.Tensor:
    """The network written out from its Linear layers' weights: tanh between them, nothing after the last."""
    linears = [m for m in net if isinstance(m, nn.Linear)]
    for i, lin in enumerate(linears):
        z = z @ lin.weight.T + lin.bias
        z = torch.tanh(z) if i < len(linears) - 1 else z
    return z


def test_the_actor_mean_and_the_critic_are_tanh_mlps_of_the_configured_widths():
    torch.manual_seed(0)
    ppo = PPO(4, 2, PPOConfig(hidden=[5, 7]))
    z = torch.randn(8, 4)
    with torch.no_grad():
        for net, out in ((ppo.actor.mean, 2), (ppo.critic, 1)):
            assert [(m.in_features, m.out_features) for m in net if isinstance(m, nn.Linear)] == [(4, 5), (5, 7),
                                                                                                   (7, out)]
            torch.testing.assert_close(net(z), tanh_mlp(net, z))
        torch.testing.assert_close(ppo.value(z), tanh_mlp(ppo.critic, z).squeeze(-1))


def test_a_sample_is_the_mean_plus_std_times_a_standard_normal_with_its_log_prob_per_row():
    torch.manual_seed(0)
    actor = PPO(4, 2, PPOConfig(hidden=[5, 7])).actor
    z = torch.randn(6, 4)
    with torch.no_grad():
        actor.log_std.copy_(torch.tensor([-0.5, 0.3]))
        torch.manual_seed(1)
        a, logp = actor(z, deterministic=False)
        torch.manual_seed(1)
        eps = torch.randn(6, 2)
        mean, std = tanh_mlp(actor.mean, z), actor.log_std.exp()
        torch.testing.assert_close(a, mean + std * eps)
        torch.testing.assert_close(logp, (-0.5 * eps ** 2 - actor.log_std - 0.5 * math.log(2 * math.pi)).sum(-1))
        a, logp = actor(z, deterministic=True)
        torch.testing.assert_close(a, mean)
        torch.testing.assert_close(logp, (-actor.log_std - 0.5 * math.log(2 * math.pi)).sum().expand(6))


def test_the_minibatch_statistics_are_its_losses_entropy_approximate_kl_and_clipped_fraction():
    cfg = PPOConfig(ent_coef=0.01, clip=0.2)
    ppo = PPO(11, 3, cfg)
    z, a, _, adv, ret = rollout(64)
    with torch.no_grad():
        ppo.actor.log_std.fill_(-0.3)
        logp_new = ppo.actor.log_prob(z, a)
        value_loss = float(0.5 * (tanh_mlp(ppo.critic, z).squeeze(-1) - ret).square().mean())
    logp_old = logp_new + 0.3 * torch.randn(64, generator=torch.Generator().manual_seed(2))
    log_ratio = logp_new - logp_old
    ratio = log_ratio.exp()
    clip_frac = float(((ratio - 1).abs() > 0.2).float().mean())
    assert 0.0 < clip_frac < 1.0  # some ratios inside the clip range, some outside
    stats = dict(zip(STATS, ppo.minibatch_step(z, a, logp_old, adv, ret).tolist()))
    assert stats["clip_frac"] == pytest.approx(clip_frac, abs=1e-6)
    assert stats["approx_kl"] == pytest.approx(float(((ratio - 1) - log_ratio).mean()), rel=1e-5)
    assert stats["value_loss"] == pytest.approx(value_loss, rel=1e-5)
    assert stats["entropy"] == pytest.approx(3 * (0.5 + 0.5 * math.log(2 * math.pi) - 0.3), rel=1e-6)


@pytest.mark.parametrize("n,mb,epochs", [(12, 4, 2), (11, 4, 2), (4, 4, 1)])
def test_each_epoch_takes_full_minibatches_of_distinct_rows_and_the_statistics_are_their_mean(n, mb, epochs,
                                                                                              monkeypatch):
    ppo = PPO(1, 1, PPOConfig(minibatch=mb, epochs=epochs))
    seen = []

    def record(z_s, act, logp_old, adv, ret):
        seen.append(z_s[:, 0].long().tolist())
        return torch.full((len(STATS),), float(len(seen)))

    monkeypatch.setattr(ppo, "minibatch_step", record)
    zeros = torch.zeros(n)
    stats = ppo.update(torch.arange(n, dtype=torch.float32)[:, None], zeros[:, None], zeros, zeros, zeros,
                       np.random.default_rng(0))
    per_epoch = n // mb  # a remainder smaller than a minibatch is left out of that epoch
    assert len(seen) == epochs * per_epoch and all(len(rows) == mb for rows in seen)
    for e in range(epochs):
        rows = sum(seen[e * per_epoch:(e + 1) * per_epoch], [])
        assert len(set(rows)) == per_epoch * mb and set(rows) <= set(range(n))
    assert stats == {name: pytest.approx((len(seen) + 1) / 2) for name in STATS}  # the mean of 1..steps
