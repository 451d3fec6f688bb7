"""The fixed-dataset experiment: train an SPF aux task on recorded episodes alone, score it on held-out ones.

Episodes of a fixed behaviour policy (uniform random) go into the replay ring; the aux task is
trained on them with a_{t+1} drawn from that same behaviour policy (so the TD target estimates
the future the data shows), and its prediction on held-out episodes is compared with their
empirical discounted DTFT (`prediction_quality`). `scripts/future_fit.py` runs it from the shell.
"""
from __future__ import annotations

import numpy as np
import torch

from .auxiliary import make_auxiliary
from .buffers import ReplayBuffer
from .config import make_config
from .envs import EnvRunner, env_dims, uniform_policy
from .prediction_quality import Episode, predictor_fit
from .runtime import Runtime


def collect(env_id: str, episodes: int, seed: int) -> list[Episode]:
    runner = EnvRunner(env_id, seed)
    policy = uniform_policy(np.random.default_rng(seed), env_dims(env_id)[1])
    out, rows = [], []
    while len(out) < episodes:
        s = runner.step(policy)
        rows.append(s)
        if s.terminated or s.truncated:
            out.append(Episode(np.stack([r.obs for r in rows]), np.stack([r.act for r in rows]),
                               np.stack([r.next_obs for r in rows]), s.terminated))
            rows = []
    runner.close()
    return out


def fill(buffer: ReplayBuffer, episodes: list[Episode]) -> None:
    for i, ep in enumerate(episodes):
        n = len(ep.obs)
        truncated = np.zeros(n, bool)
        truncated[-1] = not ep.terminated
        terminated = np.zeros(n, bool)
        terminated[-1] = ep.terminated
        buffer.add(ep.obs, ep.act, np.zeros(n, np.float32), ep.next_obs, terminated, truncated, np.full(n, i))


def train_fixed(env_id: str, preset: str, distance: str, updates: int, train: list[Episode], test: list[Episode],
                seed: int = 0, overrides: dict | None = None, log_every: int = 0, precision: str = "fp32") -> dict:
    """Train an SPF aux task on `train` only; return its fit to `test`'s empirical DTFT and its losses.

    ``precision`` runs the updates as `train.precision` does in the agent (bf16: autocast, fp32 targets)."""
    torch.manual_seed(seed)
    obs_dim, act_dim = env_dims(env_id)
    cfg = make_config(env_id, "sac", "spf", preset, overrides={"aux": {"distance": distance, **(overrides or {})},
                                                               "train": {"precision": precision}})
    aux = make_auxiliary("spf", obs_dim, act_dim, cfg.aux, cfg.encoder)
    runtime = Runtime(cfg.train, torch.device("cpu"))
    buffer = ReplayBuffer(sum(len(e.obs) for e in train), obs_dim, act_dim)
    fill(buffer, train)
    rng = np.random.default_rng(seed)
    behaviour = lambda s: torch.rand(s.shape[0], act_dim) * 2.0 - 1.0  # noqa: E731  the data's policy
    losses, curve = [], []
    for i in range(1, updates + 1):
        with runtime.autocast():
            batch = buffer.gather(buffer.sample_indices(cfg.aux.batch_size, rng))
            losses.append(aux.update(batch, behaviour)["aux_loss"])
        if log_every and i % log_every == 0:
            curve.append({"updates": i, **predictor_fit(aux, test, cfg.aux.edge_rows).metrics()})
    fit = predictor_fit(aux, test, cfg.aux.edge_rows)
    return {"distance": distance, "updates": updates, "first_loss": float(np.mean(losses[:20])),
            "last_loss": float(np.mean(losses[-100:])), **fit.metrics(), "curve": curve, "aux": aux, "cfg": cfg}
