"""Clipped PPO with GAE on learned state features z_s (actor and critic both read z_s).

Original-paper choices: tanh MLPs (64, 64), state-independent log std, GAE(0.95), clip 0.2,
10 epochs, advantage normalisation, gradient clipping 0.5. The encoder is fixed during a PPO
update, so z_s is computed once per rollout (RL gradients never reach it).
"""
from __future__ import annotations

import math
from functools import cached_property

import numpy as np
import torch
from torch import nn

from .buffers import compute_gae
from .config import PPOConfig
from .optim import FlatAdam
from .sac import Noise, NumpySampler, mlp

LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


class GaussianActor(nn.Module):
    """pi(a|z_s) = N(mean(z_s), exp(log_std)); actions are clipped to [-1, 1] by the env side only."""

    def __init__(self, in_dim: int, act_dim: int, hidden: list[int]):
        super().__init__()
        self.mean = mlp(in_dim, hidden, act_dim, act=nn.Tanh)
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    def distribution(self, z_s: torch.Tensor) -> torch.distributions.Normal:
        # fp32 under bf16 autocast; no argument validation: its checks cost more than the rest of a minibatch's
        # distribution maths, and the mean and std here are finite and positive by construction.
        return torch.distributions.Normal(self.mean(z_s).float(), self.log_std.exp(), validate_args=False)

    def forward(self, z_s: torch.Tensor, deterministic: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        dist = self.distribution(z_s)
        a = dist.mean if deterministic else dist.sample()
        return a, dist.log_prob(a).sum(-1)

    def log_prob(self, z_s: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """log pi(act|z_s) summed over the action's dimensions: Normal.log_prob's maths in a third of its ops."""
        z = (act - self.mean(z_s).float()) * (-self.log_std).exp()
        return -0.5 * z.square().sum(-1) - (self.log_std.sum() + LOG_SQRT_2PI * act.shape[-1])

    def numpy_head(self) -> tuple[nn.Module, NumpySampler]:
        """The module whose output `NumpyPolicy` computes, and its sampling in numpy (the log std as it is now)."""
        log_std = self.log_std.detach().to("cpu", torch.float32).numpy().copy()

        def sample(mean: np.ndarray, deterministic: bool, noise: Noise) -> tuple[np.ndarray, np.ndarray]:
            eps = np.zeros_like(mean) if deterministic else noise(mean.shape)
            a = mean + np.exp(log_std) * eps
            logp = (-0.5 * eps ** 2 - log_std - LOG_SQRT_2PI).sum(-1)
            return a.astype(np.float32), logp.astype(np.float32)
        return self.mean, sample

    def entropy(self) -> torch.Tensor:
        """The policy's entropy, the same at every state (its std does not depend on z_s)."""
        return self.log_std.sum() + (0.5 + LOG_SQRT_2PI) * self.log_std.numel()


STATS = ("loss", "policy_loss", "value_loss", "entropy", "clip_frac", "approx_kl")


class PPO(nn.Module):
    """`update(rollout)` runs the PPO epochs on one complete rollout of feature tensors."""

    def __init__(self, z_s_dim: int, act_dim: int, cfg: PPOConfig):
        super().__init__()
        self.cfg = cfg
        self.actor = GaussianActor(z_s_dim, act_dim, cfg.hidden)
        self.critic = mlp(z_s_dim, cfg.hidden, 1, act=nn.Tanh)

    @cached_property
    def opt(self) -> FlatAdam:
        """Built on first use, once the agent has put the networks on their device (FlatAdam's views)."""
        return FlatAdam([*self.actor.parameters(), *self.critic.parameters()], lr=self.cfg.lr, eps=1e-5)

    def value(self, z_s: torch.Tensor) -> torch.Tensor:
        return self.critic(z_s).squeeze(-1).float()

    def advantages(self, z_s: torch.Tensor, z_next: torch.Tensor, rew: torch.Tensor, terminated: torch.Tensor,
                   cut: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            return compute_gae(rew, self.value(z_s), self.value(z_next), terminated, cut,
                               self.cfg.gamma, self.cfg.gae_lambda)

    def update(self, z_s: torch.Tensor, act: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor,
               ret: torch.Tensor, rng: np.random.Generator) -> dict[str, float]:
        n, mb = len(adv), min(self.cfg.minibatch, len(adv))
        # One table of the rollout, so a minibatch is one gather, its columns views of it.
        table = torch.cat([z_s.float(), act, logp_old[:, None], adv[:, None], ret[:, None]], 1)
        widths = [z_s.shape[1], act.shape[1], 1, 1, 1]
        sums, steps = torch.zeros(len(STATS), device=z_s.device), 0
        for _ in range(self.cfg.epochs):
            perm = torch.from_numpy(rng.permutation(n)).to(z_s.device)
            for start in range(0, n - mb + 1, mb):
                z, a, lp, ad, rt = table[perm[start:start + mb]].split(widths, 1)
                sums += self.minibatch_step(z, a, lp.squeeze(1), ad.squeeze(1), rt.squeeze(1))
                steps += 1
        return dict(zip(STATS, (sums / max(steps, 1)).tolist()))

    def minibatch_step(self, z_s, act, logp_old, adv, ret) -> torch.Tensor:
        """One clipped-PPO gradient step; its statistics as a tensor in `STATS` order (summed without a read
        per minibatch)."""
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        log_ratio = self.actor.log_prob(z_s, act) - logp_old
        ratio = log_ratio.exp()
        clip = self.cfg.clip
        unclipped, clipped = -adv * ratio, -adv * ratio.clamp(1 - clip, 1 + clip)
        # max(unclipped, clipped) as a where: max's backward splits ties in halves (every ratio inside the clip
        # range is a tie): 330 us a minibatch step against ~40 us for the where's (profiled), for the same gradient.
        policy_loss = torch.where(unclipped > clipped, unclipped, clipped).mean()
        value_loss = 0.5 * (self.value(z_s) - ret).square().mean()
        entropy = self.actor.entropy()
        loss = policy_loss + self.cfg.vf_coef * value_loss - self.cfg.ent_coef * entropy
        total = self.opt.step(loss, self.cfg.max_grad_norm)  # NaN: skipped as non-finite
        with torch.no_grad():
            kl = ((ratio - 1) - log_ratio).mean()
            clip_frac = ((ratio - 1).abs() > clip).float().mean()
            return torch.stack([loss.new_tensor(total), policy_loss, value_loss, entropy, clip_frac, kl]).float()

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"ppo": self.opt}

