"""Options shared by several `spf` commands; the lists of choices come from the config's Literal types."""
from __future__ import annotations

from pathlib import Path

import typer

from spf_core.config import Ablation, Algo, AuxKind, Preset, choices
from services.exit_codes import ExitCode

ALGO_HELP = choices("RL algorithm", Algo)
AUX_HELP = choices("Auxiliary task", AuxKind)
PRESET_HELP = choices("Network and budget sizes", Preset) + " paper: the paper's exact sizes; small: CPU-sized."
ABLATION_HELP = choices("Paper ablation (repeatable)", Ablation)
SET_HELP = "Override any field: section.field=value, e.g. sac.hidden=[128,128] (repeatable)."

# spf local: defaults in the flags
ENV_HELP = "gymnasium task id, or module:EnvId for a task of your own (importing the module registers it)."
EnvOpt = typer.Option("HalfCheetah-v5", "--env", help=ENV_HELP)
AlgoOpt = typer.Option("sac", "--algo", help=ALGO_HELP)
AuxOpt = typer.Option("spf", "--aux", help=AUX_HELP)
PresetOpt = typer.Option("small", "--preset", help=PRESET_HELP)
SeedOpt = typer.Option(0, "--seed", help="Run seed.")
DeviceOpt = typer.Option("auto", "--device", help="auto, cpu, cuda, cuda:N.")
StepsOpt = typer.Option(None, "--steps", help="Total env steps (default: the preset's).")
AblationOpt = typer.Option([], "--ablation", help=ABLATION_HELP)
SetOpt = typer.Option([], "--set", help=SET_HELP)

# services: only flags actually given override the config file and SPF_* variables
ConfigOpt = typer.Option(None, "--config", help="Config file (TOML or JSON) with ServiceConfig fields.")
RunIdOpt = typer.Option(None, "--run-id", help="Run id: every key lives under spf/<run-id>/.")
ConnectOpt = typer.Option([], "--connect", help="Zenoh endpoint to connect to, e.g. tcp/10.0.0.5:7447 (repeatable).")
ListenOpt = typer.Option([], "--listen", help="Zenoh endpoint to listen on (repeatable).")
ModeOpt = typer.Option(None, "--mode", help="Zenoh mode: peer, client or router.")


def recipe_default(name: str) -> str:
    """The help's default of a recipe flag that defaults to the config: the recipe's own default, and who wins."""
    from services.settings import AgentRecipe

    return f"{AgentRecipe.model_fields[name].default}, unless --config or SPF_AGENT__{name.upper()} sets it"


SvcEnvOpt = typer.Option(None, "--env", help=ENV_HELP, show_default=recipe_default("env"))
SvcAlgoOpt = typer.Option(None, "--algo", help=ALGO_HELP, show_default=recipe_default("algo"))
SvcAuxOpt = typer.Option(None, "--aux", help=AUX_HELP, show_default=recipe_default("aux"))
SvcPresetOpt = typer.Option(None, "--preset", help=PRESET_HELP, show_default=recipe_default("preset"))
SvcSeedOpt = typer.Option(None, "--seed", help="Run seed.", show_default=recipe_default("seed"))
SvcDeviceOpt = typer.Option(None, "--device", help="Learner device: auto, cpu, cuda, cuda:N.",
                            show_default=recipe_default("device"))


def fail(message: str, code: int = ExitCode.BAD_CONFIG) -> typer.Exit:
    """Print ``spf: message`` on stderr and return the Exit to raise."""
    typer.echo(f"spf: {message}", err=True)
    return typer.Exit(int(code))


def require_inputs(*paths: str | Path | list | None) -> None:
    """Exit UNREADABLE_INPUT (6), naming it, if an input file or folder given does not exist: every command
    that reads files says so the same way (None: the input was not given)."""
    for path in paths:
        for p in path if isinstance(path, list) else [path]:
            if p is not None and not Path(p).exists():
                raise fail(f"{p} does not exist", code=ExitCode.UNREADABLE_INPUT)
