"""Does the SPF predictor learn the real future? The fixed-dataset experiment.

Episodes of a fixed behaviour policy (uniform random) on a MuJoCo task go into the replay ring;
an SPF aux task is trained on them alone for N updates, with a_{t+1} drawn from that same
behaviour policy (so the TD target estimates the future the data shows); the prediction on
held-out episodes is compared with their empirical discounted DTFT (row cosine, magnitude
ratio; `spf_core.prediction_quality`).

    python scripts/future_fit.py --env HalfCheetah-v5 --preset small --updates 5000 --distance cosine mse
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from spf_core.auxiliary import make_auxiliary
from spf_core.buffers import ReplayBuffer
from spf_core.config import make_config
from spf_core.envs import EnvRunner, env_dims, uniform_policy
from spf_core.prediction_quality import Episode, predictor_fit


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
                seed: int = 0, overrides: dict | None = None, log_every: int = 0) -> dict:
    """Train an SPF aux task on `train` only; return its fit to `test`'s empirical DTFT and its losses."""
    torch.manual_seed(seed)
    obs_dim, act_dim = env_dims(env_id)
    cfg = make_config(env_id, "sac", "spf", preset, overrides={"aux": {"distance": distance, **(overrides or {})}})
    aux = make_auxiliary("spf", obs_dim, act_dim, cfg.aux, cfg.encoder)
    buffer = ReplayBuffer(sum(len(e.obs) for e in train), obs_dim, act_dim)
    fill(buffer, train)
    rng = np.random.default_rng(seed)
    behaviour = lambda s: torch.rand(s.shape[0], act_dim) * 2.0 - 1.0  # noqa: E731  the data's policy
    losses, curve = [], []
    for i in range(1, updates + 1):
        losses.append(aux.update(buffer.gather(buffer.sample_indices(cfg.aux.batch_size, rng)), behaviour)["aux_loss"])
        if log_every and i % log_every == 0:
            curve.append({"updates": i, **predictor_fit(aux, test, cfg.aux.edge_rows).metrics()})
    fit = predictor_fit(aux, test, cfg.aux.edge_rows)
    return {"distance": distance, "updates": updates, "first_loss": float(np.mean(losses[:20])),
            "last_loss": float(np.mean(losses[-100:])), **fit.metrics(), "curve": curve, "aux": aux, "cfg": cfg}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="HalfCheetah-v5")
    p.add_argument("--preset", default="small")
    p.add_argument("--updates", type=int, default=5000)
    p.add_argument("--episodes", type=int, default=20, help="training episodes (4 more are held out)")
    p.add_argument("--distance", nargs="+", default=["cosine", "mse"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", help="write the results here")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    train, test = collect(args.env, args.episodes, args.seed), collect(args.env, 4, args.seed + 1000)
    results = []
    for distance in args.distance:
        t0 = time.time()
        r = train_fixed(args.env, args.preset, distance, args.updates, train, test, args.seed)
        r.pop("aux"), r.pop("cfg")
        r["seconds"] = round(time.time() - t0, 1)
        results.append(r)
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items() if k != "curve"}),
              flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"env": args.env, "preset": args.preset, "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
