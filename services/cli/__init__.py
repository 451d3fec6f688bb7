"""The `spf` command line (typer): `services` holds the service commands, `offline` the offline ones."""
from __future__ import annotations

import typer

from services.experiments.cli import register as register_experiment_commands

from . import offline, services

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="SPF: distributed RL with Fourier state-sequence representations.")


@app.callback()
def spf() -> None:
    """SPF: distributed RL with Fourier state-sequence representations."""


for _module in (services, offline):
    app.registered_commands.extend(_module.app.registered_commands)
    app.registered_groups.extend(_module.app.registered_groups)
register_experiment_commands(app)  # sweep, export, video, tensorboard-writer (services/experiments/)


def main() -> None:
    app()
