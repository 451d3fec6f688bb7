"""Analysis of agents without any transport: evaluation, rollouts, recovered states, DTFT comparison.

    evaluate_policy(policy, cfg)        deterministic returns on the evaluation env seeds (EVAL_SEED_OFFSET)
    agent_from_checkpoint(path)         an Agent rebuilt from the config its checkpoint carries
    rollout_episode(agent, env, n, s)   one deterministic episode's states, actions, rewards
    recovered_states(agent, episode)    s_t recovered from the SPF prediction k steps earlier (inverse DTFT)
    dtft_comparison(agent, episode)     true discounted DTFT of an episode's tail vs the SPF prediction

The learner, the reference loop and the offline tools all evaluate through `evaluate_policy`, so they
use the same env seeds: run seed + EVAL_SEED_OFFSET, + 1, ...
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import torch

from .agent import Agent, Policy, RunningMeanStd, make_agent
from .auxiliary import aux_task
from .checkpoint import load_checkpoint, restore
from .config import RunConfig
from .envs import EnvRunner, clip_action, evaluate
from .fourier import discounted_dtft, recover_states
from .numpy_policy import NumpyPolicy

EVAL_SEED_OFFSET = 10_000
"""Evaluation episodes use env seeds run seed + EVAL_SEED_OFFSET + i, apart from every actor's seeds."""


def evaluation_seed(cfg: RunConfig) -> int:
    """The first env seed of an evaluation of a run with config ``cfg``."""
    return cfg.train.seed + EVAL_SEED_OFFSET


@dataclass
class EvalSummary:
    """Deterministic-policy returns and lengths of some episodes, with their statistics."""

    returns: list[float]
    lengths: list[int]
    source: str

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))

    @property
    def min(self) -> float:
        return float(np.min(self.returns))

    @property
    def max(self) -> float:
        return float(np.max(self.returns))


def deterministic(policy: Policy) -> Callable[[np.ndarray], tuple[np.ndarray, float]]:
    """The act function of ``spf_core.envs``: the policy's mean action, no exploration, for the weights it has
    now. Evaluated in numpy, as the actors act (the same eval-mode math, tests/test_numpy_policy.py): one
    observation a step is where torch's per-op cost is most of the forward; a 5-episode HalfCheetah
    evaluation took ~3x less time."""
    forward = NumpyPolicy(policy, seed=0)
    return lambda obs: (forward.act(obs[None], deterministic=True)[0][0], 0.0)


def evaluate_policy(policy: Policy, cfg: RunConfig, episodes: int | None = None, seed: int | None = None,
                    source: str = "") -> EvalSummary:
    """Returns of deterministic episodes of ``cfg``'s task on env seeds seed, seed+1, ...

    ``episodes`` defaults to ``train.eval_episodes``, ``seed`` to :func:`evaluation_seed`.
    """
    episodes = cfg.train.eval_episodes if episodes is None else episodes
    seed = evaluation_seed(cfg) if seed is None else seed
    returns, lengths = evaluate(deterministic(policy), cfg.train.env_id, episodes, seed)
    return EvalSummary(returns, lengths, source)


def agent_from_checkpoint(path: str | Path, device: str = "cpu") -> tuple[Agent, dict[str, Any]]:
    """An Agent restored from a checkpoint (built from the config the checkpoint carries), and its extra dict."""
    state = load_checkpoint(path)
    saved = state["agent"]
    cfg = RunConfig.model_validate_json(saved["config"])
    agent = make_agent(cfg, int(saved["obs_dim"]), int(saved["act_dim"]), device=device)
    extra = restore(agent, state)
    return agent.eval(), extra


@dataclass
class EpisodeTrace:
    """One deterministic episode: states s_0..s_T ([T+1, D], the last is the final observation), actions [T, A]."""

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray


