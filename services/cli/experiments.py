"""The experiment commands of the `spf` CLI: sweep, export, video, and the live TensorBoard writer.

    spf sweep --env Hopper-v5 --algo sac --aux raw,ofe,spf --seeds 0-2 --steps 200000 --parallel 2 --out runs/hopper
    spf sweep plan --env Hopper-v5 --aux raw,ofe,spf --seeds 0-2 --runs runs/hopper -o commands.txt   (a batch system's)
    spf sweep report runs/hopper [more folders] [-o docs/results]
    spf export tensorboard RUN.mcap... -o tb/              spf export csv RUN.mcap... -o csv/
    spf video --checkpoint latest.pt -o hopper.mp4          spf video RUN.mcap --version latest -o hopper.mp4
    spf tensorboard-writer --config service.json -o DIR          (what `spf up --tensorboard DIR` starts)

`register(app)` adds them to the main app; heavy imports happen inside the commands.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Optional

import typer

from services.exit_codes import ExitCode

from .options import ENV_HELP, fail, require_inputs

sweep_app = typer.Typer(help="Variants x seeds through `spf up`, resumable, with a live table; `plan` for a batch "
                        "system (one spf up line per run), `report` for the results.")
export_app = typer.Typer(no_args_is_help=True, help="Recordings to TensorBoard event files or CSV tables.")


def register(app: typer.Typer) -> None:
    """Add the experiment commands to the main `spf` app."""
    app.add_typer(sweep_app, name="sweep")
    app.add_typer(export_app, name="export")
    app.command("video")(video)
    app.command("tensorboard-writer", hidden=True)(tensorboard_writer)


# ---- sweep -------------------------------------------------------------------------------------------------------
# What a sweep runs: the flags `spf sweep` and `spf sweep plan` share.
SweepEnvOpt = typer.Option("HalfCheetah-v5", "--env", help=ENV_HELP)
SweepAlgoOpt = typer.Option("sac", "--algo", help="Comma-separated: sac, ppo.")
SweepAuxOpt = typer.Option("raw,ofe,spf", "--aux", help="Comma-separated: raw, ofe, spf, sta1, stan, rew1, rewft; "
                                                      "aux+ablation for a variant of its own, e.g. spf+mse.")
SweepSeedsOpt = typer.Option("0", "--seeds", help="Seeds: 0-2, or 0,3,5-6.")
SweepStepsOpt = typer.Option(None, "--steps", min=1, help="Env steps per run (default: the preset's).")
SweepPresetOpt = typer.Option("small", "--preset", help="paper, cpu or small.")
SweepActorsOpt = typer.Option(2, "--actors", min=1, help="Actor processes per run.")
SweepNameOpt = typer.Option(None, "--name", help="The sweep's name: its folder is "
                            "$XDG_DATA_HOME/spf/sweeps/<name> (default <env>-<algo>).")
SweepSetOpt = typer.Option([], "--set", help="Override for every run: section.field=value (repeatable).")
SweepAblationOpt = typer.Option([], "--ablation", help="Ablation for every run (repeatable).")
SweepGridOpt = typer.Option([], "--grid", help="A hyperparameter grid: section.field=a,b,c makes each value "
                                               "a variant of its own (repeatable: every combination), "
                                               "named so in run ids and the report, e.g. sac.utd=0.25,0.5.")
SweepTensorboardOpt = typer.Option(None, "--tensorboard", help="Also write every run's TensorBoard event files to "
                                   "DIR/<run-id>/, live (as spf up --tensorboard DIR).")
SweepCheckpointOpt = typer.Option(None, "--checkpoint-every", min=1, help="Learner checkpoints every this many updates "
                                  "(default 5000): how much an interrupted run can lose.")


def sweep_spec(env: str, algo: str, aux: str, seeds: str, steps: Optional[int], preset: str, actors: int,
               set_: list[str], ablation: list[str], grid: list[str], tensorboard: Optional[str],
               checkpoint_every: Optional[int], parallel: int = 1, nice: int = 0):
    """The SweepSpec of the shared flags; a malformed one exits 2 naming it."""
    from services.experiments.sweep_plan import SweepSpec, parse_grid, parse_list, parse_seeds

    try:
        return SweepSpec(env, parse_list(algo, "algo"), parse_list(aux, "aux"), parse_seeds(seeds), steps, preset,
                         actors, parallel, list(set_), list(ablation), tensorboard, checkpoint_every, nice,
                         parse_grid(grid))
    except ValueError as error:
        raise fail(str(error)) from None


@sweep_app.callback(invoke_without_command=True)
def sweep(ctx: typer.Context, env: str = SweepEnvOpt, algo: str = SweepAlgoOpt, aux: str = SweepAuxOpt,
          seeds: str = SweepSeedsOpt, steps: Optional[int] = SweepStepsOpt, preset: str = SweepPresetOpt,
          actors: int = SweepActorsOpt,
          parallel: int = typer.Option(1, "--parallel", min=1, help="Runs at once."),
          name: Optional[str] = SweepNameOpt,
          out: Optional[Path] = typer.Option(None, "--out", "-o",
                                             help="Folder of the sweep instead (<out>/<run>/ per run)."),
          nice: int = typer.Option(0, "--nice", min=0, max=19, help="Run every child process at this niceness."),
          allow_code_change: bool = typer.Option(False, "--allow-code-change",
                                                 help="Resume runs begun with other code "
                                                      "(the report marks them mixed)."),
          progress_every: float = typer.Option(30.0, "--progress-every", min=0.5,
                                               help="Without a terminal: a progress line per running run "
                                                    "this often (s)."),
          set_: list[str] = SweepSetOpt, ablation: list[str] = SweepAblationOpt, grid: list[str] = SweepGridOpt,
          tensorboard: Optional[Path] = SweepTensorboardOpt,
          checkpoint_every: Optional[int] = SweepCheckpointOpt) -> None:
    """Run every (algo, aux, seed) of one task through the distributed system, then write the report."""
    if ctx.invoked_subcommand is not None:
        return
    from rich.console import Console

    from services.experiments.sweep import Sweep
    from services.experiments.sweep_plan import default_name, plan, sweep_folder

    spec = sweep_spec(env, algo, aux, seeds, steps, preset, actors, set_, ablation, grid,
                      str(tensorboard.resolve()) if tensorboard else None, checkpoint_every, parallel, nice)
    try:
        name = name or (out.name if out else default_name(spec))
        out = out or sweep_folder(name)
    except ValueError as error:
        raise fail(str(error)) from None
    console = Console(width=None if sys.stdout.isatty() else 120)  # a log file gets whole rows
    console.print(f"[bold]spf sweep {name}[/]: {len(plan(spec))} runs ({len(plan(spec)) // len(spec.seeds)} variants x "
                  f"{len(spec.seeds)} seeds) of {env}, {parallel} at once, in {out}\n"
                  f"  resume: the same command; progress: spf sweep status {out}", soft_wrap=True)
    try:
        code = Sweep(spec, out, console, allow_code_change, progress_every).run()
    except ValueError as error:  # a bad recipe or other code: nothing was started
        raise fail(f"{error}; nothing was started") from None
    if code == 130:
        console.print("\ninterrupted; run the same command again to resume")
        raise typer.Exit(code)
    console.print()
    _report(out, None)
    raise typer.Exit(code)


@sweep_app.command("plan")
def sweep_plan(env: str = SweepEnvOpt, algo: str = SweepAlgoOpt, aux: str = SweepAuxOpt, seeds: str = SweepSeedsOpt,
               steps: Optional[int] = SweepStepsOpt, preset: str = SweepPresetOpt, actors: int = SweepActorsOpt,
               name: Optional[str] = typer.Option(None, "--name", help="The sweep's name, for the default --runs "
                                                  "folder (default <env>-<algo>)."),
               set_: list[str] = SweepSetOpt, ablation: list[str] = SweepAblationOpt,
               grid: list[str] = SweepGridOpt, tensorboard: Optional[str] = SweepTensorboardOpt,
               checkpoint_every: Optional[int] = SweepCheckpointOpt,
               runs: Optional[str] = typer.Option(None, "--runs", show_default="runs/<name>",
                                                  help="Folder each line's spf up puts its run in (<runs>/<run>/), on "
                                                       "the machine that runs the line."),
               out: Optional[Path] = typer.Option(None, "--out", "-o", help="File for the command lines (default: "
                                                  "standard output).")) -> None:
    """One `spf up` line per run of the sweep's plan (run id, recipe, seed, folder), for a SLURM job array or any
    batch system: line i is run i; `spf sweep report` over the runs' folders then reads them all."""
    from services.experiments.sweep_plan import default_name, plan, up_line, validate

    spec = sweep_spec(env, algo, aux, seeds, steps, preset, actors, set_, ablation, grid, tensorboard, checkpoint_every)
    try:
        validate(spec)  # every recipe resolves and the task exists, here, before a job is queued
        lines = [up_line(spec, run, runs or f"runs/{name or default_name(spec)}") for run in plan(spec)]
    except ValueError as error:
        raise fail(str(error)) from None
    if out is None:
        typer.echo("\n".join(lines))
        return
    out.write_text("\n".join(lines) + "\n")
    typer.echo(f"wrote {len(lines)} spf up lines to {out}; e.g. sbatch --array=1-{len(lines)} with "
               f"sed -n \"${{SLURM_ARRAY_TASK_ID}}p\" {out} | bash (docs/experiments.md)", err=True)


