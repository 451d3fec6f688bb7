"""A linear system whose discounted state DTFT has a closed form: SPF's ground truth.

    s_{t+1} = A s_t  (the action is zero and plays no part)
    F(s_t)_k = sum_n gamma^n e^{-j w_k n} A^{n+1} s_t = (I - gamma e^{-j w_k} A)^{-1} A s_t

A damped rotation in the plane is a damped oscillator sampled in time: its future sequence has
one dominant frequency, so a predictor that knows the future shows a peak at the right row.
`fill_replay` writes episodes of it into the real replay ring, so the real TD target, target
networks and optimiser can be trained on it and checked against `closed_form_dtft`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .buffers import ReplayBuffer
from .fourier import frequencies


@dataclass
class LinearSystem:
    """s_{t+1} = A s_t with A = damping * rotation(2 pi / period), in 2-D; zero actions of `act_dim`."""

    period: float = 12.0
    damping: float = 0.97
    act_dim: int = 1

    @property
    def A(self) -> np.ndarray:
        th = 2.0 * math.pi / self.period
        return self.damping * np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])

    @property
    def obs_dim(self) -> int:
        return 2

    def episode(self, s0: np.ndarray, length: int) -> np.ndarray:
        """States s_0 .. s_length [length + 1, 2]."""
        states = [np.asarray(s0, np.float64)]
        for _ in range(length):
            states.append(self.A @ states[-1])
        return np.stack(states)

    def initial_states(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Random starts on rings of radius 1..2, so the data covers an annulus, not a point."""
        angle = rng.uniform(0.0, 2.0 * math.pi, n)
        radius = rng.uniform(1.0, 2.0, n)
        return np.stack([radius * np.cos(angle), radius * np.sin(angle)], 1)

    def fill_replay(self, buffer: ReplayBuffer, episodes: int, length: int, rng: np.random.Generator) -> None:
        """Episodes of `length` steps, cut by a time limit (truncated, so every row bootstraps)."""
        for i, s0 in enumerate(self.initial_states(episodes, rng)):
            states = self.episode(s0, length).astype(np.float32)
            truncated = np.zeros(length, bool)
            truncated[-1] = True
            buffer.add(states[:-1], np.zeros((length, self.act_dim), np.float32), np.zeros(length, np.float32),
                       states[1:], np.zeros(length, bool), truncated, np.full(length, i))


def closed_form_dtft(A: np.ndarray, states: np.ndarray, gamma: float, L: int) -> tuple[np.ndarray, np.ndarray]:
    """(Re, Im) [N, K, D] of (I - gamma e^{-j w_k} A)^{-1} A s for each state s [N, D]."""
    D = A.shape[0]
    rows = []
    for w in frequencies(L):
        M = np.linalg.solve(np.eye(D) - gamma * np.exp(-1j * w) * A, A)  # [D, D]
        rows.append(states @ M.T)
    F = np.stack(rows, 1)
    return F.real, F.imag


def train_spf_on_system(system: LinearSystem, distance: str, projection: bool, updates: int, seed: int = 0,
                        gamma: float = 0.9, L: int = 64, edge_rows: int = 8):
    """An SPF aux task (small preset) trained on episodes of `system` through the real replay ring, TD
    target, batch-statistics targets with EMA every update (tau 0.05) and Adam; a_{t+1} is the system's
    zero action. Returns (aux, mean loss of the first 20 updates, mean loss of the last 100)."""
    import torch

    from .auxiliary import make_auxiliary
    from .config import make_config

    torch.manual_seed(seed)
    cfg = make_config("Linear-v0", "sac", "spf", "small", overrides={"aux": {
        "L": L, "gamma": gamma, "distance": distance, "projection": projection, "edge_rows": edge_rows,
        "target_interval": 1, "tau": 0.05, "lr": 1e-3, "batch_size": 128}})
    aux = make_auxiliary("spf", system.obs_dim, system.act_dim, cfg.aux, cfg.encoder)
    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer(20_000, system.obs_dim, system.act_dim)
    system.fill_replay(buffer, episodes=100, length=100, rng=rng)
    zero_action = lambda s: torch.zeros(s.shape[0], system.act_dim)  # noqa: E731  the system's policy
    losses = [aux.update(buffer.gather(buffer.sample_indices(128, rng)), zero_action)["aux_loss"]
              for _ in range(updates)]
    return aux, float(np.mean(losses[:20])), float(np.mean(losses[-100:]))
