"""PPO end to end: `spf up --algo ppo --aux raw` against Stable-Baselines3's PPO, same env and budget, one run.

Both train the same PPO for the same number of env steps: rollout 4000 steps, 10 epochs, minibatch
64, MLP [64, 64] for actor and critic, Adam at 3e-4, GAE(0.99, 0.95), clip 0.2, value coefficient
0.5, gradient norm 0.5, no entropy bonus, observations normalised by running statistics (spf's
`cpu`-independent PPO defaults; SB3 with `VecNormalize(norm_reward=False)`). The figure of merit
is env steps per second of wall time, start to finish (for spf: the whole topology, processes
started and stopped; for SB3: model construction to the end of `learn`).

spf runs `--actors` actor processes with K envs each, for every K of `--envs-per-actor`; SB3 runs
one process with its default torch threads, as its users run it, once with one env (the setting of
rl-baselines3-zoo's MuJoCo PPO) and once with as many envs as spf's largest topology
(`DummyVecEnv`, n_steps = rollout / envs, so the rollout size is the same). The target is judged
against SB3 with one env; the table shows both. All runs of a round are measured back to back and
`--repeat` rounds alternate them, so drifting load hits every variant. Target (issue 10): spf at
least 1.5x SB3's env steps/s.

Stable-Baselines3 is a bench-only dependency: `pip install -e ".[bench]"` (never a runtime one).

    python bench/ppo_vs_sb3.py [--env HalfCheetah-v5] [--steps 40000] [--actors 2] [--envs-per-actor 1,4] [--repeat 1]
    python bench/ppo_vs_sb3.py --returns 0,1,2 [--envs-per-actor 4]

``--returns SEEDS`` checks that the faster PPO learns as much: for each seed one spf run (2 actors x the
largest K) and one SB3 run with as many envs, then the final policy of each (spf: the last weights in the
run's recording; SB3: the trained model with its frozen observation statistics) evaluated on 10
deterministic episodes; printed per seed and as the mean over seeds. Its rates are not a speed result.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROLLOUT, EPOCHS, MINIBATCH = 4000, 10, 64


def spf_rate(env_id: str, steps: int, actors: int, envs: int, workdir: Path, seed: int = 0) -> float:
    cmd = [sys.executable, "-m", "services.cli", "up", "--env", env_id, "--algo", "ppo", "--aux", "raw",
           "--seed", str(seed), "--preset", "small", "--steps", str(steps), "--actors", str(actors),
           "--envs-per-actor", str(envs),
           "--run-id", f"bench-ppo-{int(time.time())}", "--out", str(workdir),
           "--set", f"ppo.rollout_steps={ROLLOUT}", "--set", f"ppo.epochs={EPOCHS}",
           "--set", f"ppo.minibatch={MINIBATCH}", "--set", "train.eval_interval=100000000"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"spf up exited {proc.returncode}:\n{proc.stdout[-3000:]}")
    return steps / wall


def sb3_rate(env_id: str, steps: int, envs: int = 1, seed: int = 0, returns: list | None = None) -> float:
    """SB3's env steps/s; with `returns` given, the trained policy's 10 deterministic episodes go in it."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    t0 = time.perf_counter()
    venv = VecNormalize(DummyVecEnv([lambda: gym.make(env_id)] * envs), norm_obs=True, norm_reward=False)
    model = PPO("MlpPolicy", venv, n_steps=ROLLOUT // envs, batch_size=MINIBATCH, n_epochs=EPOCHS, learning_rate=3e-4,
                gamma=0.99, gae_lambda=0.95, clip_range=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
                policy_kwargs={"net_arch": [64, 64], "activation_fn": torch.nn.Tanh}, device="cpu", seed=seed,
                verbose=0)
    model.learn(total_timesteps=steps)
    rate = steps / (time.perf_counter() - t0)
    if returns is not None:
        venv.training = False  # evaluate with the observation statistics frozen, as spf's evaluation does
        mean, _ = evaluate_policy(model, venv, n_eval_episodes=10, deterministic=True)
        returns.append(float(mean))
    return rate


