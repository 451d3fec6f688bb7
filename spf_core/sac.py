"""Soft actor-critic on learned representations: actor on z_s, twin critics on z_sa.

Twin Q with a learned temperature (target entropy -|A|), Polyak-averaged target critics. The
SPF authors used SAC-v1 (value net, fixed reward scale); this modern SAC is shared by the raw,
OFE and SPF variants, so comparisons between them stay fair.

The encoder belongs to the auxiliary task. Here it is used frozen (no parameter gradients, eval
mode): RL gradients never reach it, yet the actor loss still differentiates through phi_sa with
respect to the action.
"""
from __future__ import annotations

import contextlib
import copy
import math
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .buffers import Batch
from .config import SACConfig
from .optim import adam, step

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
Noise = Callable[[tuple[int, ...]], np.ndarray]  # standard normal float32 draws of a shape
NumpySampler = Callable[[np.ndarray, bool, Noise], tuple[np.ndarray, np.ndarray]]  # (out, deterministic, noise)


def mlp(in_dim: int, hidden: list[int], out_dim: int, act: type[nn.Module] = nn.ReLU) -> nn.Sequential:
    dims = [in_dim, *hidden]
    layers: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:]):
        layers += [nn.Linear(a, b), act()]
    layers.append(nn.Linear(dims[-1], out_dim))
    return nn.Sequential(*layers)