def rollout_episode(agent: Agent, env_id: str, max_steps: int, seed: int) -> EpisodeTrace:
    """Step ``env_id`` with the agent's deterministic policy until the episode ends or ``max_steps``."""
    runner = EnvRunner(env_id, seed)
    act = deterministic(agent.policy)
    states, actions, rewards = [runner.obs], [], []
    try:
        for _ in range(max_steps):
            step = runner.step(act)
            states.append(step.next_obs)
            actions.append(clip_action(step.act))
            rewards.append(step.rew)
            if step.terminated or step.truncated:
                break
    finally:
        runner.close()
    return EpisodeTrace(np.stack(states), np.stack(actions), np.asarray(rewards, np.float32))


def require_fourier_agent(agent: Agent) -> None:
    """Recovery needs a predictor of the state sequence's DTFT, i.e. aux kind spf."""
    if not aux_task(agent.cfg.aux.kind).state_dtft:
        raise ValueError(f"this plot needs an SPF agent (aux.kind=spf); the checkpoint's agent is "
                         f"{agent.cfg.algo}-{agent.cfg.aux.kind}")


@torch.no_grad()
def aux_signal_space(agent: Agent, states: np.ndarray) -> np.ndarray:
    """States as the auxiliary task sees them: normalised when the agent normalises observations (PPO)."""
    if not isinstance(agent.obs_norm, RunningMeanStd):
        return np.asarray(states, np.float64)
    x = torch.as_tensor(np.asarray(states, np.float32), device=agent.device)
    return agent.obs_norm(x).double().cpu().numpy()


@torch.no_grad()
def predicted_spectra(agent: Agent, obs: np.ndarray, act: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The SPF prediction (Re, Im), each [N, K, D], at (obs[i], act[i]), with the aux networks in eval mode."""
    require_fourier_agent(agent)
    was_training = agent.aux.training
    agent.aux.eval()
    try:
        x = torch.as_tensor(aux_signal_space(agent, obs), dtype=torch.float32, device=agent.device)
        a = torch.as_tensor(np.asarray(act, np.float32), device=agent.device)
        re, im = agent.aux.predict(x, a)
    finally:
        agent.aux.train(was_training)
    return re.double().cpu().numpy(), im.double().cpu().numpy()


def recovered_states(agent: Agent, episode: EpisodeTrace,
                     ks: Iterable[int] = range(1, 6)) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """(true states, {k: estimates}) in the aux's signal space, each [T+1, D].

    Row t of estimate k recovers s_t from the prediction at (s_{t-k}, a_{t-k}) by the inverse DTFT
    (element k-1 of ``fourier.recover_states``); rows t < k have no such prediction and are NaN.
    """
    L, gamma = agent.cfg.aux.L, agent.cfg.aux.gamma
    re, im = predicted_spectra(agent, episode.states[:-1], episode.actions)
    sequences = np.stack([recover_states(re[i], im[i], gamma, L) for i in range(len(re))])  # [T, L, D]
    true = aux_signal_space(agent, episode.states)
    out: dict[int, np.ndarray] = {}
    for k in ks:
        if not 1 <= k <= L:
            raise ValueError(f"k={k} must be within 1..L={L}")
        estimate = np.full_like(true, np.nan)
        estimate[k:] = sequences[: len(true) - k, k - 1]
        out[k] = estimate
    return true, out


@dataclass
class SpectrumComparison:
    """True discounted DTFT of s_{t+1..t+W} vs the prediction at (s_t, a_t), each complex [K, D]."""

    t: int
    window: int
    true: np.ndarray
    predicted: np.ndarray
    L: int
    gamma: float


def dtft_comparison(agent: Agent, episode: EpisodeTrace, window: int = 200) -> SpectrumComparison:
    """Compare at the step t whose future states s_{t+1..} are the episode's last ``window`` states.

    An episode shorter than ``window`` + 1 states uses t = 0 (all of it).
    """
    L, gamma = agent.cfg.aux.L, agent.cfg.aux.gamma
    t = max(len(episode.states) - 1 - window, 0)
    states = aux_signal_space(agent, episode.states)
    true = discounted_dtft(states[t + 1:], gamma, L)
    re, im = predicted_spectra(agent, episode.states[t:t + 1], episode.actions[t:t + 1])
    return SpectrumComparison(t, len(states) - 1 - t, true, re[0] + 1j * im[0], L, gamma)