@sweep_app.command("status")
def sweep_status(sweep: str = typer.Argument(..., help="A sweep's name or folder.")) -> None:
    """Per run: env steps of the budget, updates/s, ETA, last eval, and done / running / resumable / new."""
    from rich.console import Console
    from rich.table import Table

    from services.experiments import sweep_status as status
    from services.experiments.sweep_plan import sweep_folder
    from services.launcher import format_duration

    folder = Path(sweep)
    if not folder.is_dir():
        if os.sep in sweep:  # a folder, not a name
            require_inputs(folder)
        try:
            folder = sweep_folder(sweep)
        except ValueError as error:
            raise fail(str(error)) from None
    try:
        rows = status.sweep_status(folder)
    except ValueError as error:
        raise fail(str(error), code=ExitCode.UNREADABLE_INPUT) from None
    done = sum(r.state == "done" for r in rows)
    table = Table(title=f"spf sweep {folder}: {done}/{len(rows)} done")
    for column in ("run", "state", "env steps", "updates/s", "ETA", "last eval", "code"):
        table.add_column(column, no_wrap=True)
    for r in rows:
        stalled = f" (STALLED {r.stalled_s:.0f} s)" if r.stalled_s else ""
        done_pct = 100 * r.env_steps / max(r.total, 1)
        table.add_row(r.run, r.state + stalled, f"{r.env_steps:,}/{r.total:,} ({done_pct:.0f}%)",
                      "-" if r.updates_per_s is None else f"{r.updates_per_s:.1f}", format_duration(r.eta_s),
                      "-" if r.eval_return is None else f"{r.eval_return:.1f} @ {r.eval_steps:,}",
                      ", ".join(r.codes) or "-")
    Console(width=None if sys.stdout.isatty() else 160).print(table)


