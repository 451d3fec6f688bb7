"""Actor env steps/s while publishing to a learner, against a bare loop with the same env and policy.

The bare loop is `EnvRunner.step(policy.act)` in one process: no transport, no learning. The
actor is a real `spf actor` process publishing to a real `spf learner` (ingesting, a credit
window large enough never to throttle) through a Zenoh router; its rate is read from its own
metrics messages once it acts with learned weights. Both run in this one invocation.

    python bench/actor.py [--env HalfCheetah-v5] [--aux spf] [--preset small] [--seconds 20]
"""
from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import torch

from services.protocol import bus, wire
from services.settings import AgentRecipe
from spf_core.agent import make_policy
from spf_core.envs import EnvRunner, env_dims

from topology import BenchTopology


def bare_loop_rate(recipe: AgentRecipe, seconds: float) -> float:
    torch.set_num_threads(1)
    cfg = recipe.resolve()
    policy = make_policy(cfg, *env_dims(cfg.train.env_id)).eval()
    runner = EnvRunner(cfg.train.env_id, 1)
    act = lambda obs: (lambda a, lp: (a, float(lp)))(*policy.act(obs))  # noqa: E731
    for _ in range(200):
        runner.step(act)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        runner.step(act)
        n += 1
    return n / (time.perf_counter() - t0)


def actor_rate(recipe: AgentRecipe, seconds: float, workdir: Path) -> float:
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
        values = wire.decode(payload, wire.Metrics, "bench").values
        if values.get("policy_version", -1) >= 1:
            with lock:
                samples.append((time.monotonic(), values["env_steps"]))

    with BenchTopology(workdir, "bench", env) as topo:
        session = topo.session()
        sub = bus.subscribe(session, wire.metrics_key("bench", "actor-0"), on_metrics)
        topo.start("learner", "learner")
        topo.start("actor", "actor", "--id", "0")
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
                               + (workdir / "actor.log").read_text()[-2000:] + (workdir / "learner.log").read_text()[-2000:])
        (t0, s0), (t1, s1) = samples[1], samples[-1]  # skip the first, partial, interval
    return (s1 - s0) / (t1 - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--algo", default="sac")
    parser.add_argument("--aux", default="spf")
    parser.add_argument("--preset", default="small")
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parser.parse_args()
    recipe = AgentRecipe(env=args.env, algo=args.algo, aux=args.aux, preset=args.preset)
    with tempfile.TemporaryDirectory(prefix="spf-bench-") as tmp:
        bare_before = bare_loop_rate(recipe, args.seconds / 2)
        actor = actor_rate(recipe, args.seconds, Path(tmp))
        bare_after = bare_loop_rate(recipe, args.seconds / 2)
    bare = (bare_before + bare_after) / 2
    print(f"{args.env} {args.algo}-{args.aux} preset={args.preset}")
    print(f"bare loop (env + policy, one process): {bare:8.0f} steps/s  (before {bare_before:.0f}, after {bare_after:.0f})")
    print(f"spf actor publishing to a learner:      {actor:8.0f} steps/s")
    print(f"actor / bare = {actor / bare:.3f}x")


if __name__ == "__main__":
    main()
