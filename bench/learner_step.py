"""One learner update (aux + SAC, the per-env-step unit) of this tree against another commit, side by side.

    python bench/learner_step.py --against 5931d3e [--env Hopper-v5] [--preset cpu] [--aux ofe,spf,spf+mse]
                                 [--threads 1,2] [--rounds 5] [--seconds 3] [--compile]

The other commit is checked out in a temporary `git worktree`. For every (aux, threads) setting one
child process per tree times `Agent.rl_step` on the same seeded replay ring (batch 256), in
alternating rounds (old, new, old, new, ...), so a machine whose speed drifts hits both alike; each
tree keeps its best round. Printed per setting: updates/s of both, the ratio new/old, and the time
per update that is not matmul (total minus the FLOPs of one update, counted by torch's
FlopCounterMode, at the sgemm rate measured in the same child). ``--compile``: this tree's updates run
with ``train.compile`` (torch.compile, compiled before timing), the other commit's eagerly.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, os, sys, time
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, sys.argv[1])
import numpy as np, torch
from torch.utils.flop_counter import FlopCounterMode
import spf_core.agent as agents
from spf_core.buffers import ReplayBuffer
from spf_core.config import make_config
from spf_core.envs import env_dims

env, preset, variant, threads, seconds = sys.argv[2], sys.argv[3], sys.argv[4], int(sys.argv[5]), float(sys.argv[6])
torch.set_num_threads(threads)
aux, *ablations = variant.split("+")
over = {"train": {"torch_threads": threads, **({"compile": True} if sys.argv[7] == "1" else {})}}
if "mse" in ablations:
    over["aux"] = {"distance": "mse"}
cfg = make_config(env, "sac", aux, preset, overrides=over)
obs_dim, act_dim = env_dims(env)
torch.manual_seed(0)
agent = getattr(agents, "make_agent", getattr(agents, "Agent", None))(cfg, obs_dim, act_dim)  # older trees: Agent
rng = np.random.default_rng(0)
n = 20_000
buf = ReplayBuffer(n, obs_dim, act_dim)
obs = rng.normal(size=(n + 1, obs_dim)).astype(np.float32)
buf.add(obs[:-1], rng.uniform(-1, 1, (n, act_dim)).astype(np.float32), rng.normal(size=n).astype(np.float32),
        obs[1:], np.zeros(n, bool), (np.arange(n) % 1000) == 999, np.arange(n) // 1000)
for _ in range(20):
    agent.rl_step(buf)
with FlopCounterMode(display=False) as counter:
    agent.rl_step(buf)
flops = counter.get_total_flops()
a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
t = time.perf_counter(); k = 0
while time.perf_counter() - t < 0.5:
    a @ b; k += 1
gemm = 2 * 1024 ** 3 * k / (time.perf_counter() - t)
best = 0.0
end = time.perf_counter() + seconds
while time.perf_counter() < end:
    t, m = time.perf_counter(), 0
    while time.perf_counter() - t < 0.5:
        agent.rl_step(buf); m += 1
    best = max(best, m / (time.perf_counter() - t))
print(json.dumps({"ups": best, "flops": flops, "gemm": gemm}))
"""


def measure(tree: Path, env: str, preset: str, variant: str, threads: int, seconds: float, compile: bool) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, str(tree), env, preset, variant, str(threads), str(seconds),
                          "1" if compile else "0"],
                         capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": str(threads)})
    if out.returncode != 0:
        raise SystemExit(f"child for {tree} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--against", required=True, help="the commit to compare with (e.g. 5931d3e)")
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--aux", default="ofe,spf,spf+mse")
    p.add_argument("--threads", default="1,2")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--compile", action="store_true", help="this tree's updates with train.compile (the other's eager)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        old = Path(tmp) / "old"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(old), args.against], check=True,
                       capture_output=True)
        try:
            print(f"{args.env}, preset {args.preset}, batch 256, one aux + one SAC update; "
                  f"old = {args.against}, new = this tree{' compiled' if args.compile else ''}; "
                  f"best of {args.rounds} alternating rounds")
            print(f"{'variant':<10} {'thr':>3} {'old upd/s':>10} {'new upd/s':>10} {'new/old':>8} "
                  f"{'old non-matmul ms':>18} {'new non-matmul ms':>18}")
            for variant in args.aux.split(","):
                for threads in (int(t) for t in args.threads.split(",")):
                    best = {"old": None, "new": None}
                    for _ in range(args.rounds):
                        for name, tree in (("old", old), ("new", ROOT)):
                            r = measure(tree, args.env, args.preset, variant, threads, args.seconds,
                                        args.compile and name == "new")
                            if best[name] is None or r["ups"] > best[name]["ups"]:
                                best[name] = r
                    o, n = best["old"], best["new"]
                    rest = {k: 1e3 * (1 / r["ups"] - r["flops"] / r["gemm"]) for k, r in best.items()}
                    print(f"{variant:<10} {threads:>3} {o['ups']:>10.1f} {n['ups']:>10.1f} "
                          f"{n['ups'] / o['ups']:>7.2f}x {rest['old']:>18.1f} {rest['new']:>18.1f}", flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old)], capture_output=True)


if __name__ == "__main__":
    main()
