"""SAC's and PPO's targets and update plumbing against independent computations.

SAC: the TD target of a terminated transition is its reward alone, a truncated one bootstraps from the
*target* critics' smaller Q with the entropy bonus and gamma; Polyak moves the targets by exactly tau; the
temperature loss has the right sign and target entropy -|A|; the actor's gradient flows through phi_sa and
Q to the action while the encoder stays frozen. PPO: GAE over an actor's segment bootstraps a truncation,
stops the lambda-recursion there and at terminations; the log-prob is the raw sample's, the env and the
replay ring see the clipped action.
"""
import copy
import math

import numpy as np
import pytest
import torch
from torch import nn

from spf_core.agent import make_agent
from spf_core.buffers import Batch, ReplayBuffer
from spf_core.config import SACConfig, make_config
from spf_core.encoders import IdentityEncoder
from spf_core.envs import EnvRunner
from spf_core.loop import step_rows
from spf_core.sac import SAC, SquashedGaussianActor, TwinCritic, frozen
from spf_core.trainer import Collected, Trainer, rollout_segments

pytestmark = pytest.mark.quick

OBS_DIM, ACT_DIM, B = 5, 2, 16


def raw_sac(seed: int = 0) -> tuple[SAC, IdentityEncoder]:
    torch.manual_seed(seed)
    sac = SAC(OBS_DIM, OBS_DIM + ACT_DIM, ACT_DIM, SACConfig(hidden=[32, 32], gamma=0.9, tau=0.1))
    with torch.no_grad():
        sac.log_alpha.fill_(math.log(0.3))
        for p in sac.critic.parameters():  # online and target critics differ from here on
            p.add_(0.3 * torch.randn_like(p))
    return sac, IdentityEncoder(OBS_DIM, ACT_DIM)


