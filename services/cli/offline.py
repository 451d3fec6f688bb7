"""The offline commands of `spf`, over recordings and checkpoints.

    spf inspect RUN.mcap [MORE.mcap ...]                     channels, counts, time span, config (and totals)
    spf replay RUN.mcap --speed max --connect tcp/127.0.0.1:7447 --wait-subscriber
    spf learn-offline RUN.mcap --aux ofe --updates 5000 --out ofe.pt --eval-episodes 10
    spf eval RUN.mcap --version latest --episodes 10        (or: spf eval --checkpoint latest.pt)
    spf recover BROKEN.mcap -o FIXED.mcap
    spf reproduce RUN.mcap --checkpoint latest.pt            exit 0 only if the final weights are bit-identical
    spf plot curves a.mcap b.mcap c.mcap -o curves.png --label-by aux
    spf plot recovered --checkpoint latest.pt --dims 0 1 2 3 -o recovered.png
    spf plot dtft --checkpoint latest.pt -o dtft.png

The heavy imports (torch, matplotlib, zenoh) happen inside
the commands, so importing the CLI for any other service stays fast.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional

import typer

from services.exit_codes import ExitCode

from .options import AUX_HELP, SET_HELP, fail, require_inputs

# Options that take several values (`--dims 0 1 2 3`, `--topics a b`) collect the values that follow them;
# click only knows fixed arity, so the extra tokens are picked up from the context.
MULTI_VALUE = {"allow_extra_args": True}

plot_app = typer.Typer(no_args_is_help=True, help="Figures of recorded runs and SPF agents (PNG, matplotlib Agg).")


app = typer.Typer()  # the commands are registered on the main app by `register`
app.add_typer(plot_app, name="plot")


def extra_values(ctx: typer.Context, given: list, convert: Callable, option: str) -> list:
    """``given`` plus the values that followed a multi-value option on the command line."""
    values = list(given)
    for token in ctx.args:
        try:
            values.append(convert(token))
        except ValueError:
            raise fail(f"unexpected argument {token!r} (after {option}?)") from None
    if ctx.args and not given:
        raise fail(f"unexpected arguments {ctx.args}")
    return values


# ---- replay -------------------------------------------------------------------------------------------------
@app.command("inspect")
def inspect(paths: list[str] = typer.Argument(..., help="MCAP files written by the recorder "
                                                         "(several: one run's files).")) -> None:
    """Channels, message counts, time span and run config of a recording (and totals over several files)."""
    from services.recording.reader import format_inspection, inspect_mcap, inspection_totals

    require_inputs(paths)
    infos = []
    for path in paths:
        try:
            infos.append(inspect_mcap(path))
        except Exception as exc:  # a damaged or foreign file: say so, never a traceback
            hint = f"; try `spf recover {path}`" if is_mcap(path) else ""  # recover mends torn MCAP files only
            raise fail(f"inspect: {path} is not a readable recording ({type(exc).__name__}: {exc}){hint}",
                       code=ExitCode.UNREADABLE_INPUT) from exc
        typer.echo(f"== {path}")
        typer.echo(format_inspection(infos[-1]))
    if len(infos) > 1:
        typer.echo(inspection_totals(infos))


def is_mcap(path: str) -> bool:
    """The file starts with MCAP's magic: a torn recording, not another kind of file."""
    from services.recording.format import MCAP_MAGIC

    with open(path, "rb") as f:
        return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC


