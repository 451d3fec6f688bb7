"""Actor env steps/s with K = 1, 4, 16 envs per process, against the bare loop of the same K envs.

For each K, side by side in this one invocation:
- bare env loop: K `EnvRunner`s stepped in turn with uniform random actions, no policy, no transport;
- env + policy: the same, with ONE batched policy forward for the K envs per step (what the actor
  computes), still in-process;
- actor: a real `spf actor --envs K` process publishing to a real `spf learner` (ingesting, a credit
  window large enough never to throttle) through a Zenoh router; its rate is read from its own
  metrics messages once it acts with learned weights. One learner serves the three actors in turn.

    python bench/actor.py [--env HalfCheetah-v5] [--aux spf] [--preset small] [--seconds 10] [--envs 1 4 16]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from services.actor.process import TracedPolicy
from services.protocol import bus, wire
from services.settings import AgentRecipe
from spf_core.agent import make_policy
from spf_core.envs import EnvRunner, env_dims

from topology import BenchTopology


@dataclass
class Rate:
    """Env steps per second of wall time, and per second of the CPU time the loop (or process) used."""

    wall: float
    cpu: float

    def __add__(self, other: "Rate") -> "Rate":
        return Rate((self.wall + other.wall) / 2, (self.cpu + other.cpu) / 2)  # the mean of two measurements


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, all its threads (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bare_loop_rate(recipe: AgentRecipe, envs: int, seconds: float, with_policy: bool) -> Rate:
    """Env steps/s of ``envs`` EnvRunners in one loop: random actions, or one batched policy forward per step."""
    torch.set_num_threads(1)
    cfg = recipe.resolve()
    obs_dim, act_dim = env_dims(cfg.train.env_id)
    policy = TracedPolicy(make_policy(cfg, obs_dim, act_dim))  # what the actor runs
    runners = [EnvRunner(cfg.train.env_id, 1 + k) for k in range(envs)]
    rng = np.random.default_rng(0)

    def step_all() -> None:
        if with_policy:
            acts, logps = policy(np.stack([r.obs for r in runners]))
        else:
            acts, logps = rng.uniform(-1.0, 1.0, (envs, act_dim)).astype(np.float32), np.zeros(envs, np.float32)
        for r, a, lp in zip(runners, acts, logps):
            r.step_action(a, float(lp))

    for _ in range(max(200 // envs, 20)):
        step_all()
    n, t0, c0 = 0, time.perf_counter(), time.thread_time()
    while time.perf_counter() - t0 < seconds:
        step_all()
        n += envs
    rate = Rate(n / (time.perf_counter() - t0), n / (time.thread_time() - c0))
    for r in runners:
        r.close()
    return rate


class ActorRates:
    """One learner through a router; actors started one at a time, each measured from its metrics."""

    def __init__(self, recipe: AgentRecipe, workdir: Path):
        self.workdir = workdir
        self.env = {"SPF_AGENT__ENV": recipe.env, "SPF_AGENT__ALGO": recipe.algo, "SPF_AGENT__AUX": recipe.aux,
                    "SPF_AGENT__PRESET": recipe.preset, "SPF_AGENT__STEPS": "1000000000",
                    # The learner ingests at a tiny update-to-data ratio: on a 2-core machine a training learner
                    # would take the actor's core, and this measures the actor and its transport, not the CPU split.
                    "SPF_AGENT__OVERRIDES": '{"train": {"warmup_steps": 0, "pretrain_updates": 0, '
                                            '"eval_interval": 1000000000}, "sac": {"utd": 0.001}}',
                    "SPF_LEARNER__CREDIT_WINDOW": "10000000", "SPF_LEARNER__WEIGHTS_EVERY": "1"}
        self.samples: dict[str, list[tuple[float, float, float]]] = {}
        self.pids: dict[str, int] = {}
        self.lock = threading.Lock()

    def on_metrics(self, key: str, payload: bytes) -> None:
        values = wire.decode(payload, wire.Metrics, "bench").values
        who = wire.parse_key(key)[2]
        if values.get("policy_version", -1) >= 1 and who in self.pids:
            try:
                cpu = cpu_seconds(self.pids[who])
            except OSError:  # it just exited
                return
            with self.lock:
                self.samples.setdefault(who, []).append((time.monotonic(), values["env_steps"], cpu))

    def __enter__(self) -> "ActorRates":
        self.topo = BenchTopology(self.workdir, "bench", self.env).__enter__()
        self.session = self.topo.session()
        self.sub = bus.subscribe(self.session, wire.metrics_wildcard("bench"), self.on_metrics)
        self.topo.start("learner", "learner")
        return self

    def __exit__(self, *exc) -> None:
        self.sub.undeclare()
        self.session.close()
        self.topo.__exit__(*exc)

    def rate(self, envs: int, seconds: float) -> Rate:
        name = f"actor-k{envs}"
        proc = self.topo.start(name, "actor", "--id", f"k{envs}", "--envs", str(envs))
        self.pids[name] = proc.pid
        deadline = time.monotonic() + 120 + seconds
        try:
            while time.monotonic() < deadline and proc.poll() is None:
                time.sleep(0.5)
                with self.lock:
                    got = self.samples.get(name, [])
                    if len(got) >= 2 and got[-1][0] - got[1][0] >= seconds:
                        break
        finally:
            proc.terminate()
            proc.wait(30)
        with self.lock:
            got = self.samples.get(name, [])
        if len(got) < 3:
            raise RuntimeError(f"actor {name} never acted with learned weights; see the logs in {self.workdir}:\n"
                               + (self.workdir / f"{name}.log").read_text()[-2000:]
                               + (self.workdir / "learner.log").read_text()[-2000:])
        (t0, s0, c0), (t1, s1, c1) = got[1], got[-1]  # skip the first, partial, interval
        return Rate((s1 - s0) / (t1 - t0), (s1 - s0) / (c1 - c0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--algo", default="sac")
    parser.add_argument("--aux", default="spf")
    parser.add_argument("--preset", default="small")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 4, 16])
    args = parser.parse_args()
    recipe = AgentRecipe(env=args.env, algo=args.algo, aux=args.aux, preset=args.preset)
    rows = []
    with tempfile.TemporaryDirectory(prefix="spf-bench-") as tmp, ActorRates(recipe, Path(tmp)) as actors:
        for k in args.envs:
            bare = bare_loop_rate(recipe, k, args.seconds / 2, with_policy=False)
            policy = bare_loop_rate(recipe, k, args.seconds / 2, with_policy=True)
            actor = actors.rate(k, args.seconds)
            bare = bare + bare_loop_rate(recipe, k, args.seconds / 2, with_policy=False)  # before and after
            rows.append((k, bare, policy, actor))
            print(f"  K={k}: bare {bare}, env+policy {policy}, actor {actor}", flush=True)
    print(f"{args.env} {args.algo}-{args.aux} preset={args.preset}, 1 torch thread; "
          "env steps per second of wall time / per CPU-second used (the second is what a free core would give)")
    print("| K envs | bare env loop | env + batched policy | actor process | actor / bare | actor / actor K=1 |")
    print("|---|---|---|---|---|---|")
    base = rows[0][3]
    for k, bare, policy, actor in rows:
        print(f"| {k} | {bare.wall:.0f} / {bare.cpu:.0f} | {policy.wall:.0f} / {policy.cpu:.0f} | "
              f"{actor.wall:.0f} / {actor.cpu:.0f} | {actor.wall / bare.wall:.2f}x / {actor.cpu / bare.cpu:.2f}x | "
              f"{actor.wall / base.wall:.2f}x / {actor.cpu / base.cpu:.2f}x |")


if __name__ == "__main__":
    main()
