"""Clipped PPO with GAE on learned state features z_s (actor and critic both read z_s).

Original-paper choices: tanh MLPs (64, 64), state-independent log std, GAE(0.95), clip 0.2,
10 epochs, advantage normalisation, gradient clipping 0.5. The encoder is fixed during a PPO
update, so z_s is computed once per rollout (RL gradients never reach it).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .buffers import compute_gae
from .config import PPOConfig
from .optim import adam, step
from .sac import mlp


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


class PPO(nn.Module):
    """`update(rollout)` runs the PPO epochs on one complete rollout of feature tensors."""

    def __init__(self, z_s_dim: int, act_dim: int, cfg: PPOConfig):
        super().__init__()
        self.cfg = cfg
        self.actor = GaussianActor(z_s_dim, act_dim, cfg.hidden)
        self.critic = mlp(z_s_dim, cfg.hidden, 1, act=nn.Tanh)
        self.params = list(self.actor.parameters()) + list(self.critic.parameters())  # walked once, not per minibatch
        self.opt = adam(self.params, lr=cfg.lr, eps=1e-5)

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
        stats = {"loss": 0.0, "policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "clip_frac": 0.0, "approx_kl": 0.0}
        steps = 0
        for _ in range(self.cfg.epochs):
            perm = torch.from_numpy(rng.permutation(n)).to(z_s.device)
            for start in range(0, n - mb + 1, mb):
                idx = perm[start:start + mb]
                for key, value in self.minibatch_step(z_s[idx], act[idx], logp_old[idx], adv[idx], ret[idx]).items():
                    stats[key] += value
                steps += 1
        return {k: v / max(steps, 1) for k, v in stats.items()}

    def minibatch_step(self, z_s, act, logp_old, adv, ret) -> dict[str, float]:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        dist = self.actor.distribution(z_s)
        logp = dist.log_prob(act).sum(-1)
        log_ratio = logp - logp_old
        ratio = log_ratio.exp()
        clip = self.cfg.clip
        policy_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - clip, 1 + clip)).mean()
        value_loss = 0.5 * ((self.value(z_s) - ret) ** 2).mean()
        entropy = dist.entropy().sum(-1).mean()
        loss = policy_loss + self.cfg.vf_coef * value_loss - self.cfg.ent_coef * entropy
        total = step(self.opt, loss, self.cfg.max_grad_norm, self.params)  # NaN: skipped as non-finite
        with torch.no_grad():
            kl = ((ratio - 1) - log_ratio).mean()
            clip_frac = ((ratio - 1).abs() > clip).float().mean()
        return {"loss": total, "policy_loss": policy_loss.item(), "value_loss": value_loss.item(),
                "entropy": entropy.item(), "clip_frac": float(clip_frac), "approx_kl": float(kl)}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"ppo": self.opt}