@app.command("replay", context_settings=MULTI_VALUE)
def replay(ctx: typer.Context,
           path: Path = typer.Argument(..., help="A recording written by the spf recorder."),
           speed: str = typer.Option("1.0", "--speed", help="Pace: 1.0 = as recorded, 2 = twice as fast, "
                                                            "max = as fast as possible."),
           topics: list[str] = typer.Option([], "--topics", help="Zenoh key expressions to replay "
                                            "(default: every wire channel); relative ones are under spf/<run>/, "
                                            "e.g. 'transitions/*'. Several may follow."),
           connect: list[str] = typer.Option([], "--connect", help="Zenoh endpoint to connect to (repeatable)."),
           listen: list[str] = typer.Option([], "--listen", help="Zenoh endpoint to listen on "
                                                                 "(peer default: tcp/127.0.0.1:0)."),
           mode: str = typer.Option("peer", "--mode", help="Zenoh mode: peer, client or router."),
           wait_subscriber: bool = typer.Option(False, "--wait-subscriber", help="Before a key's first message, "
                                                "wait for a subscriber to match it."),
           wait_timeout: float = typer.Option(5.0, "--wait-timeout",
                                              help="Seconds --wait-subscriber waits per key.")) -> None:
    """Re-publish a recording's wire messages on the Zenoh bus: same keys, identical bytes, log-time order."""
    require_inputs(path)
    from rich.console import Console

    from services.offline import replay as offline_replay
    from services.protocol import bus
    from services.recording.reader import open_recording

    topics = extra_values(ctx, topics, str, "--topics")
    try:
        pace = offline_replay.parse_speed(speed)
        recording = open_recording(path)
        selected = offline_replay.select_topics(recording, topics)
        # A replaying peer needs no listener reachable from elsewhere: keep Zenoh's any-interface default off.
        default_listen = ["tcp/127.0.0.1:0"] if mode == "peer" else []
        cfg = bus.BusConfig(mode=mode, connect=connect, listen=listen or default_listen)
    except ValueError as error:  # RecordingError, a bad pattern or speed, pydantic's ValidationError
        raise fail(str(error)) from None
    if not selected:
        raise fail(f"no wire channel of {path} matches {topics}; it has {recording.msgpack_topics}")
    console = Console(stderr=True)
    stats = replay_with_progress(recording, open_session_or_exit(cfg), pace, selected,
                                 wait_timeout if wait_subscriber else None, console)
    report_replay(console, stats, recording, path, speed, wait_timeout)
    if stats.interrupted:
        raise typer.Exit(ExitCode.INTERRUPTED)


def open_session_or_exit(cfg):
    """A Zenoh session, or exit BUS_UNREACHABLE naming why."""
    from services.protocol import bus

    try:
        return bus.open_session(cfg)
    except bus.BusError as error:
        raise fail(str(error), code=ExitCode.BUS_UNREACHABLE) from None


