"""`spf up`: the whole topology on this machine (router, recorder, learner, N actors), and what it checks
before anything starts: a run id already used in the folder, a busy `--listen` port.

    spf up --env HalfCheetah-v5 --algo sac --aux spf --actors 2 --steps 20000 [--run-id X [--resume]]
"""
from __future__ import annotations

import shlex
import socket
import sys
import time
from pathlib import Path
from typing import Optional

import typer

from services.exit_codes import ExitCode

from .options import (AblationOpt, ConfigOpt, RunIdOpt, SetOpt, StepsOpt, SvcAlgoOpt, SvcAuxOpt, SvcDeviceOpt,
                      SvcEnvOpt, SvcPresetOpt, SvcSeedOpt, fail)
from .services import service_flags, settings_or_exit

app = typer.Typer()  # registered on the main app with the service commands


@app.command()
def up(config: Optional[str] = ConfigOpt, run_id: Optional[str] = RunIdOpt, env: Optional[str] = SvcEnvOpt,
       algo: Optional[str] = SvcAlgoOpt, aux: Optional[str] = SvcAuxOpt, preset: Optional[str] = SvcPresetOpt,
       steps: Optional[int] = StepsOpt, seed: Optional[int] = SvcSeedOpt, device: Optional[str] = SvcDeviceOpt,
       ablation: list[str] = AblationOpt, set_: list[str] = SetOpt,
       actors: int = typer.Option(2, "--actors", min=1, help="Number of actor processes."),
       envs_per_actor: Optional[int] = typer.Option(None, "--envs-per-actor", min=1,
                                                    help="Envs each actor steps together (default 1)."),
       run_dir: str = typer.Option("runs", "--out", "-o", help="Folder: logs, MCAP files and checkpoints go under "
                                                               "<out>/<run-id>/."),
       resume: bool = typer.Option(False, "--resume", help="The learner continues from "
                                   "<out>/<run-id>/checkpoints/latest.pt "
                                   "(without it, a run id whose folder holds a run is refused)."),
       checkpoint_every: Optional[int] = typer.Option(None, "--checkpoint-every", min=1,
                                                      help="Learner checkpoints every this many updates "
                                                           "(default 5000): how much a killed run can lose."),
       keep_checkpoints: Optional[int] = typer.Option(None, "--keep-checkpoints", min=0,
                                                      help="Also keep the newest N checkpoints as "
                                                           "checkpoints/step-<env steps>.pt "
                                                           "(without the replay buffer)."),
       router: Optional[str] = typer.Option(None, "--router", help="Join this running Zenoh router "
                                            "(e.g. tcp/127.0.0.1:7447) instead of starting one; "
                                            "spf sweep shares one router between its runs."),
       listen: Optional[str] = typer.Option(None, "--listen", help="Endpoint of the router spf up starts, e.g. "
                                            "tcp/0.0.0.0:7447 to let other machines join "
                                            "(default: a free loopback port)."),
       tensorboard: Optional[str] = typer.Option(None, "--tensorboard", help="Also write TensorBoard event files to "
                                                 "DIR/<run-id>/, live from the bus (a subscriber process).")) -> None:
    """The whole topology on this machine: Zenoh router on loopback, recorder, learner, N actors."""
    flags = service_flags(run_id, [], [], None, env, algo, aux, preset, steps, seed, device, ablation, set_)
    if envs_per_actor is not None:
        flags["actor"] = {"envs": envs_per_actor}
    learner = {k: v for k, v in {"checkpoint_every": checkpoint_every, "keep_checkpoints": keep_checkpoints}.items()
               if v is not None}
    if learner:
        flags["learner"] = learner
    cfg = settings_or_exit(config, flags)
    cfg.learner.resume = cfg.learner.resume or resume
    if tensorboard:
        require_tensorboard_or_exit()
    if listen is not None:
        check_listen_or_exit(listen)
    base = place_run(cfg, Path(run_dir))
    raise typer.Exit(run_topology(cfg, base, actors, router, tensorboard, listen))


