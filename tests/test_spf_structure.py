"""SPF's and OFE's targets, losses and target EMA against independent computations.

Exact checks, no learning: the TD target equals the DTFT recursion computed here from the *target* modules'
weights (so a target network replaced by the online one fails); the freqloss splits the rows as the paper
says and projects the target side with the target projection; the EMA moves every target parameter by
exactly tau toward the online one, only on the scheduled main-loop updates.
"""
import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from spf_core.agent import make_agent
from spf_core.auxiliary import FourierSequence, NextStateRegression
from spf_core.buffers import ReplayBuffer
from spf_core.config import AuxConfig, make_config

pytestmark = pytest.mark.quick

OBS_DIM, ACT_DIM = 11, 3


def random_buffer(n: int = 256, seed: int = 0, terminated_every: int = 0) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    terminated = np.zeros(n, bool)
    if terminated_every:
        terminated[::terminated_every] = True
    buf = ReplayBuffer(n, OBS_DIM, ACT_DIM)
    buf.add(rng.normal(3.0, 2.0, (n, OBS_DIM)).astype(np.float32), rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32),
            rng.normal(size=n).astype(np.float32), rng.normal(3.0, 2.0, (n, OBS_DIM)).astype(np.float32),
            terminated, np.zeros(n, bool), np.arange(n))
    return buf


def spf_agent(kind: str = "spf", **aux):
    return make_agent(make_config("Hopper-v5", "sac", kind, "small", overrides={"aux": aux}), OBS_DIM, ACT_DIM,
                      device="cpu")


def perturb_online(aux, scale: float = 0.2, seed: int = 0) -> None:
    """Move the online networks away from their targets (at construction they are equal)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in aux.online_parameters():
            p.add_(scale * torch.randn(p.shape, generator=gen))


def with_weights_of(online: torch.nn.Module, target: torch.nn.Module) -> torch.nn.Module:
    """A train-mode copy of the online module carrying the target's parameters: in train mode BatchNorm
    normalises with the batch's statistics, which is what the targets do."""
    twin = copy.deepcopy(online).train()
    with torch.no_grad():
        for name, p in target.named_parameters():
            twin.get_parameter(name).copy_(p)
    return twin