def replay_with_progress(recording, session, pace, selected: list[str], wait_subscriber_s: Optional[float], console):
    """Replay onto ``session`` (closed at the end) with a progress bar; the replay's statistics."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from services.offline import replay as offline_replay
    from services.signals import stop_then_interrupt

    total = sum(recording.channels[t].count for t in selected)
    stop, restore_signals = stop_then_interrupt()  # a clean stop after the current put; twice: at once
    try:
        with Progress(TextColumn("replay"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                      console=console, transient=False) as progress:
            task = progress.add_task("replay", total=total)
            return offline_replay.replay(recording, session, speed=pace, topics=selected,
                                         wait_subscriber_s=wait_subscriber_s,
                                         on_sent=lambda n: progress.advance(task, n), stop=stop)
    finally:
        restore_signals()
        session.close()


def report_replay(console, stats, recording, path: Path, speed: str, wait_timeout: float) -> None:
    """What was replayed, the keys no subscriber matched, and whether the recording was torn."""
    state = "interrupted after" if stats.interrupted else "replayed"
    console.print(f"{state} {stats.sent} messages on {len(stats.per_topic)} keys in {stats.seconds:.2f} s "
                  f"(run {recording.run}, speed {speed})", soft_wrap=True)
    for topic in stats.unmatched:
        console.print(f"[yellow]no subscriber matched {topic} within {wait_timeout:.1f} s")
    if not recording.complete:
        console.print(f"[yellow]{path} ends early (its writer stopped before closing it): replayed its "
                      f"{stats.sent} messages up to the last complete chunk; `spf recover` rewrites it as a "
                      f"valid file", soft_wrap=True)


@app.command("learn-offline")
def learn_offline(path: Path = typer.Argument(..., help="A recording with transitions."),
                  algo: Optional[str] = typer.Option(None, "--algo", help="sac (default: the recorded one)."),
                  aux: Optional[str] = typer.Option(None, "--aux", help=AUX_HELP + " Default: the recorded one."),
                  preset: Optional[str] = typer.Option(None, "--preset",
                                                       help="Merge this preset's sizes onto the recorded config."),
                  set_: list[str] = typer.Option([], "--set", help=SET_HELP),
                  updates: int = typer.Option(1000, "--updates", min=0,
                                              help="Updates to run (SAC: aux + SAC update each)."),
                  aux_only: bool = typer.Option(False, "--aux-only",
                                                help="Only train the representation (aux updates)."),
                  pretrain_updates: int = typer.Option(0, "--pretrain-updates", min=0,
                                                       help="Aux-only updates before the main ones."),
                  log_every: Optional[int] = typer.Option(None, "--log-every", min=1,
                                                          help="Print losses every this many updates "
                                                               "(default: 10 lines)."),
                  device: Optional[str] = typer.Option(None, "--device",
                                                       help="torch device (default: the recorded train.device)."),
                  out: Optional[Path] = typer.Option(None, "--out", "-o",
                                                     help="Checkpoint path (default: next to the recording)."),
                  eval_episodes: int = typer.Option(0, "--eval-episodes", min=0,
                                                    help="Evaluate the result on this many episodes."),
                  seed: Optional[int] = typer.Option(None, "--seed",
                                                     help="Evaluation env seed (default: the learner's).")) -> None:
    """Train a fresh agent in-process on a recording's transitions (no env stepping), save a checkpoint."""
    require_inputs(path)
    from rich.console import Console

    from services.offline import evaluate, learn
    from services.recording.reader import open_recording

    console = Console()
    sets = list(set_) + ([f"train.device={device}"] if device else [])
    try:
        recording = open_recording(path)
        cfg = learn.offline_config(recording, algo=algo, aux=aux, preset=preset, sets=sets)
    except ValueError as error:
        raise fail(str(error)) from None
    out = out or path.with_name(f"{recording.run}-offline-{cfg.algo}-{cfg.aux.kind}.pt")
    what = "aux" if aux_only else f"{cfg.algo} + aux"
    console.print(f"[bold]spf learn-offline[/] {path.name}: {cfg.train.env_id} {cfg.algo}-{cfg.aux.kind} "
                  f"preset={cfg.preset}, {updates} {what} updates", soft_wrap=True)

    def show(i: int, metrics: dict[str, float]) -> None:
        shown = {k: v for k, v in sorted(metrics.items()) if "loss" in k or k == "alpha"}
        losses = "  ".join(f"{k}={v:.4g}" for k, v in shown.items())
        console.print(f"update {i:>7}/{updates}  " + losses, soft_wrap=True)

    try:
        result = learn.learn_offline(recording, cfg, updates, aux_only=aux_only, pretrain_updates=pretrain_updates,
                                       log_every=log_every or max(updates // 10, 1), on_log=show)
    except (ValueError, FloatingPointError) as error:
        raise fail(str(error), code=ExitCode.FAILED) from None
    saved = learn.save_offline_checkpoint(result, out, recording)
    console.print(f"{len(result.buffer)} transitions, {updates} updates in {result.seconds:.1f} s "
                  f"({updates / max(result.seconds, 1e-9):.1f}/s); checkpoint {saved}", soft_wrap=True)
    if eval_episodes:
        typer.echo(_format_eval(evaluate.evaluate_checkpoint(saved, eval_episodes, seed)))


# ---- eval ---------------------------------------------------------------------------------------------------
@app.command("eval")
def eval_policy(path: Optional[Path] = typer.Argument(None, help="A recording holding Weights messages."),
                version: Optional[str] = typer.Option(None, "--version", help="Weights version to evaluate, "
                                                      "or 'latest' (default with a recording)."),
                checkpoint: Optional[Path] = typer.Option(None, "--checkpoint",
                                                          help="Evaluate this checkpoint instead of a recording."),
                episodes: int = typer.Option(10, "--episodes", min=1, help="Episodes to run."),
                seed: Optional[int] = typer.Option(None, "--seed", help="First env seed (default: the learner's "
                                                   "evaluation seed, run seed + EVAL_SEED_OFFSET).")) -> None:
    """Evaluate a recorded policy version or a checkpoint with the deterministic policy."""
    require_inputs(path, checkpoint)
    from services.offline import evaluate
    from services.recording.reader import open_recording

    require_policy_source(path, checkpoint, version)
    try:
        if checkpoint is not None:
            summary = evaluate.evaluate_checkpoint(checkpoint, episodes, seed)
        else:
            summary = evaluate.evaluate_recorded(open_recording(path), version or "latest", episodes, seed)
    except ValueError as error:  # RecordingError, WeightsMismatch, a refused checkpoint
        raise fail(str(error), code=ExitCode.FAILED) from None
    typer.echo(_format_eval(summary))


def require_policy_source(path: Optional[Path], checkpoint: Optional[Path], version: Optional[str]) -> None:
    """A policy comes from exactly one of a recording (with an optional version) and a checkpoint."""
    if (path is None) == (checkpoint is None):
        raise fail("give either a recording (RUN.mcap [--version V]) or --checkpoint PATH")
    if version is not None and version != "latest" and not version.isdigit():
        raise fail(f"--version {version!r} must be a non-negative integer or 'latest'")


def _format_eval(summary) -> str:
    mean_length = sum(summary.lengths) / len(summary.lengths)
    return (f"{summary.source}\n"
            f"return over {len(summary.returns)} episodes: mean {summary.mean:.2f}  std {summary.std:.2f}  "
            f"min {summary.min:.2f}  max {summary.max:.2f}  (mean length {mean_length:.0f})")


# ---- recover ------------------------------------------------------------------------------------------------
@app.command("recover")
def recover(broken: Path = typer.Argument(..., help="An MCAP file whose writer was killed."),
            out: Optional[Path] = typer.Option(None, "--out", "-o",
                                               help="Output file (default: BROKEN.recovered.mcap).")) -> None:
    """Rewrite a torn recording into a valid MCAP file with every complete chunk."""
    require_inputs(broken)
    from rich.console import Console
    from rich.table import Table

    from services.recording.reader import RecordingError
    from services.recording.recover import recover as recover_file

    try:
        report = recover_file(broken, out)
    except (OSError, RecordingError) as error:
        raise fail(str(error), code=ExitCode.FAILED) from None
    table = Table(title=f"recovered {report.messages} messages into {report.output}")
    table.add_column("channel")
    table.add_column("messages", justify="right")
    for topic, count in sorted(report.per_topic.items()):
        table.add_row(topic, str(count))
    console = Console()
    console.print(table)
    state = "the input was complete" if report.input_complete else f"torn tail: {report.stop_reason or 'end of data'}"
    console.print(f"{report.chunks} complete chunks, {report.good_bytes} of {report.file_bytes} bytes kept, "
                  f"{report.bytes_lost} bytes lost at the tail ({state})", soft_wrap=True)


# ---- plots --------------------------------------------------------------------------------------------------
@plot_app.command("curves")
def plot_curves(paths: list[Path] = typer.Argument(..., help="Recordings; runs of the same variant are averaged "
                                                             "as seeds."),
                out: Path = typer.Option(Path("curves.png"), "--out", "-o", help="PNG to write."),
                label_by: str = typer.Option("variant", "--label-by", help="variant (algo-aux), algo, aux, run, env, "
                                             "or a dotted config field such as encoder.block."),
                metric: Optional[str] = typer.Option(None, "--metric", help="Plot this learner metric instead of the "
                                                     "evaluation return, e.g. future_cos_edge, future_mag_ratio, "
                                                     "aux_loss.")) -> None:
    """Learning curves: evaluation return vs global env steps, mean over seeds with a min-max band."""
    require_inputs(paths)
    from services.offline import plots

    try:
        fig = plots.plot_curves(paths, out, label_by, metric)
    except ValueError as error:
        raise fail(str(error), code=ExitCode.FAILED) from None
    labels = [text.get_text() for ax in fig.axes if ax.get_legend() for text in ax.get_legend().get_texts()]
    typer.echo(f"wrote {out}: {', '.join(labels)}")


@plot_app.command("recovered", context_settings=MULTI_VALUE)
def plot_recovered(ctx: typer.Context,
                   checkpoint: Path = typer.Option(..., "--checkpoint", help="An SPF agent's checkpoint."),
                   episode_steps: int = typer.Option(300, "--episode-steps", min=2,
                                                     help="Longest episode to roll out."),
                   dims: list[int] = typer.Option([], "--dims",
                                                  help="State dimensions to draw (default: the first 4)."),
                   seed: Optional[int] = typer.Option(None, "--seed",
                                                      help="Env seed (default: the learner's evaluation seed)."),
                   out: Path = typer.Option(Path("recovered.png"), "--out", "-o", help="PNG to write.")) -> None:
    """True states vs states recovered from the SPF prediction k = 1..5 steps earlier (inverse DTFT)."""
    require_inputs(checkpoint)
    from services.offline import plots

    dims = extra_values(ctx, dims, int, "--dims")
    try:
        plots.plot_recovered(checkpoint, out, episode_steps, dims, seed)
    except ValueError as error:
        raise fail(str(error), code=ExitCode.FAILED) from None
    typer.echo(f"wrote {out}")


@plot_app.command("dtft", context_settings=MULTI_VALUE)
def plot_dtft(ctx: typer.Context,
              checkpoint: Path = typer.Option(..., "--checkpoint", help="An SPF agent's checkpoint."),
              episode_steps: int = typer.Option(1000, "--episode-steps", min=2, help="Longest episode to roll out."),
              window: int = typer.Option(200, "--window", min=1,
                                         help="Compare the DTFT of the episode's last this many states."),
              dims: list[int] = typer.Option([], "--dims", help="State dimensions to draw (default: the first 4)."),
              seed: Optional[int] = typer.Option(None, "--seed",
                                                 help="Env seed (default: the learner's evaluation seed)."),
              out: Path = typer.Option(Path("dtft.png"), "--out", "-o", help="PNG to write.")) -> None:
    """True discounted DTFT of an episode's last states vs the SPF prediction at that step (magnitudes)."""
    require_inputs(checkpoint)
    from services.offline import plots

    dims = extra_values(ctx, dims, int, "--dims")
    try:
        plots.plot_dtft(checkpoint, out, episode_steps, window, dims, seed)
    except ValueError as error:
        raise fail(str(error), code=ExitCode.FAILED) from None
    typer.echo(f"wrote {out}")


@app.command("reproduce")
def reproduce(path: str = typer.Argument(..., help="An MCAP file of a whole run "
                                                   "(recorder started before the learner)."),
              checkpoint: Optional[str] = typer.Option(None, "--checkpoint",
                                                       help="Also compare with this checkpoint's agent."),
              out: Optional[str] = typer.Option(None, "--out", "-o",
                                                help="Save the reproduced agent as a checkpoint (file).")) -> None:
    """Re-run the recorded learner offline from its trace; exit 0 only if the final weights are identical."""
    require_inputs(path, checkpoint)
    from spf_core.checkpoint import save_checkpoint

    from services.offline.reproduce import ReproduceError, checkpoint_hash
    from services.offline.reproduce import reproduce as run_reproduction

    try:
        result = run_reproduction(path)
    except ReproduceError as exc:
        raise fail(f"reproduce: {exc}", code=ExitCode.UNREADABLE_INPUT) from exc
    typer.echo(f"run {result.run}: replayed {result.ops} ops; {int(result.trainer.agent.env_steps)} env steps, "
               f"{int(result.trainer.agent.rl_updates)} RL updates")
    typer.echo(f"reproduced final state sha256 {result.final_hash}")
    typer.echo(f"recorded   final state sha256 {result.recorded_hash or '(none: the run did not finish)'}")
    same = result.identical
    if checkpoint:
        refuse_other_attempts_checkpoint(checkpoint, path, int(result.trainer.agent.env_steps), same)
        ckpt_hash = checkpoint_hash(checkpoint, result.trainer)
        typer.echo(f"checkpoint final state sha256 {ckpt_hash}")
        same = same and ckpt_hash == result.final_hash
    if out:
        save_checkpoint(out, result.trainer.agent, result.trainer.buffer)
    typer.echo("identical" if same else "DIFFERENT")
    raise typer.Exit(ExitCode.OK if same else ExitCode.FAILED)


def refuse_other_attempts_checkpoint(checkpoint: str, recording: str, recording_steps: int, identical: bool) -> None:
    """A checkpoint of another point of the run (a later attempt's, resumed from this recording's, overwrote
    ``latest.pt``) cannot match this recording's end: say so, with the recording's own verdict, and exit 6."""
    from spf_core.checkpoint import load_checkpoint

    try:
        steps = load_checkpoint(checkpoint).get("extra", {}).get("env_steps")
    except ValueError as exc:
        raise fail(str(exc), code=ExitCode.UNREADABLE_INPUT) from None
    if steps is None or int(steps) == recording_steps:
        return  # (a checkpoint without positions, e.g. spf learn-offline's, is compared as it is)
    when = "later" if int(steps) > recording_steps else "earlier"
    typer.echo(f"the recording alone: {'identical' if identical else 'DIFFERENT'}")
    raise fail(f"reproduce: --checkpoint {checkpoint} holds the run at {int(steps):,} env steps, {when} than where "
               f"{recording} ends ({recording_steps:,}): it is another attempt's checkpoint (a resumed attempt "
               f"overwrites latest.pt), not this recording's end; reproduce without --checkpoint checks the recording "
               f"alone", code=ExitCode.UNREADABLE_INPUT)