class SquashedGaussianActor(nn.Module):
    """pi(a|z_s): tanh of a diagonal Gaussian; actions in [-1, 1]."""

    def __init__(self, in_dim: int, act_dim: int, hidden: list[int]):
        super().__init__()
        self.net = mlp(in_dim, hidden, 2 * act_dim)

    def forward(self, z_s: torch.Tensor, deterministic: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(z_s).float().chunk(2, dim=-1)  # sampling and log-probs in fp32 under bf16
        if deterministic:
            return torch.tanh(mean), torch.zeros(mean.shape[0], device=mean.device)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)
        std = log_std.exp()
        u = mean + std * torch.randn_like(mean)
        a = torch.tanh(u)
        # log N(u) minus the tanh Jacobian, in the numerically stable softplus form.
        logp = (-0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        logp = logp - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return a, logp

    def numpy_head(self) -> tuple[nn.Module, NumpySampler]:
        """The module whose output `NumpyPolicy` computes, and its sampling in numpy."""
        return self.net, squashed_gaussian_numpy


def squashed_gaussian_numpy(out: np.ndarray, deterministic: bool, noise: Noise) -> tuple[np.ndarray, np.ndarray]:
    """`SquashedGaussianActor.forward` on the net's output, in numpy (the actors' hot path)."""
    mean, log_std = np.split(out, 2, axis=-1)
    if deterministic:
        return np.tanh(mean), np.zeros(len(mean), np.float32)
    log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (np.tanh(log_std) + 1)
    eps = noise(mean.shape)
    u = mean + np.exp(log_std) * eps
    logp = (-0.5 * eps ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    logp -= (2 * (math.log(2) - u - np.logaddexp(0.0, -2 * u))).sum(-1)
    return np.tanh(u), logp.astype(np.float32)


class TwinCritic(nn.Module):
    """Two Q heads as one ensemble: each layer is a batched matmul over the two critics."""

    def __init__(self, in_dim: int, hidden: list[int], n: int = 2):
        super().__init__()
        dims = [in_dim, *hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in zip(dims[:-1], dims[1:]):
            w = torch.empty(n, a, b)
            for i in range(n):
                lin = nn.Linear(a, b)  # PyTorch's default init, per critic
                w[i] = lin.weight.detach().T
            self.weights.append(nn.Parameter(w))
            biases = torch.stack([nn.Linear(a, b).bias.detach() for _ in range(n)])
            self.biases.append(nn.Parameter(biases.unsqueeze(1)))
        self.n = n

    def forward(self, z_sa: torch.Tensor) -> torch.Tensor:
        """[B, in] -> [n, B]."""
        x = z_sa.unsqueeze(0).expand(self.n, -1, -1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = F.relu(x)
        return x.squeeze(-1).float()  # Q in fp32 under bf16 autocast


def twin_q_loss(critic: TwinCritic, target_q: Callable[[Batch, nn.Module], torch.Tensor], batch: Batch,
                encoder: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
    """(twin-Q TD loss against ``target_q(batch, encoder)``, z_s of batch.obs); the encoder and the TD target
    carry no gradient."""
    with torch.no_grad():
        z_s = encoder.state(batch.obs)
        z_sa = encoder.state_action(z_s, batch.act)
        target = target_q(batch, encoder)
    q = critic(z_sa)
    return F.mse_loss(q, target.expand_as(q), reduction="none").mean(1).sum(), z_s


@contextlib.contextmanager
def frozen(*modules: nn.Module):
    """No parameter gradients and eval mode inside; restores both after."""
    saved = [(m, m.training, [p.requires_grad for p in m.parameters()]) for m in modules]
    for m in modules:
        m.eval()
        m.requires_grad_(False)
    try:
        yield
    finally:
        for m, training, flags in saved:
            m.train(training)
            for p, flag in zip(m.parameters(), flags):
                p.requires_grad_(flag)


class SAC(nn.Module):
    """Twin-Q SAC. `update(batch, encoder)` does one critic, actor and temperature step."""

    def __init__(self, z_s_dim: int, z_sa_dim: int, act_dim: int, cfg: SACConfig):
        super().__init__()
        self.cfg = cfg
        self.actor = SquashedGaussianActor(z_s_dim, act_dim, cfg.hidden)
        self.critic = TwinCritic(z_sa_dim, cfg.hidden)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(cfg.init_alpha)))
        self.target_entropy = -float(act_dim)
        self.actor_opt = adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.critic_opt = adam(self.critic.parameters(), lr=cfg.critic_lr)
        self.alpha_opt = adam([self.log_alpha], lr=cfg.alpha_lr)

    def update(self, batch: Batch, encoder: nn.Module) -> dict[str, float]:
        """Critic step, then actor step (on the updated critic), temperature step, Polyak.

        `critic_loss` and `actor_loss` are the forward passes (what `train.compile` compiles); the
        optimiser steps stay here.
        """
        with frozen(encoder):
            loss, z_s = self.critic_loss(batch, encoder)
            critic_loss = step(self.critic_opt, loss)
            with frozen(self.critic):
                loss, logp = self.actor_loss(z_s, encoder)
            actor_loss = step(self.actor_opt, loss)
        logp = logp.detach()
        alpha_loss = self.alpha_step(logp)
        self.polyak()
        return {"critic_loss": critic_loss, "actor_loss": actor_loss, "alpha_loss": alpha_loss,
                "alpha": float(self.log_alpha.detach().exp()), "entropy": float(-logp.mean())}

    def critic_loss(self, batch: Batch, encoder: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
        return twin_q_loss(self.critic, self.target_q, batch, encoder)

    def actor_loss(self, z_s: torch.Tensor, encoder: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
        """(E[alpha log pi - min Q], log pi); gradients reach the actor only (critic and encoder frozen)."""
        alpha = self.log_alpha.detach().exp()
        a, logp = self.actor(z_s)
        q = self.critic(encoder.state_action(z_s, a)).min(0).values
        return (alpha * logp - q).mean(), logp

    def target_q(self, batch: Batch, encoder: nn.Module) -> torch.Tensor:
        alpha = self.log_alpha.detach().exp()
        z_s_next = encoder.state(batch.next_obs)
        a_next, logp_next = self.actor(z_s_next)
        q_next = self.target_critic(encoder.state_action(z_s_next, a_next)).min(0).values - alpha * logp_next
        return batch.rew + self.cfg.gamma * batch.not_done * q_next

    def alpha_step(self, logp: torch.Tensor) -> float:
        return step(self.alpha_opt, -(self.log_alpha * (logp + self.target_entropy)).mean())

    @torch.no_grad()
    def polyak(self) -> None:
        for t, o in zip(self.target_critic.parameters(), self.critic.parameters()):
            t.lerp_(o, self.cfg.tau)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_opt, "critic": self.critic_opt, "alpha": self.alpha_opt}

