"""Environments: gymnasium tasks with actions rescaled to [-1, 1], an episode-tracking runner, evaluation.

`EnvRunner` is the one env loop of the project: the single-process reference loop and the
distributed actors both step envs through it, so the two are measured on the same code.
"""
from __future__ import annotations

import difflib
import importlib
import warnings
from dataclasses import dataclass, field
from typing import Callable

import gymnasium as gym
import numpy as np

ActFn = Callable[[np.ndarray], tuple[np.ndarray, float]]


ACTION_LOW, ACTION_HIGH = -1.0, 1.0


def clip_action(act: np.ndarray) -> np.ndarray:
    """The action the env executes: every agent acts in [-1, 1]^A (envs are rescaled to that box).

    Replay buffers store this clipped action too; PPO keeps the raw sample for its log-prob.
    (np.clip's Python wrapper costs more than the two ufuncs on an actor's per-step 6-vector.)
    """
    return np.minimum(np.maximum(act, ACTION_LOW), ACTION_HIGH)


def make_env(env_id: str, **make_kwargs) -> gym.Env:
    """gym.make(env_id, **make_kwargs) with a Box action space rescaled to [-1, 1] (agents all act in that box)."""
    env = gym.make(env_id, **make_kwargs)
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        raise ValueError(f"{env_id} has a {type(space).__name__} action space; spf needs continuous (Box) actions")
    if not (np.allclose(space.low, -1.0) and np.allclose(space.high, 1.0)):
        with warnings.catch_warnings():  # gymnasium warns that float64 bounds become float32: harmless here
            warnings.simplefilter("ignore", UserWarning)
            env = gym.wrappers.RescaleAction(env, ACTION_LOW, ACTION_HIGH)
    return env


def check_env(env_id: str) -> None:
    """Raise ValueError unless `env_id` is a task `gym.make` builds, with Box actions (what every service checks
    at start): a registered id, or gymnasium's ``module:EnvId``, whose module registers it when imported
    (every process imports it, so it must be importable there too: installed, or on PYTHONPATH).

    An unknown id names the closest registered ids; a task that cannot be built says why.
    """
    module, _, name = env_id.rpartition(":")
    if module:
        import_env_module(env_id, module)
    registered = list(gym.envs.registry)
    if name not in gym.envs.registry:
        close = difflib.get_close_matches(name, registered, n=3, cutoff=0.6)
        hint = (f"closest registered ids: {', '.join(close)}" if close
                else "see gymnasium.pprint_registry() for the registered ids")
        raise ValueError(f"unknown env id {env_id!r}; {hint}")
    try:
        env = make_env(env_id)
    except gym.error.Error as exc:  # a missing optional dependency (box2d, ...) and the like
        raise ValueError(f"{env_id} cannot be created: {exc}") from exc
    env.close()


def import_env_module(env_id: str, module: str) -> None:
    """Import the module of a ``module:EnvId`` id (what gym.make does), naming the id when it fails."""
    try:
        importlib.import_module(module)
    except Exception as exc:  # ImportError, or the module's own error while it registers
        raise ValueError(f"env id {env_id!r}: cannot import module {module!r} ({type(exc).__name__}: {exc}); "
                         f"it must be importable where spf runs (installed, or on PYTHONPATH)") from exc


def env_dims(env_id: str) -> tuple[int, int]:
    """(obs_dim, act_dim) of a task."""
    env = make_env(env_id)
    dims = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
    env.close()
    return dims


@dataclass
class Step:
    """One transition, plus the finished episode's statistics when it ended one."""

    obs: np.ndarray
    act: np.ndarray
    logp: float
    rew: float
    next_obs: np.ndarray
    terminated: bool
    truncated: bool
    episode: int
    episode_return: float | None = None
    episode_length: int | None = None


@dataclass
class EnvRunner:
    """Steps one env, tracks episode index / return / length, resets on termination or truncation."""

    env_id: str
    seed: int
    env: gym.Env = field(init=False)
    obs: np.ndarray = field(init=False)
    episode: int = 0
    steps: int = 0
    _ret: float = 0.0
    _len: int = 0

    def __post_init__(self) -> None:
        self.env = make_env(self.env_id)
        self.env.action_space.seed(self.seed)
        obs, _ = self.env.reset(seed=self.seed)
        self.obs = np.asarray(obs, np.float32)

    def step(self, act_fn: ActFn) -> Step:
        act, logp = act_fn(self.obs)
        return self.step_with(act, logp)

    def step_with(self, act: np.ndarray, logp: float) -> Step:
        """Step with an action chosen for ``self.obs`` elsewhere (an actor's batched forward over its envs)."""
        obs = self.obs
        next_obs, rew, terminated, truncated, _ = self.env.step(clip_action(act))
        next_obs = np.asarray(next_obs, np.float32)
        self._ret += float(rew)
        self._len += 1
        self.steps += 1
        out = Step(obs, np.asarray(act, np.float32), float(logp), float(rew), next_obs, bool(terminated),
                   bool(truncated), self.episode)
        if terminated or truncated:
            out.episode_return, out.episode_length = self._ret, self._len
            self._ret, self._len = 0.0, 0
            self.episode += 1
            next_obs, _ = self.env.reset()
            next_obs = np.asarray(next_obs, np.float32)
        self.obs = next_obs
        return out

    def close(self) -> None:
        self.env.close()


def step_columns(steps: list[Step], with_logp: bool = True) -> dict[str, np.ndarray]:
    """Steps as columns: obs/next_obs [n, D], act [n, A] (as sampled), rew/logp f32 [n], terminated/
    truncated bool [n], episode i64 [n]; ``logp`` is None without ``with_logp``."""
    return {"obs": np.stack([s.obs for s in steps]), "act": np.stack([s.act for s in steps]),
            "rew": np.array([s.rew for s in steps], np.float32), "next_obs": np.stack([s.next_obs for s in steps]),
            "terminated": np.array([s.terminated for s in steps], bool),
            "truncated": np.array([s.truncated for s in steps], bool),
            "episode": np.array([s.episode for s in steps], np.int64),
            "logp": np.array([s.logp for s in steps], np.float32) if with_logp else None}


def uniform_policy(rng: np.random.Generator, act_dim: int) -> ActFn:
    """The warm-up policy: uniform in [-1, 1]^A (log-prob of the uniform density)."""
    logp = -act_dim * np.log(2.0)
    return lambda obs: (rng.uniform(-1.0, 1.0, act_dim).astype(np.float32), logp)


def evaluate(act_fn: ActFn, env_id: str, episodes: int, seed: int) -> tuple[list[float], list[int]]:
    """Returns and lengths of `episodes` episodes, env seeds seed, seed+1, ..."""
    env = make_env(env_id)
    returns, lengths = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        done, ret, length = False, 0.0, 0
        while not done:
            act, _ = act_fn(np.asarray(obs, np.float32))
            obs, rew, terminated, truncated, _ = env.step(clip_action(act))
            ret += float(rew)
            length += 1
            done = terminated or truncated
        returns.append(ret)
        lengths.append(length)
    env.close()
    return returns, lengths
