"""One actor process's env steps/s for K envs per actor (`actor.envs`), against bare loops, in one run.

The actor is a real `spf actor --envs K` process publishing to a real `spf learner` (ingesting, a
credit window large enough never to throttle) through a Zenoh router; its rate is read from its own
metrics messages once it acts with learned weights. Beside it, for the same K, in this process:
  * the bare env loop: the K envs stepped with fixed random actions, no policy, no transport (the
    ceiling the actor's batched policy forward and transport are measured against);
  * the policy loop: `EnvRunner.step(policy.act)` on one env, one forward per step (what K = 1 pays);
  * the batched forward of K observations, the torch `Policy.act` against the actors' `NumpyPolicy`.
Targets (issue 10): K = 16 at least 3x the K = 1 actor, and at least 0.6x the bare loop of 16 envs.

    python bench/actor.py [--env HalfCheetah-v5] [--aux spf] [--preset small] [--envs 1,4,16] [--seconds 20]
"""
from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

from services.protocol import bus, codec, keys, messages
from services.settings import AgentRecipe
from spf_core.agent import Policy, make_policy
from spf_core.envs import EnvRunner, env_dims, make_env
from spf_core.numpy_policy import NumpyPolicy

from topology import BenchTopology


def policies(recipe: AgentRecipe) -> tuple[Policy, NumpyPolicy, int]:
    """The recipe's torch policy, the actors' numpy evaluation of it, and the env's observation size."""
    torch.set_num_threads(1)
    cfg = recipe.resolve()
    obs_dim, act_dim = env_dims(cfg.train.env_id)
    policy = make_policy(cfg, obs_dim, act_dim).eval()
    return policy, NumpyPolicy(policy, seed=1), obs_dim


def bare_loop_rate(recipe: AgentRecipe, seconds: float) -> float:
    _, policy, _ = policies(recipe)  # as the actors act
    runner = EnvRunner(recipe.resolve().train.env_id, 1)
    act = lambda obs: (lambda a, lp: (a[0], float(lp[0])))(*policy.act(obs[None]))  # noqa: E731
    for _ in range(200):
        runner.step(act)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        runner.step(act)
        n += 1
    return n / (time.perf_counter() - t0)


def forward_us(recipe: AgentRecipe, k: int, seconds: float) -> tuple[float, float]:
    """Microseconds per batched forward of K observations: the torch `Policy.act` and the actors' `NumpyPolicy`,
    measured alternately in one loop so that load drifts hit both."""
    policy, fast, obs_dim = policies(recipe)
    obs = np.random.default_rng(0).normal(size=(k, obs_dim)).astype(np.float32)
    spent = {"torch": 0.0, "numpy": 0.0}
    calls, t_end = 0, time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        for name, act in (("torch", policy.act), ("numpy", fast.act)):
            t0 = time.perf_counter()
            for _ in range(50):
                act(obs)
            spent[name] += time.perf_counter() - t0
        calls += 50
    return spent["torch"] / calls * 1e6, spent["numpy"] / calls * 1e6


def bare_envs_rate(env_id: str, k: int, seconds: float) -> float:
    """Env steps/s of K envs stepped in turn with fixed random actions (no policy): the env's own cost."""
    envs = [make_env(env_id) for _ in range(k)]
    for i, e in enumerate(envs):
        e.reset(seed=i)
    acts = np.random.default_rng(0).uniform(-1, 1, (64, *envs[0].action_space.shape)).astype(np.float32)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for e in envs:
            _, _, terminated, truncated, _ = e.step(acts[n % 64])
            if terminated or truncated:
                e.reset()
            n += 1
    rate = n / (time.perf_counter() - t0)
    for e in envs:
        e.close()
    return rate


