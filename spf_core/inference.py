"""A trained policy acting from Python: raw env observations in, actions in the env's own action space out.

    from spf_core.inference import load_policy

    policy = load_policy("runs/<run>/checkpoints/latest.pt")
    env = policy.make_env()                      # gym.make(policy.env_id): the env's own action space
    obs, _ = env.reset(seed=0)
    action = policy.act(obs)                     # the mean action (what evaluations run)
    action = policy.act(obs, deterministic=False)  # a sample of the policy (what actors explore with)

Agents are trained, and act, in [-1, 1]^A (`spf_core.envs.make_env` rescales every Box task to it); this
class maps their actions back to the env's bounds with gymnasium's own rescaling, so a plain
``gym.make`` env scores what `spf eval` reports. A recorded weights version loads through
`services.offline.evaluate.load_recorded_policy` (reading MCAP is not `spf_core`'s business).
"""
from __future__ import annotations

import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np

from .agent import Policy
from .analysis import agent_from_checkpoint
from .config import RunConfig
from .envs import ACTION_HIGH, ACTION_LOW, clip_action, make_env
from .numpy_policy import NumpyPolicy


class TrainedPolicy:
    """A policy and the run config it was trained with, acting in the env's own action space."""

    def __init__(self, policy: Policy, cfg: RunConfig, seed: int = 0):
        self.cfg = cfg
        self._forward = NumpyPolicy(policy.eval(), seed=seed)  # the same eval-mode math the actors and evaluations run
        self.action_space = action_space(cfg.train.env_id)
        self._to_env = to_env_actions(self.action_space)

    @property
    def env_id(self) -> str:
        """The gymnasium id the policy was trained on."""
        return self.cfg.train.env_id

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """The action for one observation ``[obs_dim]`` (or a batch ``[N, obs_dim]``), in the env's action space;
        ``deterministic``: the policy's mean action, else a sample (seeded by ``load_policy``'s ``seed``)."""
        obs = np.asarray(obs, np.float32)
        batch = obs[None] if obs.ndim == 1 else obs
        act, _ = self._forward.act(batch, deterministic=deterministic)
        env_act = np.stack([self._to_env(clip_action(a)) for a in act])
        return env_act[0] if obs.ndim == 1 else env_act

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, None]:
        """Stable-Baselines3's shape of ``act``: ``(action, state)``, no recurrent state here."""
        return self.act(obs, deterministic), None

    def make_env(self, **make_kwargs) -> gym.Env:
        """``gym.make(env_id)``: the env in its own action space, the one ``act`` answers in."""
        return gym.make(self.env_id, **make_kwargs)

    def training_env(self, **make_kwargs) -> gym.Env:
        """The env as training saw it (``spf_core.envs.make_env``: actions in [-1, 1]); act there with
        ``policy.raw``."""
        return make_env(self.env_id, **make_kwargs)

    def raw(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """The agent's own action for one observation, in [-1, 1]^A (for ``training_env``)."""
        act, _ = self._forward.act(np.asarray(obs, np.float32)[None], deterministic=deterministic)
        return clip_action(act[0])


def load_policy(path: str | Path, seed: int = 0) -> TrainedPolicy:
    """The policy of an `spf` checkpoint (`latest.pt` of `spf up`, `spf learn-offline --out`, a sweep's run)."""
    agent, _ = agent_from_checkpoint(path)
    return TrainedPolicy(agent.policy, agent.cfg, seed)


def action_space(env_id: str) -> gym.spaces.Box:
    env = gym.make(env_id)
    space = env.action_space
    env.close()
    return space


def to_env_actions(space: gym.spaces.Box):
    """[-1, 1]^A -> the env's Box: gymnasium's RescaleAction map, so actions match `make_env`'s to the bit."""
    if np.allclose(space.low, ACTION_LOW) and np.allclose(space.high, ACTION_HIGH):
        return lambda act: act  # make_env leaves such a task unwrapped
    from gymnasium.wrappers.utils import rescale_box

    with warnings.catch_warnings():  # gymnasium warns that float64 bounds become float32, as in make_env
        warnings.simplefilter("ignore", UserWarning)
        return rescale_box(space, ACTION_LOW, ACTION_HIGH)[2]