@sweep_app.command("report")
def sweep_report(folders: list[Path] = typer.Argument(..., help="Sweeps' --out folders, folders of recordings, or "
                                                                  "folders of earlier reports (runs.csv + curves/)."),
                 dest: Optional[Path] = typer.Option(None, "--out", "-o",
                                                     help="Where to write (default: the first folder).")) -> None:
    """results.md + results.csv (per variant), runs.csv, curves/<run>.csv and curves.png, from the recordings
    (and, for runs whose recordings are gone, from what an earlier report wrote of them)."""
    require_inputs(folders)
    _report(folders, dest)


def _report(folders: Path | list[Path], dest: Optional[Path]) -> None:
    from services.experiments.sweep_report import write_report

    try:
        report = write_report(folders, dest)
    except ValueError as error:
        raise fail(str(error), code=ExitCode.FAILED) from None
    typer.echo(report.markdown.read_text())
    typer.echo(f"wrote {report.markdown}, {report.variants_csv}, {report.runs_csv}, {len(report.curves)} curve CSVs"
               + (f", {report.figure}" if report.figure else ""))


# ---- export ------------------------------------------------------------------------------------------------------
@export_app.command("tensorboard")
def export_tensorboard(paths: list[Path] = typer.Argument(..., help="Recordings (files of one run are merged)."),
                       logdir: Path = typer.Option(..., "--out", "-o", help="Folder (TensorBoard's log dir): "
                                                                           "<out>/<run>/ per run.")) -> None:
    """Every metrics, episode and eval stream as TensorBoard scalars (<service>/<name>, step = global env steps)."""
    require_inputs(paths)
    from services.experiments import export

    try:
        counts = export.export_tensorboard(paths, logdir)
    except (ValueError, RuntimeError) as error:
        raise fail(str(error), code=ExitCode.FAILED) from None
    for run, n in counts.items():
        typer.echo(f"{run}: {n} scalars -> {logdir / run}")
    typer.echo(f"view with: tensorboard --logdir {logdir}")