def random_batch(seed: int = 1) -> Batch:
    g = torch.Generator().manual_seed(seed)
    not_done = torch.tensor([1.0, 0.0] * (B // 2))
    return Batch(obs=torch.randn(B, OBS_DIM, generator=g), act=torch.rand(B, ACT_DIM, generator=g) * 2 - 1,
                 rew=torch.randn(B, generator=g), next_obs=torch.randn(B, OBS_DIM, generator=g), not_done=not_done)


def twin_q(critic: TwinCritic, z_sa: torch.Tensor) -> torch.Tensor:
    """[n, B]: each critic's MLP written out from its weights, one at a time."""
    heads = []
    for i in range(critic.n):
        x = z_sa
        for j, (w, b) in enumerate(zip(critic.weights, critic.biases)):
            x = x @ w[i] + b[i]
            x = torch.relu(x) if j < len(critic.weights) - 1 else x
        heads.append(x.squeeze(-1))
    return torch.stack(heads)


def test_sac_target_drops_the_bootstrap_at_terminations_and_keeps_it_at_truncations():
    sac, enc = raw_sac()
    batch = random_batch()
    with torch.no_grad():
        torch.manual_seed(5)
        got = sac.target_q(batch, enc)
        torch.manual_seed(5)  # the same a' ~ pi(.|s') as the target drew
        a_next, logp_next = sac.actor(batch.next_obs)
        z_sa = torch.cat([batch.next_obs, a_next], -1)
        soft_q = twin_q(sac.target_critic, z_sa).min(0).values - 0.3 * logp_next
        online_soft_q = twin_q(sac.critic, z_sa).min(0).values - 0.3 * logp_next
    terminated, bootstrapped = batch.not_done == 0, batch.not_done == 1
    assert torch.equal(got[terminated], batch.rew[terminated])
    torch.testing.assert_close(got[bootstrapped], (batch.rew + 0.9 * soft_q)[bootstrapped], rtol=1e-5, atol=1e-5)
    assert (online_soft_q - soft_q)[bootstrapped].abs().max() > 1e-2  # the check tells the critics apart


def test_sac_update_moves_the_target_critics_by_exactly_tau():
    sac, enc = raw_sac()
    before = [t.detach().clone() for t in sac.target_critic.parameters()]
    sac.update(random_batch(), enc)
    for t, o, b in zip(sac.target_critic.parameters(), sac.critic.parameters(), before):
        torch.testing.assert_close(t, b + 0.1 * (o.detach() - b), rtol=0, atol=1e-6)
        assert not torch.equal(t, b)



def test_the_sac_update_reports_its_losses_the_temperature_and_the_entropy():
    """Each reported value against its own computation: the critic loss is the sum of the twins' MSEs before
    the step, the actor loss reads the critics after theirs, the temperature's is taken at the old alpha."""
    sac, enc = raw_sac()
    batch, before = random_batch(), copy.deepcopy(sac)
    torch.manual_seed(7)
    metrics = sac.update(batch, enc)
    torch.manual_seed(7)  # the same draws: a' ~ pi(.|s') for the target, then a ~ pi(.|s) for the actor step
    with torch.no_grad():
        target = before.target_q(batch, enc)
        a, logp = before.actor(batch.obs)
        q = twin_q(before.critic, torch.cat([batch.obs, batch.act], -1))
        q_new = twin_q(sac.critic, torch.cat([batch.obs, a], -1)).min(0).values
    want = {"critic_loss": float(((q - target) ** 2).mean(1).sum()), "actor_loss": float((0.3 * logp - q_new).mean()),
            "alpha_loss": float(-(math.log(0.3) * (logp - ACT_DIM)).mean()),
            "alpha": float(sac.log_alpha.detach().exp()), "entropy": float(-logp.mean())}
    assert metrics == {name: pytest.approx(value, rel=1e-4, abs=1e-6) for name, value in want.items()}
    assert metrics["alpha"] != pytest.approx(0.3, abs=1e-6)  # the temperature did step

@pytest.mark.parametrize("logp,rises", [(5.0, True), (-1.0, False)])  # entropy -5 and 1 against the target -2
def test_temperature_rises_below_the_target_entropy_and_falls_above(logp, rises):
    sac, _ = raw_sac()
    assert sac.target_entropy == -ACT_DIM
    log_alpha = float(sac.log_alpha.detach())
    loss = sac.alpha_step(torch.full((B,), logp))
    assert loss == pytest.approx(-log_alpha * (logp - ACT_DIM), rel=1e-6)
    assert (float(sac.log_alpha.detach()) > log_alpha) == rises


def spf_sac_agent():
    return make_agent(make_config("Hopper-v5", "sac", "spf", "small"), 11, 3, device="cpu")


def spf_batch(agent, n: int = 64):
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(n, 11, 3)
    buf.add(rng.normal(size=(n, 11)).astype(np.float32), rng.uniform(-1, 1, (n, 3)).astype(np.float32),
            rng.normal(size=n).astype(np.float32), rng.normal(size=(n, 11)).astype(np.float32), np.zeros(n, bool),
            np.zeros(n, bool), np.zeros(n, np.int64))
    return agent.sample(buf, n)


def test_the_actor_gradient_flows_through_phi_sa_and_q_to_the_action():
    agent = spf_sac_agent()
    sac, enc = agent.rl, agent.aux.encoder
    batch, params = spf_batch(agent), list(agent.rl.actor.parameters())
    alpha = float(sac.log_alpha.detach().exp())
    with frozen(enc), frozen(sac.critic):
        z_s = enc.state(batch.obs)
        torch.manual_seed(3)
        got = torch.autograd.grad(sac.actor_loss(z_s, enc)[0], params)
        torch.manual_seed(3)
        a, logp = sac.actor(z_s)
        q = sac.critic(enc.state_action(z_s, a)).min(0).values
        want = torch.autograd.grad((alpha * logp - q).mean(), params, retain_graph=True)
        entropy_only = torch.autograd.grad((alpha * logp).mean(), params)
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-6)
    assert max(float((w - e).abs().max()) for w, e in zip(want, entropy_only)) > 1e-4  # Q's part is there


def test_the_sac_update_leaves_the_encoder_frozen_and_its_mode_as_it_was():
    agent = spf_sac_agent()
    enc = agent.aux.encoder.train()
    before = {k: v.clone() for k, v in enc.state_dict().items()}
    agent.rl.update(spf_batch(agent), enc)
    assert all(p.grad is None for p in enc.parameters())
    assert [k for k, v in enc.state_dict().items() if not torch.equal(before[k], v)] == []  # BatchNorm's included
    assert all(m.training for m in enc.modules()) and all(p.requires_grad for p in enc.parameters())


def test_the_replay_ring_bootstraps_truncations_not_terminations():
    buf = ReplayBuffer(8, 1, 1)
    n = 3
    buf.add(np.zeros((n, 1), np.float32), np.zeros((n, 1), np.float32), np.zeros(n, np.float32),
            np.zeros((n, 1), np.float32), np.array([False, True, False]), np.array([False, False, True]),
            np.array([0, 0, 1]))
    assert buf.gather(np.arange(n)).not_done.tolist() == [1.0, 0.0, 1.0]


def hand_gae(rew, value, next_value, terminated, truncated, gamma, lam):
    """GAE row by row: bootstrap unless terminated; the recursion stops at every episode and segment end."""
    adv, running = np.zeros(len(rew)), 0.0
    for t in reversed(range(len(rew))):
        end = terminated[t] or truncated[t] or t == len(rew) - 1
        delta = rew[t] + gamma * (0.0 if terminated[t] else next_value[t]) - value[t]
        running = delta + (0.0 if end else gamma * lam * running)
        adv[t] = running
    return adv


def test_ppo_gae_over_segments_bootstraps_truncations_and_stops_at_every_end(monkeypatch):
    cfg = make_config("Hopper-v5", "ppo", "raw", "small", overrides={"ppo": {"gamma": 0.9, "gae_lambda": 0.7}})
    agent = make_agent(cfg, OBS_DIM, ACT_DIM, device="cpu")
    rng, n = np.random.default_rng(0), 8
    segments = [{"obs": rng.normal(size=(n, OBS_DIM)).astype(np.float32),
                 "act": rng.normal(size=(n, ACT_DIM)).astype(np.float32),
                 "logp": rng.normal(size=n).astype(np.float32), "rew": rng.normal(size=n).astype(np.float32),
                 "next_obs": rng.normal(size=(n, OBS_DIM)).astype(np.float32),
                 "terminated": np.arange(n) == 2, "truncated": np.arange(n) == 5} for _ in range(2)]
    seen = {}
    monkeypatch.setattr(agent.rl, "update", lambda z, a, lp, adv, ret, rng: seen.update(adv=adv, ret=ret) or {})
    agent.ppo_update(segments)
    want_adv, want_ret = [], []
    with torch.no_grad():
        for s in segments:
            v, v_next = (agent.rl.value(agent.obs_norm(torch.from_numpy(s[k]))).double().numpy()
                         for k in ("obs", "next_obs"))
            adv = hand_gae(s["rew"].astype(np.float64), v, v_next, s["terminated"], s["truncated"], 0.9, 0.7)
            want_adv.append(adv), want_ret.append(adv + v)
    np.testing.assert_allclose(seen["adv"].numpy(), np.concatenate(want_adv), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(seen["ret"].numpy(), np.concatenate(want_ret), rtol=1e-5, atol=1e-5)


def test_the_step_keeps_the_raw_sample_for_ppo_and_the_ring_stores_the_clipped_action():
    runner = EnvRunner("Pendulum-v1", 0)
    step = runner.step_with(np.array([3.0], np.float32), -1.5)
    runner.close()
    assert step.act.tolist() == [3.0] and step.logp == -1.5
    rows = step_rows(step, policy_version=0)
    assert rollout_segments([Collected("local", 0, None, rows)])[0]["act"].tolist() == [[3.0]]
    trainer = Trainer(make_config("Pendulum-v1", "ppo", "raw", "small"), 3, 1)
    trainer.store(rows, "local", 0)
    assert trainer.buffer.act[0].tolist() == [1.0]


def test_the_episode_links_follow_each_episode_and_stop_at_its_end():
    buf = ReplayBuffer(8, 1, 1)
    n = 5
    buf.add(np.zeros((n, 1), np.float32), np.zeros((n, 1), np.float32), np.zeros(n, np.float32),
            np.zeros((n, 1), np.float32), np.array([False, False, True, False, False]), np.zeros(n, bool),
            np.array([0, 0, 0, 1, 1]))
    assert buf.next_slot[:n].tolist() == [1, 2, -1, 4, -1]
    assert buf.episode_step[:n].tolist() == [0, 1, 2, 0, 1]


def test_a_link_from_an_overwritten_tail_is_not_followed_into_another_stream():
    """Stream 0's last row is overwritten by stream 1's first row of a new episode (step 0); stream 0's next
    row (its step 1) is then linked from that slot. The window of stream 1's row must not take it."""
    buf = ReplayBuffer(4, 1, 1)

    def add(stream, values, episodes, terminated):
        k = len(values)
        obs = np.array(values, np.float32)[:, None]
        buf.add(obs, np.zeros((k, 1), np.float32), np.zeros(k, np.float32), obs, np.array(terminated),
                np.zeros(k, bool), np.array(episodes), stream=stream)

    add(0, [0.0], [0], [False])                                   # slot 0: stream 0, episode 0, step 0
    add(1, [10.0, 11.0, 12.0, 20.0], [0, 0, 0, 1], [False, False, True, False])  # slots 1-3, then 0: a new episode
    add(0, [1.0], [0], [False])                                   # slot 1: stream 0's step 1, linked from slot 0
    fut, mask = buf.future_windows(np.array([0]), 2)
    assert fut[0, 0, 0] == 20.0
    np.testing.assert_array_equal(mask[0], [1, 0])


def relu_mlp(net: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    linears = [m for m in net if isinstance(m, nn.Linear)]
    for i, lin in enumerate(linears):
        x = x @ lin.weight.T + lin.bias
        x = torch.relu(x) if i < len(linears) - 1 else x
    return x


def test_the_networks_have_the_configured_layers_two_critics_and_gradient_free_targets():
    torch.manual_seed(0)
    sac = SAC(4, 6, 2, SACConfig(hidden=[5, 7]))
    net = sac.actor.net
    assert [(m.in_features, m.out_features) for m in net if isinstance(m, nn.Linear)] == [(4, 5), (5, 7), (7, 4)]
    z = torch.randn(8, 4)
    with torch.no_grad():
        torch.testing.assert_close(net(z), relu_mlp(net, z))
    for critic in (sac.critic, sac.target_critic):
        assert [tuple(w.shape) for w in critic.weights] == [(2, 6, 5), (2, 5, 7), (2, 7, 1)]
        assert [tuple(b.shape) for b in critic.biases] == [(2, 1, 5), (2, 1, 7), (2, 1, 1)]
    assert all(p.requires_grad for p in sac.critic.parameters())
    assert not any(p.requires_grad for p in sac.target_critic.parameters())


def test_the_deterministic_action_is_the_squashed_mean_with_a_zero_log_prob_per_row_on_its_device():
    torch.manual_seed(0)
    actor = SquashedGaussianActor(4, 2, [5])
    z = torch.randn(6, 4)
    with torch.no_grad():
        a, logp = actor(z, deterministic=True)
        torch.testing.assert_close(a, torch.tanh(relu_mlp(actor.net, z)[:, :2]))
    assert torch.equal(logp, torch.zeros(6))
    # meta tensors (shapes without data): a log-prob made on the CPU beside them shows as a device mismatch
    _, logp = actor.to("meta")(torch.zeros(6, 4, device="meta"), deterministic=True)
    assert logp.device.type == "meta" and logp.shape == (6,)