def actor_rate(recipe: AgentRecipe, seconds: float, workdir: Path, envs: int = 1) -> float:
    env = {"SPF_AGENT__ENV": recipe.env, "SPF_AGENT__ALGO": recipe.algo, "SPF_AGENT__AUX": recipe.aux,
           "SPF_AGENT__PRESET": recipe.preset, "SPF_AGENT__STEPS": "100000000",
           # The learner ingests at a tiny update-to-data ratio: on a 2-core machine a training learner would take
           # the actor's core, and this measures the actor and its transport, not the CPU split.
           "SPF_AGENT__OVERRIDES": '{"train": {"warmup_steps": 0, "pretrain_updates": 0, "eval_interval": 100000000},'
                                   ' "sac": {"utd": 0.001}}',
           "SPF_LEARNER__CREDIT_WINDOW": "10000000", "SPF_LEARNER__WEIGHTS_EVERY": "1"}
    samples: list[tuple[float, float]] = []
    lock = threading.Lock()

    def on_metrics(key: str, payload: bytes) -> None:
        values = codec.decode(payload, messages.Metrics, "bench").values
        if values.get("policy_version", -1) >= 1:
            with lock:
                samples.append((time.monotonic(), values["env_steps"]))

    with BenchTopology(workdir, "bench", env) as topo:
        session = topo.session()
        sub = bus.subscribe(session, keys.metrics_key("bench", "actor-0"), on_metrics)
        topo.start("learner", "learner")
        topo.start("actor", "actor", "--id", "0", "--envs", str(envs))
        deadline = time.monotonic() + 120 + seconds
        while time.monotonic() < deadline:
            time.sleep(0.5)
            with lock:
                if len(samples) >= 2 and samples[-1][0] - samples[1][0] >= seconds:
                    break
        sub.undeclare()
        session.close()
    with lock:
        if len(samples) < 3:
            raise RuntimeError(f"the actor never acted with learned weights; see the logs in {workdir}:\n"
                               + (workdir / "actor.log").read_text()[-2000:]
                               + (workdir / "learner.log").read_text()[-2000:])
        (t0, s0), (t1, s1) = samples[1], samples[-1]  # skip the first, partial, interval
    return (s1 - s0) / (t1 - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--algo", default="sac")
    parser.add_argument("--aux", default="spf")
    parser.add_argument("--preset", default="small")
    parser.add_argument("--envs", default="1,4,16", help="K values (envs per actor), comma-separated")
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parser.parse_args()
    recipe = AgentRecipe(env=args.env, algo=args.algo, aux=args.aux, preset=args.preset)
    ks = [int(k) for k in args.envs.split(",")]
    rows = []
    with tempfile.TemporaryDirectory(prefix="spf-bench-") as tmp:
        policy_loop = bare_loop_rate(recipe, args.seconds / 4)
        for k in ks:  # each actor between two bare measurements of its K, so drifting load hits both alike
            before = bare_envs_rate(args.env, k, args.seconds / 4)
            workdir = Path(tmp) / f"k{k}"
            workdir.mkdir()
            actor = actor_rate(recipe, args.seconds, workdir, envs=k)
            after = bare_envs_rate(args.env, k, args.seconds / 4)
            rows.append((k, actor, (before + after) / 2, forward_us(recipe, k, args.seconds / 4)))
    print(f"{args.env} {args.algo}-{args.aux} preset={args.preset}; one actor process, torch on 1 thread")
    print(f"policy loop (1 env, one forward per step, no transport): {policy_loop:8.0f} steps/s")
    print(f"{'K':>4} {'actor steps/s':>14} {'bare K envs':>12} {'actor/bare':>11} {'vs K=1 actor':>13}"
          f" {'forward us: torch':>18} {'numpy':>7} {'ratio':>7}")
    base = rows[0][1]
    for k, actor, bare, (t_torch, t_numpy) in rows:
        print(f"{k:>4} {actor:>14.0f} {bare:>12.0f} {actor / bare:>10.2f}x {actor / base:>12.2f}x"
              f" {t_torch:>18.0f} {t_numpy:>7.0f} {t_torch / t_numpy:>6.1f}x")
    by_k = {k: (actor, bare) for k, actor, bare, _ in rows}
    if 1 in by_k and 16 in by_k:
        speedup, of_bare = by_k[16][0] / by_k[1][0], by_k[16][0] / by_k[16][1]
        print(f"targets: K=16 vs K=1 {speedup:.2f}x (>= 3x: {'met' if speedup >= 3 else 'NOT met'}); "
              f"K=16 vs bare 16 envs {of_bare:.2f}x (>= 0.6x: {'met' if of_bare >= 0.6 else 'NOT met'})")


if __name__ == "__main__":
    main()
