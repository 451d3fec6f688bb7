"""Update semantics of the agent: gradient isolation, target EMA, every variant on a real MuJoCo env."""
import numpy as np
import pytest
import torch

from spf_core.agent import Agent, make_agent
from spf_core.auxiliary import FourierSequence
from spf_core.buffers import ReplayBuffer
from spf_core.checkpoint import state_hash
from spf_core.config import ABLATIONS, AUX_KINDS, make_config
from spf_core.envs import EnvRunner, env_dims, uniform_policy
from spf_core.loop import LocalTrainer


def filled_buffer(env_id: str, steps: int, seed: int = 0) -> ReplayBuffer:
    obs_dim, act_dim = env_dims(env_id)
    buf = ReplayBuffer(10_000, obs_dim, act_dim)
    runner, policy = EnvRunner(env_id, seed), uniform_policy(np.random.default_rng(seed), act_dim)
    for _ in range(steps):
        s = runner.step(policy)
        buf.add(s.obs[None], s.act[None], np.array([s.rew]), s.next_obs[None], np.array([s.terminated]),
                np.array([s.truncated]), np.array([s.episode]))
    return buf


def small(algo="sac", kind="spf", env="Hopper-v5", **over):
    return make_config(env, algo, kind, "small", overrides=over)


def snapshot(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def changed(before: dict, module: torch.nn.Module) -> list[str]:
    return [k for k, v in module.state_dict().items() if not torch.equal(before[k], v)]


@pytest.fixture(scope="module")
def hopper_buffer():
    return filled_buffer("Hopper-v5", 600)


def test_rl_update_leaves_encoder_unchanged(hopper_buffer):
    agent = make_agent(small(), *env_dims("Hopper-v5"), device="cpu")
    enc = snapshot(agent.aux.encoder)
    actor = snapshot(agent.rl.actor)
    agent.rl.update(agent.sample(hopper_buffer, 64), agent.aux.encoder)
    assert changed(enc, agent.aux.encoder) == []  # neither weights nor BatchNorm statistics
    assert changed(actor, agent.rl.actor)  # the update itself did happen


def test_aux_update_leaves_targets_unchanged_between_ema(hopper_buffer):
    agent = make_agent(small(aux={"target_interval": 1000}), *env_dims("Hopper-v5"), device="cpu")
    aux: FourierSequence = agent.aux
    targets = {name: snapshot(m) for name, m in [("enc", aux.target_encoder), ("pred", aux.target_predictor),
                                                   ("proj", aux.target_projection)]}
    online = snapshot(aux.encoder)
    for _ in range(3):
        agent.aux_step(hopper_buffer)
    for name, m in [("enc", aux.target_encoder), ("pred", aux.target_predictor), ("proj", aux.target_projection)]:
        assert changed(targets[name], m) == [], name
    assert changed(online, aux.encoder)


def test_ema_applies_exactly_every_k_updates_with_tau(hopper_buffer):
    K, tau = 4, 0.3
    agent = make_agent(small(aux={"target_interval": K, "tau": tau}), *env_dims("Hopper-v5"), device="cpu")
    aux: FourierSequence = agent.aux
    name = "phi_s.0.linear.weight"
    for update in range(1, 2 * K + 1):
        before = aux.target_encoder.state_dict()[name].clone()
        agent.aux_step(hopper_buffer)
        after = aux.target_encoder.state_dict()[name]
        if update % K:
            assert torch.equal(before, after), update
        else:
            expected = before + tau * (aux.encoder.state_dict()[name] - before)
            torch.testing.assert_close(after, expected, rtol=0, atol=1e-6)


def td_target_gradients(agent: Agent, buffer: ReplayBuffer) -> dict[str, float]:
    """|d sum(TD target) / d p| per online aux parameter: how much the target itself trains each one."""
    aux = agent.aux
    aux.zero_grad(set_to_none=True)
    y_re, y_im = aux.td_target(agent.sample(buffer, 32), agent.next_action)
    if y_re.requires_grad:
        (y_re.sum() + y_im.sum()).backward()
    return {n: 0.0 if p.grad is None else float(p.grad.abs().sum()) for n, p in aux.named_parameters()
            if p.requires_grad}


def test_notarg_has_no_target_networks_and_gradients_flow_through_target(hopper_buffer):
    agent = make_agent(small(aux={"target_networks": False}), *env_dims("Hopper-v5"), device="cpu")
    assert not any(n.startswith("target_") for n, _ in agent.aux.named_parameters())
    grads = td_target_gradients(agent, hopper_buffer)
    # Without target networks the TD target is the online encoder + predictor at (s', a'): it is trained too.
    assert any(g > 0 for n, g in grads.items() if n.startswith("encoder.")), grads
    assert any(g > 0 for n, g in grads.items() if n.startswith("predictor.")), grads


def test_with_target_networks_no_gradient_flows_through_the_td_target(hopper_buffer):
    agent = make_agent(small(), *env_dims("Hopper-v5"), device="cpu")
    assert all(g == 0.0 for g in td_target_gradients(agent, hopper_buffer).values())


VARIANTS = [(algo, aux, ()) for algo in ("sac", "ppo") for aux in AUX_KINDS]
VARIANTS += [("sac", "spf", (ab,)) for ab in ABLATIONS]
VARIANTS += [("td3", aux, ()) for aux in ("raw", "ofe", "spf")]


@pytest.mark.parametrize("algo,aux,ablations", VARIANTS,
                         ids=lambda v: v if isinstance(v, str) else "-".join(v) or "base")
def test_every_variant_trains_with_finite_loss(algo, aux, ablations):
    cfg = make_config("HalfCheetah-v5", algo, aux, "small", ablations=ablations, overrides={
        "train": {"total_steps": 160, "warmup_steps": 64, "pretrain_updates": 3, "eval_interval": 10_000},
        "ppo": {"rollout_steps": 48, "epochs": 1, "aux_interval": 4}, "aux": {"batch_size": 32},
        "sac": {"batch_size": 32}, "td3": {"batch_size": 32}})
    trainer = LocalTrainer(cfg)
    trainer.run()
    losses = {k: v for k, v in trainer.trainer.metrics.items() if "loss" in k}
    assert losses, "no loss was reported"
    assert all(np.isfinite(v) for v in losses.values()), losses
    assert int(trainer.agent.rl_updates) > 0
    if aux != "raw":
        assert "aux_loss" in losses


@pytest.mark.parametrize("n", [2, 3, 5])
def test_stan_predicts_n_future_states(n, hopper_buffer):
    cfg = small(kind="stan", aux={"n_future": n})
    agent = make_agent(cfg, *env_dims("Hopper-v5"), device="cpu")
    assert agent.aux.head[-1].out_features == n * env_dims("Hopper-v5")[0]
    assert np.isfinite(agent.aux_step(hopper_buffer)["aux_loss"])


@pytest.mark.quick
def test_an_agent_draws_from_its_own_stream_and_leaves_the_callers_alone():
    """No global seeding: building, acting and updating leave torch's RNG as the caller had it, and two
    agents of one seed do the same updates whatever the caller draws between them (the stream is checkpointed
    with the agent, so a resumed or reproduced run draws the same numbers)."""
    cfg, buffer = small(kind="spf", env="Pendulum-v1"), filled_buffer("Pendulum-v1", 300)
    torch.manual_seed(123)
    before = torch.get_rng_state()
    first = make_agent(cfg, 3, 1)
    first.act(np.zeros(3, np.float32))
    first.rl_step(buffer)
    assert torch.equal(torch.get_rng_state(), before)
    second = make_agent(cfg, 3, 1)
    second.act(np.zeros(3, np.float32))
    torch.rand(1000)  # the caller's own draws
    second.rl_step(buffer)
    assert state_hash(first) == state_hash(second)
    with first.own_rng():  # an update inside an update draws on, it does not start the stream again
        outer = torch.rand(3)
        with first.own_rng():
            inner = torch.rand(3)
    with second.own_rng():
        assert torch.equal(torch.cat([outer, inner]), torch.rand(6))
