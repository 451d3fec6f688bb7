"""The `spf` command line (typer). Every process of the topology is a subcommand of it.

    spf local    single-process reference loop (env + agent, no transport)
    spf up       the whole topology on one machine: Zenoh endpoint, learner, N actors, recorder
    spf learner | actor | recorder | router    one service each (what docker compose runs)
    spf inspect  summary of a recorded MCAP run
"""
from __future__ import annotations

import json
from typing import Optional

import typer

from spf_core.config import RunConfig, deep_merge, make_config, parse_override

app = typer.Typer(add_completion=False, no_args_is_help=True, help="SPF: distributed RL with Fourier state-sequence representations.")

EnvOpt = typer.Option("HalfCheetah-v5", "--env", help="gymnasium task id.")
AlgoOpt = typer.Option("sac", "--algo", help="sac or ppo.")
AuxOpt = typer.Option("spf", "--aux", help="raw, ofe, spf, sta1, stan, rew1, rewft.")
PresetOpt = typer.Option("small", "--preset", help="paper (exact paper sizes) or small (CPU-sized).")
StepsOpt = typer.Option(None, "--steps", help="Total env steps (default: the preset's).")
SeedOpt = typer.Option(0, "--seed", help="Run seed.")
DeviceOpt = typer.Option("auto", "--device", help="auto, cpu, cuda, cuda:N.")
AblationOpt = typer.Option([], "--ablation", help="notarg, nofreqloss, noproj, densenet, mlp, mlp-cat (repeatable).")
SetOpt = typer.Option([], "--set", help="Override any field: section.field=value, e.g. sac.hidden=[128,128] (repeatable).")


@app.callback()
def spf() -> None:
    """SPF: distributed RL with Fourier state-sequence representations."""


def build_run_config(env: str, algo: str, aux: str, preset: str, steps: Optional[int], seed: int, device: str,
                     ablations: list[str], sets: list[str]) -> RunConfig:
    """One RunConfig from the shared flags; a bad value exits with the field named."""
    overrides: dict = {"train": {"seed": seed, "device": device}}
    if steps is not None:
        overrides["train"]["total_steps"] = steps
    for text in sets:
        overrides = deep_merge(overrides, parse_override(text))
    try:
        return make_config(env, algo, aux, preset, tuple(ablations), overrides)
    except ValueError as exc:  # pydantic's ValidationError is a ValueError and names the field
        raise typer.BadParameter(str(exc)) from exc


@app.command()
def local(env: str = EnvOpt, algo: str = AlgoOpt, aux: str = AuxOpt, preset: str = PresetOpt,
          steps: Optional[int] = StepsOpt, seed: int = SeedOpt, device: str = DeviceOpt,
          ablation: list[str] = AblationOpt, set_: list[str] = SetOpt,
          json_out: Optional[str] = typer.Option(None, "--json", help="Write the evaluation history to this file.")) -> None:
    """Train in one process (no transport): the reference the distributed system is measured against."""
    from rich.console import Console

    from spf_core.loop import run_local

    cfg = build_run_config(env, algo, aux, preset, steps, seed, device, ablation, set_)
    console = Console()
    console.print(f"[bold]spf local[/] {cfg.train.env_id} {cfg.algo}-{cfg.aux.kind} preset={cfg.preset} "
                  f"steps={cfg.train.total_steps} seed={cfg.train.seed}")

    def show(info: dict) -> None:
        losses = " ".join(f"{k}={v:.3g}" for k, v in info.items() if k.endswith("loss"))
        rate = info["env_steps"] / max(info["elapsed"], 1e-9)
        console.print(f"step {info['env_steps']:>8}  eval {info['eval_return']:>9.1f}  "
                      f"updates {info['rl_updates']:>8}  {rate:7.0f} steps/s  {losses}")

    result = run_local(cfg, progress=show)
    console.print(f"done in {result.seconds:.1f}s; final eval return {result.evals[-1].mean_return:.1f}")
    if json_out:
        with open(json_out, "w") as f:
            json.dump({"config": cfg.model_dump(), "evals": [e.__dict__ for e in result.evals]}, f, indent=1)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
