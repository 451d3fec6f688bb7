"""`spf simulate`: the whole system under deterministic simulation (services/sim), seed by seed."""
from __future__ import annotations

import typer

from services.exit_codes import ExitCode

app = typer.Typer()  # the command is registered on the main app by `register`


@app.command("simulate")
def simulate(seeds: int = typer.Option(100, "--seeds", help="How many seeds to simulate."),
             first: int = typer.Option(0, "--from", help="The first seed."),
             no_attacks: bool = typer.Option(False, "--no-attacks", help="Seeds draw no attacking identity."),
             no_reproduce: bool = typer.Option(False, "--no-reproduce",
                                               help="Skip re-running each run's traffic to its final weights."),
             log: bool = typer.Option(False, "--log", help="Print the event log of each failing seed.")) -> None:
    """Simulate SEEDS runs of the real learner and actors on a seeded network; exit 1 naming each failing seed."""
    from services.sim.runner import describe, run_seeds

    report = run_seeds(range(first, first + seeds), attacks=not no_attacks, reproduce=not no_reproduce)
    for result in report.failures:
        typer.echo(describe(result))
        if log:
            typer.echo("\n".join(result.log[-200:]))
    typer.echo(f"{report.seeds} seeds, {len(report.failures)} failing; {report.virtual_s / 3600:.2f} simulated hours "
               f"in {report.cpu_s:.1f} CPU s ({report.simulated_hours_per_cpu_s:.3f} h per CPU s)")
    raise typer.Exit(ExitCode.FAILED if report.failures else ExitCode.OK)


def register(main: typer.Typer) -> None:
    main.registered_commands += app.registered_commands
