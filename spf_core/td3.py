"""TD3 (Fujimoto et al. 2018) on learned representations: deterministic actor on z_s, twin critics on z_sa.

The off-policy learner the OFENet paper used beside SAC, as its authors wrote it: clipped double Q, target
policy smoothing (Gaussian noise of std `policy_noise` clipped to `noise_clip` on the target actor's action),
and one actor and target update per `policy_delay` critic updates; actors explore with Gaussian noise of std
`exploration_noise`. The encoder is used as SAC uses it: frozen (RL gradients never reach it), the actor's
loss differentiating through phi_sa with respect to the action. The twin critic is SAC's ensemble.

A new algorithm family in one module: the agent below plus its line in `spf_core.families`.
"""
from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from .agent import OffPolicyAgent
from .buffers import Batch
from .config import RunConfig, TD3Config
from .optim import adam, step
from .sac import Noise, NumpySampler, TwinCritic, frozen, mlp, twin_q_loss


class DeterministicActor(nn.Module):
    """mu(z_s) = tanh(net(z_s)); sampling adds exploration noise and clips to [-1, 1]. Its log-prob is 0: no
    update of TD3's reads one."""

    def __init__(self, in_dim: int, act_dim: int, hidden: list[int], noise: float):
        super().__init__()
        self.net = mlp(in_dim, hidden, act_dim)
        self.noise = noise

    def forward(self, z_s: torch.Tensor, deterministic: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        a = torch.tanh(self.net(z_s).float())
        if not deterministic:
            a = (a + self.noise * torch.randn_like(a)).clamp(-1.0, 1.0)
        return a, torch.zeros(a.shape[0], device=a.device)

    def numpy_head(self) -> tuple[nn.Module, NumpySampler]:
        """The module whose output `NumpyPolicy` computes, and its sampling in numpy."""
        std = self.noise

        def sample(out: np.ndarray, deterministic: bool, noise: Noise) -> tuple[np.ndarray, np.ndarray]:
            a = np.tanh(out)
            if not deterministic:
                a = np.clip(a + std * noise(a.shape), -1.0, 1.0)
            return a.astype(np.float32), np.zeros(len(a), np.float32)
        return self.net, sample


class TD3(nn.Module):
    """`update(batch, encoder)`: a critic step; every `policy_delay`-th one an actor step and the targets' EMA."""

    def __init__(self, z_s_dim: int, z_sa_dim: int, act_dim: int, cfg: TD3Config):
        super().__init__()
        self.cfg = cfg
        self.actor = DeterministicActor(z_s_dim, act_dim, cfg.hidden, cfg.exploration_noise)
        self.critic = TwinCritic(z_sa_dim, cfg.hidden)
        self.target_actor = copy.deepcopy(self.actor).requires_grad_(False)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_opt = adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.critic_opt = adam(self.critic.parameters(), lr=cfg.critic_lr)
        self.register_buffer("critic_updates", torch.zeros((), dtype=torch.int64))  # the delay's clock, checkpointed

    def update(self, batch: Batch, encoder: nn.Module) -> dict[str, float]:
        with frozen(encoder):
            loss, z_s = self.critic_loss(batch, encoder)
            metrics = {"critic_loss": step(self.critic_opt, loss)}
            self.critic_updates += 1
            if int(self.critic_updates) % self.cfg.policy_delay == 0:
                with frozen(self.critic):
                    metrics["actor_loss"] = step(self.actor_opt, self.actor_loss(z_s, encoder))
                self.polyak()
        return metrics

    def critic_loss(self, batch: Batch, encoder: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
        return twin_q_loss(self.critic, self.target_q, batch, encoder)

    def target_q(self, batch: Batch, encoder: nn.Module) -> torch.Tensor:
        """r + gamma * (1 - terminated) * min Q'(s', mu'(s') + clipped noise): no bootstrap past a termination."""
        z_s_next = encoder.state(batch.next_obs)
        a_next, _ = self.target_actor(z_s_next, deterministic=True)
        smoothing = (torch.randn_like(a_next) * self.cfg.policy_noise).clamp(-self.cfg.noise_clip, self.cfg.noise_clip)
        a_next = (a_next + smoothing).clamp(-1.0, 1.0)
        q_next = self.target_critic(encoder.state_action(z_s_next, a_next)).min(0).values
        return batch.rew + self.cfg.gamma * batch.not_done * q_next

    def actor_loss(self, z_s: torch.Tensor, encoder: nn.Module) -> torch.Tensor:
        """-Q1(s, mu(s)); gradients reach the actor only (critic and encoder frozen)."""
        a, _ = self.actor(z_s, deterministic=True)
        return -self.critic(encoder.state_action(z_s, a))[0].mean()

    @torch.no_grad()
    def polyak(self) -> None:
        for target, online in ((self.target_actor, self.actor), (self.target_critic, self.critic)):
            for t, o in zip(target.parameters(), online.parameters()):
                t.lerp_(o, self.cfg.tau)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_opt, "critic": self.critic_opt}


class Td3Agent(OffPolicyAgent):
    """TD3 on the auxiliary task's features (raw states, OFENet or SPF)."""

    def make_rl(self) -> TD3:
        enc = self.aux.encoder
        return TD3(enc.state_dim, enc.state_action_dim, self.act_dim, self.cfg.td3)

    @classmethod
    def actor_head(cls, cfg: RunConfig, z_dim: int, act_dim: int) -> nn.Module:
        return DeterministicActor(z_dim, act_dim, cfg.td3.hidden, cfg.td3.exploration_noise)
