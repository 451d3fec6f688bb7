"""Policy weights between learner and actors: build the Weights message, load it strictly.

An actor never acts with weights of another shape: `load_weights` checks the env dims and
every tensor's name and shape before touching the policy, and names the mismatch.
"""
from __future__ import annotations

import numpy as np
import torch

from spf_core.agent import Agent, Policy

from . import messages


class WeightsMismatch(ValueError):
    """Weights that do not fit this actor's policy (other task, algo or network sizes)."""


def weights_message(agent: Agent, header: messages.Header, version: int, env_steps: int) -> messages.Weights:
    tensors = {k: v.numpy() for k, v in agent.policy_state().items()}
    return messages.Weights(header, version=version, updates=int(agent.rl_updates), env_steps=env_steps,
                        obs_dim=agent.obs_dim, act_dim=agent.act_dim, algo=agent.cfg.algo, aux=agent.cfg.aux.kind,
                        tensors=tensors)


def policy_shapes(policy: Policy) -> dict[str, tuple[int, ...]]:
    """Name -> shape of the floating-point state an actor's policy takes from Weights."""
    return {k: tuple(v.shape) for k, v in policy.state_dict().items() if v.is_floating_point()}


def check_weights(shapes: dict[str, tuple[int, ...]], msg: messages.Weights, obs_dim: int, act_dim: int) -> None:
    """Raise WeightsMismatch saying what does not fit, before anything is copied."""
    if (msg.obs_dim, msg.act_dim) != (obs_dim, act_dim):
        raise WeightsMismatch(f"weights v{msg.version} for obs dim {msg.obs_dim} / act dim {msg.act_dim}, "
                              f"env has {obs_dim} / {act_dim}")
    missing, extra = sorted(shapes.keys() - msg.tensors.keys()), sorted(msg.tensors.keys() - shapes.keys())
    if missing or extra:
        raise WeightsMismatch(f"weights v{msg.version} ({msg.algo}-{msg.aux}) do not fit this policy: "
                              f"missing {missing[:3]}, unexpected {extra[:3]}")
    for name, value in msg.tensors.items():
        if tuple(value.shape) != shapes[name]:
            raise WeightsMismatch(f"weights v{msg.version}: {name} has shape {tuple(value.shape)}, "
                                  f"this policy has {shapes[name]} (different preset or task?)")


def load_weights(policy: Policy, msg: messages.Weights, obs_dim: int, act_dim: int) -> None:
    """Copy `msg` into `policy`, or raise WeightsMismatch saying what does not fit."""
    check_weights(policy_shapes(policy), msg, obs_dim, act_dim)
    copy_weights(policy, msg)


def copy_weights(policy: Policy, msg: messages.Weights) -> None:
    """Copy weights that `check_weights` already passed into `policy`."""
    own = policy.state_dict()
    with torch.no_grad():
        for name, value in msg.tensors.items():
            own[name].copy_(torch.from_numpy(np.array(value, dtype=np.float32)))  # wire arrays are read-only views
