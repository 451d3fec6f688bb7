"""PPO's update on one rollout (GAE + 10 epochs of minibatch steps) of this tree against another commit.

    python bench/ppo_update.py --against 9fd51e7 [--env HalfCheetah-v5] [--rounds 5] [--threads 1]

The other commit is checked out in a temporary `git worktree`. One child process per tree times
`PpoAgent.ppo_update` on the same seeded 4,000-step rollout (8 segments of 500 rows, as 2 actors x 4
envs deliver it; rollout 4000, 10 epochs, minibatch 64: 620 minibatch steps), in alternating rounds
(old, new, old, new, ...), so a machine whose speed drifts hits both alike; each tree keeps its best
round. Printed: seconds per rollout update, milliseconds per minibatch step, and new/old.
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
from spf_core.agent import make_agent
from spf_core.config import make_config
from spf_core.envs import env_dims

env, threads, repeats = sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
torch.set_num_threads(threads)
cfg = make_config(env, "ppo", "raw", "small", overrides={
    "ppo": {"rollout_steps": 4000, "epochs": 10, "minibatch": 64}, "train": {"torch_threads": threads}})
obs_dim, act_dim = env_dims(env)
agent = make_agent(cfg, obs_dim, act_dim, device="cpu")
rng = np.random.default_rng(0)
def segment(n=500):
    return {"obs": rng.standard_normal((n, obs_dim), dtype=np.float32),
            "act": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
            "logp": rng.standard_normal(n, dtype=np.float32) - 5.0, "rew": rng.standard_normal(n, dtype=np.float32),
            "next_obs": rng.standard_normal((n, obs_dim), dtype=np.float32), "terminated": np.zeros(n, bool),
            "truncated": np.arange(n) % 1000 == 999}
segments = [segment() for _ in range(8)]
agent.ppo_update(segments)  # first-call allocations
best = float("inf")
for _ in range(repeats):
    t = time.perf_counter()
    agent.ppo_update(segments)
    best = min(best, time.perf_counter() - t)
print(json.dumps({"seconds": best}))
"""


def time_tree(tree: Path, env: str, threads: int, repeats: int) -> float:
    out = subprocess.run([sys.executable, "-c", CHILD, str(tree), env, str(threads), str(repeats)],
                         capture_output=True, text=True, check=True, cwd=tree)
    return json.loads(out.stdout.strip().splitlines()[-1])["seconds"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--against", required=True, help="the commit to compare with")
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=2, help="updates timed per round (the best counts)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="spf-bench-ppo-update-") as tmp:
        old = Path(tmp) / "old"
        subprocess.run(["git", "worktree", "add", "--detach", str(old), args.against], cwd=ROOT, check=True,
                       capture_output=True)
        try:
            best = {"old": float("inf"), "new": float("inf")}
            for _ in range(args.rounds):
                for name, tree in (("old", old), ("new", ROOT)):
                    best[name] = min(best[name], time_tree(tree, args.env, args.threads, args.repeats))
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(old)], cwd=ROOT, check=False)
    steps = 10 * (4000 // 64)
    print(f"PPO update, {args.env}, 4000-row rollout, 10 epochs x {4000 // 64} minibatches of 64, "
          f"{args.threads} thread(s), best of {args.rounds} alternating rounds")
    for name, label in (("old", args.against), ("new", "this tree")):
        print(f"  {label:>12}: {best[name]:.3f} s per rollout update, {best[name] / steps * 1e3:.2f} ms per minibatch")
    print(f"  new/old speed: {best['old'] / best['new']:.2f}x")


if __name__ == "__main__":
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    main()