def run_topology(cfg, base: Path, actors: int, router: str | None, tensorboard: str | None, listen: str | None) -> int:
    """Start and supervise the run; its closing lines (the last evaluation, where things are); the exit status."""
    from rich.console import Console

    from services.launcher import Topology

    console = Console()
    rc = cfg.agent.resolve()
    console.print(f"[bold]spf up[/] run {cfg.run_id}: {rc.train.env_id} {rc.algo}-{rc.aux.kind} preset={rc.preset} "
                  f"steps={rc.train.total_steps} actors={actors}x{cfg.actor.envs} envs")
    topology = Topology(cfg, actors, base, console, router=router, tensorboard=tensorboard, listen=listen)
    code = topology.run()
    board = topology.dashboard
    if board.eval_return is not None:  # the policy the checkpoint holds when the run reached its budget
        console.print(f"last evaluation: return {board.eval_return:.1f} at {board.eval_steps:,} env steps, "
                      f"weights v{board.eval_version}", markup=False, highlight=False)
    mcaps = sorted(base.glob("*.mcap"))
    ckpt = base / "checkpoints" / "latest.pt"
    console.print(f"recording: {mcaps[-1] if mcaps else 'none'}; checkpoint: {ckpt if ckpt.exists() else 'none'}",
                  soft_wrap=True, markup=False, highlight=False)
    if topology.interrupted:  # a script must not take a stopped run for a finished one
        steps = int(board.learner.get("env_steps", 0))
        console.print(f"interrupted at {steps:,} of {rc.train.total_steps:,} env steps; to go on: "
                      f"{resume_command(cfg.run_id)}", soft_wrap=True, markup=False, highlight=False)
        return ExitCode.INTERRUPTED
    return code


def resume_command(run_id: str) -> str:
    """This very command line with ``--resume`` (and the run id, when it was a fresh time-stamped one)."""
    args = sys.argv[1:]
    if "--run-id" not in args and not any(a.startswith("--run-id=") for a in args):
        args += ["--run-id", run_id]
    return shlex.join(["spf", *args, *([] if "--resume" in args else ["--resume"])])


def place_run(cfg, run_dir: Path) -> Path:
    """Where `spf up` keeps a run: <run_dir>/<run id>/ (logs/, the MCAP files, checkpoints/).

    A run id not set by flag, file or environment becomes a fresh time-stamped one. A run id whose folder
    already holds a run (a checkpoint or a recording) is refused without ``--resume``: a fresh start
    would replace that run's checkpoint and add an unrelated recording to its folder.
    """
    if "run_id" not in cfg.model_fields_set:
        cfg.run_id = time.strftime("run-%Y%m%d-%H%M%S", time.gmtime())
    base = run_dir / cfg.run_id
    held = [p for p in [base / "checkpoints" / "latest.pt", *sorted(base.glob("*.mcap"))] if p.exists()]
    if held and not cfg.learner.resume:
        raise fail(f"run id {cfg.run_id!r} is taken: {base} holds a run ({', '.join(map(str, held))}); continue it "
                   f"with --resume, or start another with a new --run-id; nothing was started")
    cfg.learner.checkpoint_dir = str(base / "checkpoints")
    cfg.learner.checkpoint_per_run = False  # <run_dir>/<run id>/checkpoints/latest.pt, no second run-id folder
    cfg.recorder.log_dir = str(base)
    base.mkdir(parents=True, exist_ok=True)
    return base


def check_listen_or_exit(listen: str) -> None:
    """A malformed --listen is a bad flag (exit 2); a port something else holds cannot be listened on (exit 3)."""
    from services.protocol.bus import BusConfig

    host, _, port = listen.partition("/")[2].rpartition(":")
    try:
        BusConfig(listen=[listen])
        port_number = int(port)
    except ValueError as exc:
        raise typer.BadParameter(f"--listen {listen!r} should look like tcp/0.0.0.0:7447") from exc
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as a listener does: TIME_WAIT is no obstacle
        try:
            probe.bind((host.strip("[]"), port_number))
        except OSError as exc:
            raise fail(f"--listen {listen}: cannot listen there ({exc.strerror}); stop what holds port {port_number} "
                       f"or choose another port; nothing was started", ExitCode.BUS_UNREACHABLE) from None


def require_tensorboard_or_exit() -> None:
    from services.experiments.export import require_tensorboard

    try:
        require_tensorboard()
    except RuntimeError as exc:
        raise fail(f"{exc}; nothing was started") from None
