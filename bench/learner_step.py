"""One learner update (aux + SAC, per env step): this tree's compile modes side by side, or against a commit.

    python bench/learner_step.py --modes off,losses,step [--env Hopper-v5] [--preset cpu] [--aux spf] [--threads 1]
    python bench/learner_step.py --against 5931d3e [--env Hopper-v5] [--preset cpu] [--aux ofe,spf,spf+mse]
                                 [--threads 1,2] [--rounds 5] [--seconds 3] [--compile]

Both time `Agent.rl_step` on the same seeded replay ring (batch 256) in a child process per setting and
keep the best 0.5 s slice. ``--modes``: one child per (aux, threads) setting builds one agent per mode
(off: eager; losses: ``train.compile`` of the aux and SAC losses; step: ``train.compile_scope = "step"``,
the whole update as one compiled function), times the first update apart (the compile, on an empty
inductor cache of its own), then times the agents in turn, slice after slice, so a machine whose speed
drifts hits every mode alike; printed: updates/s per mode, each mode's ratio to the first, the first
update's seconds. ``--against``: the other commit is checked out in a temporary `git worktree`, and one
child per tree runs in alternating rounds (old, new, old, new, ...); printed per setting: updates/s of
both, the ratio new/old, and the time per update that is not matmul (total minus the FLOPs of one update,
counted by torch's FlopCounterMode, at the sgemm rate measured in the same child). ``--compile``: this
tree's updates run with ``train.compile`` (compiled before timing), the other commit's eagerly.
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
modes = sys.argv[7].split(",")
torch.set_num_threads(threads)
aux, *ablations = variant.split("+")
from spf_core.config import TrainConfig
scoped = "compile_scope" in TrainConfig.model_fields  # older trees: train.compile compiles the losses
COMPILE = {"off": {}, "losses": {"compile": True, **({"compile_scope": "losses"} if scoped else {})},
           "step": {"compile": True, "compile_scope": "step"}}
obs_dim, act_dim = env_dims(env)
rng = np.random.default_rng(0)
n = 20_000
buf = ReplayBuffer(n, obs_dim, act_dim)
obs = rng.normal(size=(n + 1, obs_dim)).astype(np.float32)
buf.add(obs[:-1], rng.uniform(-1, 1, (n, act_dim)).astype(np.float32), rng.normal(size=n).astype(np.float32),
        obs[1:], np.zeros(n, bool), (np.arange(n) % 1000) == 999, np.arange(n) // 1000)

def step_of(agent):
    return getattr(agent, "rl_step", None) or agent.sac_step  # commits before the algorithm families: sac_step


def build(mode):
    over = {"train": {"torch_threads": threads, **COMPILE[mode]}}
    if "mse" in ablations:
        over["aux"] = {"distance": "mse"}
    torch.manual_seed(0)
    cfg = make_config(env, "sac", aux, preset, overrides=over)
    return getattr(agents, "make_agent", getattr(agents, "Agent", None))(cfg, obs_dim, act_dim)  # older: Agent

agents_by_mode, first = {}, {}
for mode in modes:
    agent = agents_by_mode[mode] = build(mode)
    t = time.perf_counter()
    step_of(agent)(buf)
    first[mode] = time.perf_counter() - t
    for _ in range(20):
        step_of(agent)(buf)
with FlopCounterMode(display=False) as counter:
    step_of(build("off"))(buf)
flops = counter.get_total_flops()
a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
t = time.perf_counter(); k = 0
while time.perf_counter() - t < 0.5:
    a @ b; k += 1
gemm = 2 * 1024 ** 3 * k / (time.perf_counter() - t)
best = dict.fromkeys(modes, 0.0)
end = time.perf_counter() + seconds * len(modes)
while time.perf_counter() < end:
    for mode, agent in agents_by_mode.items():
        t, m = time.perf_counter(), 0
        while time.perf_counter() - t < 0.5:
            step_of(agent)(buf); m += 1
        best[mode] = max(best[mode], m / (time.perf_counter() - t))
print(json.dumps({"ups": best, "first_s": first, "flops": flops, "gemm": gemm}))
"""


