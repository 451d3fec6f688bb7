"""PPO end to end: `spf up --algo ppo --aux raw` against Stable-Baselines3's PPO, same env, same work.

Both train for the same number of env steps with the same rollout size, epochs, minibatch, networks
((64, 64) tanh), GAE, clip, learning rate and observation normalisation (SB3: VecNormalize on
observations only), one torch thread for the update (the spf learner's). SB3 evaluates nothing; spf
runs no periodic evaluation here, only its final one, cut to one episode (in its time); its recorder
writes every stream as always. Timed here, in this one invocation, each in its own fresh process:

- spf: the wall time of the whole `spf up` command (router, recorder, learner, actors started,
  trained, stopped) and, from its recording, the time from the first transition batch to the
  learner's last trace message (after its last update, final evaluation and checkpoint);
- SB3: the wall time of a process that builds `PPO` and runs `learn`, and of `learn` alone.

SB3 is a bench-only extra, never a dependency of spf: install it into the venv without letting pip
touch torch:  `.venv/bin/pip install --no-deps stable-baselines3 cloudpickle`  (or `pip install -e .[bench]`
where torch is already installed).

    python bench/ppo.py [--env HalfCheetah-v5] [--steps 16384] [--actors 2] [--envs-per-actor 8]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from services.protocol import wire
from services.recording.reader import iter_messages
from services.settings import AgentRecipe

REPO = Path(__file__).resolve().parents[1]

SB3_SCRIPT = r"""
import json, sys, time
t_start = time.perf_counter()
import torch
torch.set_num_threads(1)
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize
a = json.loads(sys.argv[1])
env = VecNormalize(make_vec_env(a["env"], n_envs=1, seed=a["seed"]), norm_obs=True, norm_reward=False)
model = PPO("MlpPolicy", env, n_steps=a["rollout"], batch_size=a["minibatch"], n_epochs=a["epochs"],
            learning_rate=a["lr"], gamma=a["gamma"], gae_lambda=a["gae_lambda"], clip_range=a["clip"],
            ent_coef=a["ent_coef"], vf_coef=a["vf_coef"], max_grad_norm=a["max_grad_norm"],
            policy_kwargs={"net_arch": a["hidden"], "activation_fn": torch.nn.Tanh}, seed=a["seed"], device="cpu")
t_learn = time.perf_counter()
model.learn(total_timesteps=a["steps"])
t_end = time.perf_counter()
print(json.dumps({"wall": t_end - t_start, "learn": t_end - t_learn, "steps": model.num_timesteps}))
"""


def run_spf(args, workdir: Path) -> dict:
    cmd = [sys.executable, "-m", "services.cli", "up", "--env", args.env, "--algo", "ppo", "--aux", "raw",
           "--preset", args.preset, "--steps", str(args.steps), "--actors", str(args.actors),
           "--envs-per-actor", str(args.envs_per_actor), "--run-id", "ppo-bench", "--run-dir", str(workdir),
           "--set", "train.warmup_steps=0", "--set", "train.eval_interval=1000000000",
           "--set", "train.eval_episodes=1"]  # the one evaluation left: the final one, a single episode
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"spf up failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    first, last, rows = None, None, 0
    mcap = next((workdir / "ppo-bench").glob("*.mcap"))
    for m in iter_messages(mcap):  # from the first transition batch to the learner's last trace (after its last update)
        kind = wire.message_type_for_key(m.topic)
        if kind is wire.TransitionBatch:
            first = m.log_time if first is None else first
            rows += wire.decode(m.data, wire.TransitionBatch, "ppo-bench").n
        elif kind is wire.Trace:
            last = m.log_time
    return {"wall": wall, "training": (last - first) / 1e9, "steps": rows}


def run_sb3(args, cfg) -> dict:
    p = cfg.ppo
    params = {"env": args.env, "seed": 0, "steps": args.steps, "rollout": p.rollout_steps, "minibatch": p.minibatch,
              "epochs": p.epochs, "lr": p.lr, "gamma": p.gamma, "gae_lambda": p.gae_lambda, "clip": p.clip,
              "ent_coef": p.ent_coef, "vf_coef": p.vf_coef, "max_grad_norm": p.max_grad_norm, "hidden": list(p.hidden)}
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", SB3_SCRIPT, json.dumps(params)], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"SB3 failed (is it installed? see this file's docstring):\n{proc.stderr[-3000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    return {"wall": wall, "learn": out["learn"], "steps": out["steps"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--preset", default="small")
    parser.add_argument("--steps", type=int, default=8 * 2048)
    parser.add_argument("--actors", type=int, default=2)
    parser.add_argument("--envs-per-actor", type=int, default=8)
    args = parser.parse_args()
    cfg = AgentRecipe(env=args.env, algo="ppo", aux="raw", preset=args.preset, steps=args.steps).resolve()
    p = cfg.ppo
    print(f"{args.env} PPO, {args.steps} env steps, rollout {p.rollout_steps}, {p.epochs} epochs, minibatch "
          f"{p.minibatch}, hidden {p.hidden}; spf: {args.actors} actors x {args.envs_per_actor} envs", flush=True)
    with tempfile.TemporaryDirectory(prefix="spf-bench-ppo-") as tmp:
        spf = run_spf(args, Path(tmp))
    print(f"  spf up: {spf}", flush=True)
    sb3 = run_sb3(args, cfg)
    print(f"  SB3:    {sb3}", flush=True)
    print("| | env steps | wall time (whole process) | env steps/s of wall time | training only | env steps/s |")
    print("|---|---|---|---|---|---|")
    print(f"| spf up | {spf['steps']} | {spf['wall']:.1f} s | {spf['steps'] / spf['wall']:.0f} | "
          f"{spf['training']:.1f} s (first batch to last update) | {spf['steps'] / spf['training']:.0f} |")
    print(f"| SB3 PPO | {sb3['steps']} | {sb3['wall']:.1f} s | {sb3['steps'] / sb3['wall']:.0f} | "
          f"{sb3['learn']:.1f} s (learn) | {sb3['steps'] / sb3['learn']:.0f} |")
    print(f"spf / SB3: {sb3['wall'] / spf['wall']:.2f}x (whole process), {sb3['learn'] / spf['training']:.2f}x (training)")


if __name__ == "__main__":
    main()
