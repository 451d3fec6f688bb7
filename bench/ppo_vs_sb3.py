"""PPO end to end: `spf up --algo ppo --aux raw` against Stable-Baselines3's PPO, same env and budget, one run.

Both train the same PPO for the same number of env steps: rollout 4000 steps, 10 epochs, minibatch
64, MLP [64, 64] for actor and critic, Adam at 3e-4, GAE(0.99, 0.95), clip 0.2, value coefficient
0.5, gradient norm 0.5, no entropy bonus, observations normalised by running statistics (spf's
`cpu`-independent PPO defaults; SB3 with `VecNormalize(norm_reward=False)`). The figure of merit
is env steps per second of wall time, start to finish (for spf: the whole topology, processes
started and stopped; for SB3: model construction to the end of `learn`). spf runs `--actors`
actor processes with `--envs-per-actor` envs each; SB3 one process with its default torch
threads, as its users run it. The two are measured alternately (`--repeat`) so drifting load
hits both. Target (issue 10): spf at least 1.5x SB3's env steps/s.

Stable-Baselines3 is a bench-only dependency: `pip install -e ".[bench]"` (never a runtime one).

    python bench/ppo_vs_sb3.py [--env HalfCheetah-v5] [--steps 40000] [--actors 2] [--envs-per-actor 1] [--repeat 1]
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROLLOUT, EPOCHS, MINIBATCH = 4000, 10, 64


def spf_rate(env_id: str, steps: int, actors: int, envs: int, workdir: Path) -> float:
    cmd = [sys.executable, "-m", "services.cli", "up", "--env", env_id, "--algo", "ppo", "--aux", "raw",
           "--preset", "small", "--steps", str(steps), "--actors", str(actors), "--envs-per-actor", str(envs),
           "--run-id", f"bench-ppo-{int(time.time())}", "--run-dir", str(workdir),
           "--set", f"ppo.rollout_steps={ROLLOUT}", "--set", f"ppo.epochs={EPOCHS}",
           "--set", f"ppo.minibatch={MINIBATCH}", "--set", "train.eval_interval=100000000"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"spf up exited {proc.returncode}:\n{proc.stdout[-3000:]}")
    return steps / wall


def sb3_rate(env_id: str, steps: int) -> float:
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    t0 = time.perf_counter()
    venv = VecNormalize(DummyVecEnv([lambda: gym.make(env_id)]), norm_obs=True, norm_reward=False)
    model = PPO("MlpPolicy", venv, n_steps=ROLLOUT, batch_size=MINIBATCH, n_epochs=EPOCHS, learning_rate=3e-4,
                gamma=0.99, gae_lambda=0.95, clip_range=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
                policy_kwargs={"net_arch": [64, 64], "activation_fn": torch.nn.Tanh}, device="cpu", seed=0, verbose=0)
    model.learn(total_timesteps=steps)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--steps", type=int, default=40_000, help="env steps (a multiple of the 4000-step rollout)")
    parser.add_argument("--actors", type=int, default=2)
    parser.add_argument("--envs-per-actor", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=1)
    args = parser.parse_args()
    try:
        import stable_baselines3
    except ImportError:
        sys.exit('bench/ppo_vs_sb3.py needs Stable-Baselines3: pip install -e ".[bench]"')
    spf, sb3 = [], []
    with tempfile.TemporaryDirectory(prefix="spf-bench-ppo-") as tmp:
        for i in range(args.repeat):
            spf.append(spf_rate(args.env, args.steps, args.actors, args.envs_per_actor, Path(tmp) / str(i)))
            sb3.append(sb3_rate(args.env, args.steps))
            print(f"round {i + 1}: spf {spf[-1]:.0f} env steps/s, SB3 {sb3[-1]:.0f} env steps/s", flush=True)
    best_spf, best_sb3 = max(spf), max(sb3)
    print(f"{args.env}, PPO, {args.steps} env steps, rollout {ROLLOUT}, {EPOCHS} epochs, minibatch {MINIBATCH}; "
          f"spf: {args.actors} actors x {args.envs_per_actor} envs; SB3 {stable_baselines3.__version__}, one process")
    print(f"spf up: {best_spf:8.0f} env steps/s of wall time (best of {args.repeat})")
    print(f"SB3:    {best_sb3:8.0f} env steps/s of wall time (best of {args.repeat})")
    ratio = best_spf / best_sb3
    print(f"spf / SB3 = {ratio:.2f}x (target >= 1.5x: {'met' if ratio >= 1.5 else 'NOT met'})")


if __name__ == "__main__":
    main()