def measure(tree: Path, env: str, preset: str, variant: str, threads: int, seconds: float, modes: list[str],
            cache: str | None = None) -> dict:
    """One child's result: per mode the best updates/s and the first update's seconds; FLOPs and sgemm rate."""
    env_vars = {**os.environ, "OMP_NUM_THREADS": str(threads), **({"TORCHINDUCTOR_CACHE_DIR": cache} if cache else {})}
    out = subprocess.run([sys.executable, "-c", CHILD, str(tree), env, preset, variant, str(threads), str(seconds),
                          ",".join(modes)], capture_output=True, text=True, env=env_vars)
    if out.returncode != 0:
        raise SystemExit(f"child for {tree} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def compare_modes(args: argparse.Namespace) -> None:
    """This tree's compile modes side by side, one child per setting (each with an empty inductor cache)."""
    modes = args.modes.split(",")
    print(f"{args.env}, preset {args.preset}, batch 256, one aux + one SAC update; train.compile modes side by side "
          f"in one process, best 0.5 s slice of {args.seconds * len(modes):.0f} s in turn, best of {args.rounds} "
          f"process(es); first = the first update's seconds (the compile, empty inductor cache)")
    print(f"{'variant':<10} {'thr':>3} " + " ".join(f"{m + ' upd/s':>12}" for m in modes) + " "
          + " ".join(f"{m + '/' + modes[0]:>12}" for m in modes[1:]) + " "
          + " ".join(f"{m + ' first s':>14}" for m in modes))
    for variant in args.aux.split(","):
        for threads in (int(t) for t in args.threads.split(",")):
            runs = []
            for _ in range(args.rounds):
                with tempfile.TemporaryDirectory() as cache:
                    runs.append(measure(ROOT, args.env, args.preset, variant, threads, args.seconds, modes, cache))
            ups = {m: max(r["ups"][m] for r in runs) for m in modes}
            print(f"{variant:<10} {threads:>3} " + " ".join(f"{ups[m]:>12.1f}" for m in modes) + " "
                  + " ".join(f"{ups[m] / ups[modes[0]]:>11.2f}x" for m in modes[1:]) + " "
                  + " ".join(f"{runs[0]['first_s'][m]:>14.1f}" for m in modes), flush=True)


def compare_trees(args: argparse.Namespace) -> None:
    """This tree against `--against`, alternating child processes, the best round of each."""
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
                    tree_rows(args, old, variant, threads)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old)], capture_output=True)


def tree_rows(args: argparse.Namespace, old: Path, variant: str, threads: int) -> None:
    best: dict[str, dict | None] = {"old": None, "new": None}
    for _ in range(args.rounds):
        for name, tree in (("old", old), ("new", ROOT)):
            mode = "losses" if args.compile and name == "new" else "off"
            r = measure(tree, args.env, args.preset, variant, threads, args.seconds, [mode])
            r = {"ups": r["ups"][mode], "flops": r["flops"], "gemm": r["gemm"]}
            if best[name] is None or r["ups"] > best[name]["ups"]:
                best[name] = r
    o, n = best["old"], best["new"]
    rest = {k: 1e3 * (1 / r["ups"] - r["flops"] / r["gemm"]) for k, r in best.items()}
    print(f"{variant:<10} {threads:>3} {o['ups']:>10.1f} {n['ups']:>10.1f} {n['ups'] / o['ups']:>7.2f}x "
          f"{rest['old']:>18.1f} {rest['new']:>18.1f}", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modes", help="this tree's compile modes side by side, e.g. off,losses,step (no --against)")
    p.add_argument("--against", help="the commit to compare with (e.g. 5931d3e)")
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--aux", default="ofe,spf,spf+mse")
    p.add_argument("--threads", default="1,2")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--seconds", type=float, default=3.0, help="timing seconds per tree (per mode with --modes)")
    p.add_argument("--compile", action="store_true", help="this tree's updates with train.compile (the other's eager)")
    args = p.parse_args()
    if (args.modes is None) == (args.against is None):
        p.error("give one of --modes and --against")
    if args.modes:
        compare_modes(args)
    else:
        compare_trees(args)


if __name__ == "__main__":
    main()
