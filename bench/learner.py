"""Learner updates/s while ingesting from 2 actors, against the same updates on a pre-filled buffer.

Baseline: `Agent.rl_step` in this process on a replay buffer filled with real env transitions,
one torch thread (the learner's default). Distributed: a real `spf learner` fed by two real
`spf actor` processes through a Zenoh router at the paper's 1:1 update-to-data ratio; its rate is
read from its metrics messages after the warm-up. Both in this one invocation (baseline before
and after, averaged).

    python bench/learner.py [--env HalfCheetah-v5] [--aux spf] [--preset paper] [--seconds 30]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

from services.protocol import bus, codec, keys, messages
from services.settings import AgentRecipe
from spf_core.agent import make_agent
from spf_core.buffers import ReplayBuffer
from spf_core.envs import EnvRunner, env_dims, uniform_policy

from topology import BenchTopology

WARMUP = 1000


def prefilled_rate(recipe: AgentRecipe, seconds: float) -> float:
    torch.set_num_threads(1)
    cfg = recipe.resolve()
    obs_dim, act_dim = env_dims(cfg.train.env_id)
    buffer = ReplayBuffer(cfg.train.replay_size, obs_dim, act_dim)
    runner, policy = EnvRunner(cfg.train.env_id, 0), uniform_policy(np.random.default_rng(0), act_dim)
    for _ in range(WARMUP):
        s = runner.step(policy)
        buffer.add(s.obs[None], s.act[None], np.array([s.rew]), s.next_obs[None], np.array([s.terminated]),
                   np.array([s.truncated]), np.array([s.episode]))
    agent = make_agent(cfg, obs_dim, act_dim, device="cpu")
    for _ in range(3):
        agent.rl_step(buffer)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        agent.rl_step(buffer)
        n += 1
    return n / (time.perf_counter() - t0)


def distributed_rate(recipe: AgentRecipe, seconds: float, workdir: Path) -> tuple[float, dict]:
    env = {"SPF_AGENT__ENV": recipe.env, "SPF_AGENT__ALGO": recipe.algo, "SPF_AGENT__AUX": recipe.aux,
           "SPF_AGENT__PRESET": recipe.preset, "SPF_AGENT__STEPS": "100000000", "SPF_AGENT__DEVICE": "cpu",
           "SPF_AGENT__OVERRIDES": json.dumps({"train": {"warmup_steps": WARMUP, "pretrain_updates": 10,
                                                         "eval_interval": 100_000_000}})}
    samples: list[tuple[float, float, dict]] = []
    lock = threading.Lock()

    def on_metrics(key: str, payload: bytes) -> None:
        values = codec.decode(payload, messages.Metrics, "bench").values
        if values["rl_updates"] > 0:
            with lock:
                samples.append((time.monotonic(), values["rl_updates"], values))

    with BenchTopology(workdir, "bench", env) as topo:
        session = topo.session()
        sub = bus.subscribe(session, keys.metrics_key("bench", "learner"), on_metrics)
        topo.start("learner", "learner")
        topo.start("actor-0", "actor", "--id", "0")
        topo.start("actor-1", "actor", "--id", "1")
        deadline = time.monotonic() + 180 + seconds
        while time.monotonic() < deadline:
            time.sleep(0.5)
            with lock:
                if len(samples) >= 3 and samples[-1][0] - samples[1][0] >= seconds:
                    break
        sub.undeclare()
        session.close()
    with lock:
        if len(samples) < 3:
            raise RuntimeError(f"the learner never trained; logs in {workdir}")
        (t0, u0, _), (t1, u1, last) = samples[1], samples[-1]
    return (u1 - u0) / (t1 - t0), last


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--aux", default="spf")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--seconds", type=float, default=30.0)
    args = parser.parse_args()
    recipe = AgentRecipe(env=args.env, algo="sac", aux=args.aux, preset=args.preset)
    with tempfile.TemporaryDirectory(prefix="spf-bench-") as tmp:
        before = prefilled_rate(recipe, args.seconds / 3)
        live, metrics = distributed_rate(recipe, args.seconds, Path(tmp))
        after = prefilled_rate(recipe, args.seconds / 3)
    base = (before + after) / 2
    print(f"{args.env} sac-{args.aux} preset={args.preset}, batch 256, 1 torch thread")
    print(f"pre-filled buffer, in process:     {base:8.2f} updates/s  (before {before:.2f}, after {after:.2f})")
    print(f"learner ingesting from 2 actors:   {live:8.2f} updates/s  (env steps {int(metrics['env_steps'])}, "
          f"gaps {int(metrics['gaps'])}, inbox {int(metrics['inbox'])})")
    print(f"ingesting / pre-filled = {live / base:.3f}x")


if __name__ == "__main__":
    main()