@export_app.command("csv")
def export_csv(paths: list[Path] = typer.Argument(..., help="Recordings (files of one run are merged)."),
               out: Path = typer.Option(..., "--out", "-o", help="Folder: <out>/<run>/<group>.csv per run.")) -> None:
    """Every metrics, episode and eval stream as CSV: one file per service, columns wall_s, global_env_steps, values."""
    require_inputs(paths)
    from services.experiments import export

    try:
        written = export.export_csv(paths, out)
    except ValueError as error:
        raise fail(str(error), code=ExitCode.FAILED) from None
    for run, files in written.items():
        typer.echo(f"{run}: {', '.join(str(p) for p in files)}")


# ---- video -------------------------------------------------------------------------------------------------------
def video(path: Optional[Path] = typer.Argument(None, help="A recording holding Weights messages."),
          version: Optional[str] = typer.Option(None, "--version",
                                                help="Weights version, or 'latest' (default with a recording)."),
          checkpoint: Optional[Path] = typer.Option(None, "--checkpoint",
                                                    help="Render this checkpoint's policy instead."),
          out: Path = typer.Option(Path("policy.mp4"), "--out", "-o", help="MP4 to write."),
          episodes: int = typer.Option(3, "--episodes", min=1, help="Episodes to render."),
          max_steps: int = typer.Option(1000, "--max-steps", min=1, help="Longest episode to render."),
          seed: Optional[int] = typer.Option(None, "--seed",
                                             help="First env seed (default: the learner's evaluation seed)."),
          fps: int = typer.Option(30, "--fps", min=1, help="Frames per second."),
          width: int = typer.Option(480, "--width", min=16, help="Frame width (pixels)."),
          height: int = typer.Option(320, "--height", min=16, help="Frame height (pixels)."),
          still: Optional[Path] = typer.Option(None, "--still",
                                               help="Also save the first episode's last frame as PNG.")) -> None:
    """Render deterministic episodes of a policy headless (MuJoCo offscreen) to an MP4 with the return drawn on it."""
    require_inputs(path, checkpoint)
    from services.experiments.video import use_offscreen_gl

    use_offscreen_gl()  # before anything imports mujoco
    from spf_core.analysis import EVAL_SEED_OFFSET, agent_from_checkpoint, deterministic
    from .offline import require_policy_source
    from services.offline.evaluate import policy_from_recording
    from services.recording.reader import open_recording

    from services.experiments.video import VideoError, render_video

    require_policy_source(path, checkpoint, version)
    try:
        if checkpoint is not None:
            agent, _ = agent_from_checkpoint(checkpoint)
            policy, cfg, what = agent.policy, agent.cfg, f"{checkpoint.name}"
        else:
            policy, cfg, msg = policy_from_recording(open_recording(path), version or "latest")
            what = f"v{msg.version}"
        seed = cfg.train.seed + EVAL_SEED_OFFSET if seed is None else seed
        title = f"{cfg.train.env_id} {cfg.algo}-{cfg.aux.kind} {what}"
        result = render_video(deterministic(policy), cfg.train.env_id, out, episodes=episodes, seed=seed,
                              max_steps=max_steps, fps=fps, width=width, height=height, title=title, still=still)
    except (ValueError, VideoError) as error:
        raise fail(str(error), code=ExitCode.FAILED) from None
    typer.echo(f"wrote {result.path}: {result.frames} frames, {episodes} episodes (MUJOCO_GL={result.gl}), returns "
               + ", ".join(f"{r:.1f}" for r in result.returns))


# ---- the live TensorBoard writer (a service of `spf up --tensorboard`) --------------------------------------------
def tensorboard_writer(config: Optional[str] = typer.Option(None, "--config",
                                                            help="Service config file (as spf up writes)."),
                       run_id: Optional[str] = typer.Option(None, "--run-id", help="Run id."),
                       connect: list[str] = typer.Option([], "--connect",
                                                         help="Zenoh endpoint to connect to (repeatable)."),
                       logdir: Path = typer.Option(..., "--out", "-o", help="Folder: event files go here.")) -> None:
    """Write a live run's metrics, episodes and evaluations as TensorBoard scalars until the run stops."""
    import logging

    from services.protocol.bus import BusError
    from services.settings import ConfigError, load_settings

    from services.experiments.live import run_tensorboard_writer

    flags: dict = {}
    if run_id is not None:
        flags["run_id"] = run_id
    if connect:
        flags["bus"] = {"connect": connect, "mode": "client"}
    try:
        cfg = load_settings(config, flags)
    except ConfigError as error:
        raise fail(str(error)) from None
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        code = run_tensorboard_writer(cfg, str(logdir))
    except BusError as error:
        raise fail(str(error), code=ExitCode.BUS_UNREACHABLE) from None
    raise typer.Exit(code)