def dtft_recursion(next_state, next_re, next_im, not_done, gamma: float, L: int):
    """Y = s_{t+1} + m gamma e^{-j w_k} F, in complex128."""
    w = 2 * np.pi * np.arange(L // 2 + 1) / L
    phasor = (gamma * np.exp(-1j * w))[None, :, None]
    f = next_re.double().numpy() + 1j * next_im.double().numpy()
    y = next_state.double().numpy()[:, None, :] + not_done.double().numpy()[:, None, None] * phasor * f
    return y.real, y.imag


@pytest.mark.parametrize("kind", ["spf", "rewft"])  # the signal: the next state; the reward
def test_td_target_is_the_dtft_recursion_on_the_target_networks_weights(kind):
    agent = spf_agent(kind)
    aux: FourierSequence = agent.aux
    perturb_online(aux)
    batch = agent.sample(random_buffer(terminated_every=5), 64)
    assert 0 < float(batch.not_done.sum()) < 64, "the batch mixes terminated and bootstrapped rows"
    a_next = torch.rand(64, ACT_DIM) * 2 - 1
    y_re, y_im = aux.td_target(batch, lambda s: a_next)
    encoder = with_weights_of(aux.encoder, aux.target_encoder)
    predictor = with_weights_of(aux.predictor, aux.target_predictor)
    with torch.no_grad():
        f_re, f_im = predictor(encoder.state_action(encoder.state(batch.next_obs), a_next))
    signal = batch.rew[:, None] if kind == "rewft" else batch.next_obs
    want_re, want_im = dtft_recursion(signal, f_re, f_im, batch.not_done, aux.cfg.gamma, aux.cfg.L)
    assert y_re.shape == want_re.shape == (64, aux.rows, signal.shape[1])
    np.testing.assert_allclose(y_re.numpy(), want_re, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(y_im.numpy(), want_im, rtol=1e-5, atol=1e-4)
    with torch.no_grad():  # the check can fail: the online networks give another target
        o_re, o_im = aux.predictor(aux.encoder.state_action(aux.encoder.state(batch.next_obs), a_next))
    assert np.abs(dtft_recursion(signal, o_re, o_im, batch.not_done, aux.cfg.gamma, aux.cfg.L)[0]
                  - want_re).max() > 1e-2


def negative_row_cosine(y, f) -> torch.Tensor:
    return -F.cosine_similarity(y, f, dim=-1, eps=1e-6).mean()


def test_freqloss_compares_edge_rows_raw_and_middle_rows_through_the_target_projection():
    agent = spf_agent()
    aux: FourierSequence = agent.aux
    perturb_online(aux)
    gen = torch.Generator().manual_seed(1)
    y, f = (torch.randn(32, aux.rows, OBS_DIM, generator=gen) for _ in range(2))
    e, K = aux.edge, aux.rows
    assert 0 < e and K - 2 * e > 0
    target_projection = with_weights_of(aux.projection, aux.target_projection)
    with torch.no_grad():
        got = aux.part_loss(y, f)
        mid = lambda t: t[:, e:K - e].flatten(1)  # noqa: E731
        projected = negative_row_cosine(target_projection(mid(y)), aux.projection2(aux.projection(mid(f))))
        want = projected + negative_row_cosine(y[:, :e], f[:, :e]) + negative_row_cosine(y[:, K - e:], f[:, K - e:])
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("pretraining", [True, False])
def test_ema_moves_every_target_parameter_by_exactly_tau_on_scheduled_main_loop_updates(pretraining):
    K, tau = 3, 0.25
    agent = spf_agent(target_interval=K, tau=tau)
    aux: FourierSequence = agent.aux
    buffer = random_buffer()
    pairs = aux.target_modules()
    assert len(pairs) == 3  # encoder, predictor, projection
    for update in range(1, 2 * K + 1):
        before = [[t.detach().clone() for t in target.parameters()] for target, _ in pairs]
        agent.aux_step(buffer, pretraining=pretraining)
        scheduled = not pretraining and update % K == 0
        for (target, online), old in zip(pairs, before):
            for t, o, b in zip(target.parameters(), online.parameters(), old):
                want = b + tau * (o.detach() - b) if scheduled else b
                torch.testing.assert_close(t.detach(), want, rtol=0, atol=1e-6)
    assert int(aux.main_updates) == (0 if pretraining else 2 * K)
    assert any(not torch.equal(t, o) for t, o in zip(aux.target_encoder.parameters(), aux.encoder.parameters()))



def test_every_update_counts_once_and_one_without_the_pretraining_flag_is_a_main_loop_update():
    """The fixed-data study and the analytic oscillator call `update` without the flag: theirs are main-loop
    updates, each moving the targets on the schedule."""
    agent = spf_agent(target_interval=1, tau=0.5)
    aux: FourierSequence = agent.aux
    perturb_online(aux)
    batch = agent.sample(random_buffer(), 64)
    before = [t.detach().clone() for t in aux.target_encoder.parameters()]
    aux.update(batch, agent.next_action)
    assert (int(aux.updates), int(aux.main_updates)) == (1, 1)
    assert not all(torch.equal(t, b) for t, b in zip(aux.target_encoder.parameters(), before))
    aux.update(batch, agent.next_action, pretraining=True)
    assert (int(aux.updates), int(aux.main_updates)) == (2, 1)

def test_the_paper_defaults_of_the_spf_target():
    cfg = AuxConfig()
    assert (cfg.gamma, cfg.L, cfg.tau, cfg.target_interval, cfg.edge_rows) == (0.99, 128, 0.01, 1000, 15)
    assert (cfg.projection_dim, cfg.distance, cfg.target_networks) == (512, "cosine", True)


def test_ofe_regresses_the_next_states_first_target_dims():
    cfg = make_config("Hopper-v5", "sac", "ofe", "small", overrides={"aux": {"ofe_target_dims": 5}})
    agent = make_agent(cfg, OBS_DIM, ACT_DIM, device="cpu")
    aux: NextStateRegression = agent.aux
    assert aux.head.out_features == 5
    batch = agent.sample(random_buffer(), 64)
    with torch.no_grad():
        loss, _ = aux.loss(batch, agent.next_action)
        pred = aux.head(aux.encoder.state_action(aux.encoder.state(batch.obs), batch.act))
    torch.testing.assert_close(loss, ((pred - batch.next_obs[:, :5]) ** 2).mean())
    assert float(((pred - batch.obs[:, :5]) ** 2).mean() - loss) ** 2 > 1e-6  # s_t would give another loss
