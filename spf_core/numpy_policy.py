"""The actors' policy forward in numpy: the published `Policy`, evaluated without torch's per-op overhead.

An actor runs one forward per step over a handful of observations through a few narrow layers.
There torch's dispatch and `nn.Module` calls cost several times the arithmetic: the SPF small
policy took 470 us per batched forward of 16 observations in torch, most of it overhead, while the
env steps of those 16 observations take about 1.3 ms. `NumpyPolicy` evaluates the same modules'
eval-mode math in float32 numpy: `refresh()` reads the torch policy's current weights (each
BatchNorm's running statistics folded into the Linear before it), `act()` samples.

The torch `Policy` stays the one definition of the network (parameter names and shapes, what the
learner publishes and evaluates); this is only its evaluation on the actors, and it refuses a
module it does not know rather than guess. tests/test_numpy_policy.py holds the two to the same
outputs for every encoder block, norm and actor head.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from torch import nn

from .agent import Policy, RunningMeanStd
from .encoders import DenseLayer, MLPBlock

Layer = Callable[[np.ndarray], np.ndarray]


def _array(t: torch.Tensor) -> np.ndarray:
    return t.detach().to("cpu", torch.float32).numpy().copy()


def _affine(linear: nn.Linear, norm: nn.Module | None = None) -> Layer:
    """x @ W^T + b, with an eval-mode BatchNorm after it folded into W and b."""
    w, b = _array(linear.weight), _array(linear.bias)
    if isinstance(norm, nn.BatchNorm1d):
        scale = _array(norm.weight) / np.sqrt(_array(norm.running_var) + norm.eps)
        w, b = w * scale[:, None], (b - _array(norm.running_mean)) * scale + _array(norm.bias)
    wt = np.ascontiguousarray(w.T)
    return lambda x: x @ wt + b


def _layer_norm(norm: nn.LayerNorm) -> Layer:
    w, b, eps = _array(norm.weight), _array(norm.bias), norm.eps

    def apply(x: np.ndarray) -> np.ndarray:
        mean = x.mean(-1, keepdims=True)
        var = ((x - mean) ** 2).mean(-1, keepdims=True)
        return (x - mean) / np.sqrt(var + eps) * w + b
    return apply


def _silu(x: np.ndarray) -> np.ndarray:
    return x / (1.0 + np.exp(-x))


ACTIVATIONS: dict[type, Layer] = {nn.SiLU: _silu, nn.ReLU: lambda x: np.maximum(x, 0.0), nn.Tanh: np.tanh,
                                  nn.Identity: lambda x: x}


def _sequence(modules: list[nn.Module]) -> Layer:
    """A chain of layers; a Linear followed by a BatchNorm becomes one folded affine map."""
    layers: list[Layer] = []
    i = 0
    while i < len(modules):
        m = modules[i]
        if isinstance(m, nn.Linear):
            norm = modules[i + 1] if i + 1 < len(modules) and isinstance(modules[i + 1], nn.BatchNorm1d) else None
            layers.append(_affine(m, norm))
            i += 2 if norm is not None else 1
            continue
        layers.append(_module(m))
        i += 1

    def apply(x: np.ndarray) -> np.ndarray:
        for layer in layers:
            x = layer(x)
        return x
    return apply


def _module(m: nn.Module) -> Layer:
    if type(m) in ACTIVATIONS:
        return ACTIVATIONS[type(m)]
    if isinstance(m, DenseLayer):
        inner = _sequence([m.linear, m.norm])
        return lambda x: np.concatenate([x, _silu(inner(x))], axis=-1)
    if isinstance(m, MLPBlock):
        inner = _sequence(list(m.mlp))
        return (lambda x: np.concatenate([x, inner(x)], axis=-1)) if m.concat_input else inner
    if isinstance(m, nn.Sequential):
        return _sequence(list(m))
    if isinstance(m, nn.Linear):
        return _affine(m)
    if isinstance(m, nn.LayerNorm):
        return _layer_norm(m)
    if isinstance(m, RunningMeanStd):
        mean, std, clip = _array(m.mean), np.sqrt(_array(m.var) + np.float32(1e-8)), m.clip
        return lambda x: np.clip((x - mean) / std, -clip, clip)
    raise TypeError(f"NumpyPolicy does not know {type(m).__name__}; add it (and to tests/test_numpy_policy.py)")


class NumpyPolicy:
    """`act(obs)` of a torch `Policy` in numpy; call `refresh()` after every change of its weights."""

    def __init__(self, policy: Policy, seed: int):
        self.policy = policy
        self.rng = np.random.default_rng(seed)
        self.refresh()

    def refresh(self) -> None:
        p = self.policy
        if not hasattr(p.actor, "numpy_head"):
            raise TypeError(f"NumpyPolicy does not know the actor {type(p.actor).__name__} (it has no numpy_head)")
        head, self.sample = p.actor.numpy_head()
        self.network: Layer = _sequence([p.obs_norm, p.phi_s, head])  # obs -> the actor head's output

    def act(self, obs: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """[N, D] observations -> (actions [N, A], behaviour log-probs [N]), as `Policy.act` in eval mode."""
        return self.sample(self.network(np.asarray(obs, np.float32)), deterministic, self.noise)

    def noise(self, shape: tuple[int, ...]) -> np.ndarray:
        return self.rng.standard_normal(shape, dtype=np.float32)
