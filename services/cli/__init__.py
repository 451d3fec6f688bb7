"""The `spf` command line (typer): `services` holds the service commands, `offline` the offline ones."""
from __future__ import annotations

import gc
import os

# Before torch loads OpenMP (it reads this once): idle OpenMP threads sleep instead of spinning (as
# spf_core/__init__.py does for any process that imports it before torch). The
# learner's torch threads share the machine with actors, router and recorder; spinning threads that
# wait for a descheduled peer made a 2-thread Pendulum learner 30x slower (3.8 against 122 updates/s,
# one other busy process on 2 cores); passive, the same learner runs at 100-136 updates/s.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import typer  # noqa: E402

from . import offline, services, up  # noqa: E402
from .simulate import register as register_simulate  # noqa: E402
from .experiments import register as register_experiment_commands  # noqa: E402

_value_placeholder = typer.core.TyperOption.display_type_rich


def _no_placeholder_for_switches(self, ctx):
    """typer labels every switch ``<bool>`` in --help, as if it took a value; a switch takes none."""
    return None if self.is_flag else _value_placeholder(self, ctx)


typer.core.TyperOption.display_type_rich = _no_placeholder_for_switches

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="SPF: distributed RL with Fourier state-sequence representations.")


def _print_version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        typer.echo(f"spf {version('spf')}")
        raise typer.Exit()


@app.callback()
def spf(show_version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                          help="Print spf's version and exit.")) -> None:
    """SPF: distributed RL with Fourier state-sequence representations."""


for _module in (services, up, offline):
    app.registered_commands.extend(_module.app.registered_commands)
    app.registered_groups.extend(_module.app.registered_groups)
register_experiment_commands(app)  # sweep, export, video, tensorboard-writer (services/experiments/)
register_simulate(app)  # simulate (services/sim/)


def main() -> None:
    try:
        app()
    finally:
        # The interpreter's exit collects every tracked object, and torch brings ~165k of them: about a
        # second of each process's exit on 2 busy cores (0.3 s frozen), paid by every service at every stop.
        # Frozen, they are left to the OS like the rest of the process's memory; atexit handlers still run.
        gc.freeze()
