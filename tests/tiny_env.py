"""A task of the user's own, outside gymnasium's registry: importing this module registers it, so
``tests.tiny_env:TinyReach-v0`` is an id `gym.make` accepts (gymnasium's ``module:EnvId`` form).

A point on a line moves by its action towards a target; actions are in [-3, 3], not the agents' [-1, 1],
so the rescaling of `spf_core.envs.make_env` and `spf_core.inference` is exercised too.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

ENV_ID = "TinyReach-v0"


class TinyReach(gym.Env):
    """obs (position, target); reward minus the distance after the move; 50 steps an episode."""

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-5.0, 5.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-3.0, 3.0, (1,), np.float32)
        self.state = np.zeros(2, np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-2.0, 2.0, 2).astype(np.float32)
        return self.state.copy(), {}

    def step(self, action):
        position = np.clip(self.state[0] + 0.1 * float(np.asarray(action).reshape(-1)[0]), -5.0, 5.0)
        self.state = np.array([position, self.state[1]], np.float32)
        return self.state.copy(), -abs(float(position - self.state[1])), False, False, {}


if ENV_ID not in gym.envs.registry:
    gym.register(ENV_ID, entry_point=TinyReach, max_episode_steps=50)