def spf_final_return(workdir: Path) -> float:
    """The last published weights of the run recorded under `workdir`, on 10 deterministic episodes."""
    from services.offline.evaluate import evaluate_recorded
    from services.recording.reader import open_recording

    recordings = sorted(workdir.rglob("*.mcap"))
    return evaluate_recorded(open_recording(recordings[-1]), "latest", episodes=10).mean


def compare_returns(args: argparse.Namespace, seeds: list[int]) -> None:
    k = max(int(k) for k in args.envs_per_actor.split(","))
    envs = args.actors * k
    spf, sb3 = [], []
    with tempfile.TemporaryDirectory(prefix="spf-bench-ppo-returns-") as tmp:
        for seed in seeds:
            workdir = Path(tmp) / f"seed-{seed}"
            spf_rate(args.env, args.steps, args.actors, k, workdir, seed)
            spf.append(spf_final_return(workdir))
            sb3_rate(args.env, args.steps, envs, seed, sb3)
            print(f"seed {seed}: spf {args.actors}x{k} {spf[-1]:.1f}, SB3 {envs} envs {sb3[-1]:.1f}", flush=True)
    print(f"{args.env}, PPO, {args.steps} env steps; final return, 10 deterministic episodes per seed, "
          f"mean over seeds {seeds}: spf {sum(spf) / len(spf):.1f}, SB3 {sum(sb3) / len(sb3):.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--steps", type=int, default=40_000, help="env steps (a multiple of the 4000-step rollout)")
    parser.add_argument("--actors", type=int, default=2)
    parser.add_argument("--envs-per-actor", default="1,4", help="K values (envs per actor process), comma-separated")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--returns", default=None, help="seeds (comma-separated): compare final returns instead")
    args = parser.parse_args()
    try:
        import stable_baselines3
    except ImportError:
        sys.exit('bench/ppo_vs_sb3.py needs Stable-Baselines3: pip install -e ".[bench]"')
    if args.returns:
        return compare_returns(args, [int(s) for s in args.returns.split(",")])
    ks = [int(k) for k in args.envs_per_actor.split(",")]
    sb3_envs = sorted({1, args.actors * max(ks)})
    rates: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory(prefix="spf-bench-ppo-") as tmp:
        for i in range(args.repeat):
            for k in ks:
                workdir = Path(tmp) / f"{i}-{k}"
                rate = spf_rate(args.env, args.steps, args.actors, k, workdir)
                rates.setdefault(f"spf {args.actors}x{k}", []).append(rate)
            for n in sb3_envs:
                rates.setdefault(f"SB3 {n}", []).append(sb3_rate(args.env, args.steps, n))
            print(f"round {i + 1}: " + ", ".join(f"{name} {r[-1]:.0f}" for name, r in rates.items()), flush=True)
    best = {name: max(r) for name, r in rates.items()}
    print(f"{args.env}, PPO, {args.steps} env steps, rollout {ROLLOUT}, {EPOCHS} epochs, minibatch {MINIBATCH}; "
          f"SB3 {stable_baselines3.__version__}; env steps/s of wall time, best of {args.repeat}")
    print(f"{'run':<24} {'envs':>5} {'steps/s':>9} {'vs SB3 1 env':>13} {'vs SB3 same envs':>17}")
    for k in ks:
        name, envs = f"spf {args.actors}x{k}", args.actors * k
        same = best.get(f"SB3 {envs}")
        print(f"{'spf up, ' + str(args.actors) + ' actors x ' + str(k):<24} {envs:>5} {best[name]:>9.0f} "
              f"{best[name] / best['SB3 1']:>12.2f}x {'' if same is None else f'{best[name] / same:.2f}x':>17}")
    for n in sb3_envs:
        print(f"{'SB3, one process':<24} {n:>5} {best[f'SB3 {n}']:>9.0f}")
    top = max(best[f"spf {args.actors}x{k}"] for k in ks) / best["SB3 1"]
    print(f"spf (best K) / SB3 (1 env) = {top:.2f}x (target >= 1.5x: {'met' if top >= 1.5 else 'NOT met'})")


if __name__ == "__main__":
    main()
