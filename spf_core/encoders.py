"""State and state-action encoders: OFENet's MLP-DenseNet and the paper's two ablation blocks.

phi_s: s -> z_s.  phi_sa: concat(z_s, a) -> z_sa.  With the densenet block each layer is
y = concat(x, swish(norm(Linear(x)))), so z_s has D + layers*units features and z_sa has
D + A + 2*layers*units. The `mlp` ablation is a plain MLP whose layers are layers*units wide
(its output alone is the representation); `mlp-cat` concatenates that MLP's output with the
block's raw input. `Identity` encoders serve the `raw` representation: z_s = s, z_sa = [s, a].
"""
from __future__ import annotations

import torch
from torch import nn

from .config import EncoderConfig


def make_norm(kind: str, width: int) -> nn.Module:
    """BatchNorm for SAC, LayerNorm for PPO (paper Table 3), or nothing."""
    if kind == "batch":
        return nn.BatchNorm1d(width)
    if kind == "layer":
        return nn.LayerNorm(width)
    return nn.Identity()


class DenseLayer(nn.Module):
    """y = concat(x, swish(norm(Linear(x))))."""

    def __init__(self, in_dim: int, units: int, norm: str):
        super().__init__()
        self.linear = nn.Linear(in_dim, units)
        self.norm = make_norm(norm, units)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x, nn.functional.silu(self.norm(self.linear(x)))], dim=-1)


class DenseNetBlock(nn.Sequential):
    """Stack of DenseLayers: output width in_dim + layers*units."""

    def __init__(self, in_dim: int, cfg: EncoderConfig):
        layers = [DenseLayer(in_dim + i * cfg.units, cfg.units, cfg.norm) for i in range(cfg.layers)]
        super().__init__(*layers)
        self.out_dim = in_dim + cfg.layers * cfg.units


class MLPBlock(nn.Module):
    """Plain MLP ablation (layers of width layers*units); `concat_input` gives mlp-cat."""

    def __init__(self, in_dim: int, cfg: EncoderConfig, concat_input: bool):
        super().__init__()
        width = cfg.layers * cfg.units
        mods: list[nn.Module] = []
        for i in range(cfg.layers):
            mods += [nn.Linear(in_dim if i == 0 else width, width), make_norm(cfg.norm, width), nn.SiLU()]
        self.mlp = nn.Sequential(*mods)
        self.concat_input = concat_input
        self.out_dim = width + (in_dim if concat_input else 0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.mlp(x)
        return torch.cat([x, y], dim=-1) if self.concat_input else y


def make_block(in_dim: int, cfg: EncoderConfig) -> nn.Module:
    if cfg.block == "densenet":
        return DenseNetBlock(in_dim, cfg)
    return MLPBlock(in_dim, cfg, concat_input=cfg.block == "mlp-cat")


class Encoder(nn.Module):
    """The pair (phi_s, phi_sa). `state(s)` -> z_s; `state_action(z_s, a)` -> z_sa."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: EncoderConfig):
        super().__init__()
        self.phi_s = make_block(obs_dim, cfg)
        self.phi_sa = make_block(self.phi_s.out_dim + act_dim, cfg)
        self.state_dim = self.phi_s.out_dim
        self.state_action_dim = self.phi_sa.out_dim

    def state(self, obs: torch.Tensor) -> torch.Tensor:
        return self.phi_s(obs)

    def state_action(self, z_s: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.phi_sa(torch.cat([z_s, act], dim=-1))


class IdentityEncoder(nn.Module):
    """The `raw` representation: z_s = s, z_sa = concat(s, a); no parameters."""

    def __init__(self, obs_dim: int, act_dim: int):
        super().__init__()
        self.state_dim = obs_dim
        self.state_action_dim = obs_dim + act_dim

    def state(self, obs: torch.Tensor) -> torch.Tensor:
        return obs

    def state_action(self, z_s: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return torch.cat([z_s, act], dim=-1)
