"""The service commands of `spf`: every process of the topology, and the single-process reference.

    spf local    single-process reference loop (env + agent, no transport)
    spf up       the whole topology on one machine (`up.py`)
    spf learner | actor | recorder | router    one service each (what docker compose runs)
    spf credentials --actors N          the credentials file and per-identity ACL router config for N actors

Heavy imports (torch, zenoh) happen inside the commands, so `spf --help` stays fast.
"""
from __future__ import annotations

from typing import Optional

import typer

from spf_core.config import RunConfig, deep_merge, make_config, parse_override
from services.exit_codes import ExitCode

from .options import (AblationOpt, AlgoOpt, AuxOpt, ConfigOpt, ConnectOpt, DeviceOpt, EnvOpt, ListenOpt, ModeOpt,
                      PresetOpt, RunIdOpt, SeedOpt, SetOpt, StepsOpt, SvcAlgoOpt, SvcAuxOpt, SvcDeviceOpt, SvcEnvOpt,
                      SvcPresetOpt, SvcSeedOpt, fail)

app = typer.Typer()  # the commands are registered on the main app by `register`


def build_run_config(env: str, algo: str, aux: str, preset: str, steps: Optional[int], seed: int, device: str,
                     ablations: list[str], sets: list[str]) -> RunConfig:
    """One RunConfig from the shared flags; a bad value exits with the field named."""
    from pydantic import ValidationError

    from services.settings import plain_config_error

    overrides: dict = {"train": {"seed": seed, "device": device}}
    if steps is not None:
        overrides["train"]["total_steps"] = steps
    overrides = deep_merge(overrides, parse_sets(sets))
    try:
        cfg = make_config(env, algo, aux, preset, tuple(ablations), overrides)
    except ValidationError as exc:  # one plain sentence per field, naming the --set that changes it
        raise fail(plain_config_error(exc)) from None
    except ValueError as exc:  # an unknown preset, algo or ablation
        raise fail(f"bad configuration: {exc}") from None
    check_env_or_exit(cfg.train.env_id)
    return cfg


def parse_sets(sets: list[str]) -> dict:
    """The ``--set section.field=value`` overrides as one nested dict; a malformed one exits 2 naming it."""
    overrides: dict = {}
    for text in sets:
        try:
            overrides = deep_merge(overrides, parse_override(text))
        except ValueError as exc:
            raise fail(str(exc)) from None
    return overrides


def check_env_or_exit(env_id: str) -> None:
    """The recipe's task must exist and have Box actions; else one line on stderr, exit 2, nothing started."""
    from spf_core.envs import check_env

    try:
        check_env(env_id)
    except ValueError as exc:
        typer.echo(f"spf: {exc}; nothing was started", err=True)
        raise typer.Exit(ExitCode.BAD_CONFIG) from exc


@app.command()
def local(env: str = EnvOpt, algo: str = AlgoOpt, aux: str = AuxOpt, preset: str = PresetOpt,
          steps: Optional[int] = StepsOpt, seed: int = SeedOpt, device: str = DeviceOpt,
          ablation: list[str] = AblationOpt, set_: list[str] = SetOpt,
          run_id: Optional[str] = typer.Option(None, "--run-id", help="Run id: the run's folder <out>/<run-id>/ "
                                               "(default: a fresh time-stamped one)."),
          out: str = typer.Option("runs", "--out", "-o", help="Folder: the final checkpoint and the evaluation "
                                  "history go to <out>/<run-id>/checkpoints/latest.pt and <out>/<run-id>/evals.json."),
          tensorboard: Optional[str] = typer.Option(None, "--tensorboard", help="Also write TensorBoard event files "
                                                    "to DIR/<run-id>/ (the tags of spf up --tensorboard).")) -> None:
    """Train in one process (no transport): the reference the distributed system is measured against."""
    from pathlib import Path

    from rich.console import Console

    from services.experiments import local_run
    from spf_core.loop import LocalTrainer

    cfg = build_run_config(env, algo, aux, preset, steps, seed, device, ablation, set_)
    if tensorboard:
        from .up import require_tensorboard_or_exit

        require_tensorboard_or_exit()
    try:
        run_id, base = local_run.place_local_run(Path(out), run_id)
    except ValueError as exc:
        raise fail(str(exc)) from None
    console = Console()
    console.print(f"[bold]spf local[/] run {run_id}: {cfg.train.env_id} {cfg.algo}-{cfg.aux.kind} preset={cfg.preset} "
                  f"steps={cfg.train.total_steps} seed={cfg.train.seed}")
    trainer = LocalTrainer(cfg)
    board = local_run.LocalScalars(Path(tensorboard) / run_id, run_id, trainer.result) if tensorboard else None

    def progress(info: dict) -> None:  # at each evaluation
        show_local_progress(console, info)
        if board is not None:
            board(info)

    trainer.progress = progress
    try:
        result = trainer.run()
    finally:
        if board is not None:
            board.close()
    checkpoint = local_run.save_local_run(base, cfg, result)
    console.print(f"done in {result.seconds:.1f}s; final eval return {result.evals[-1].mean_return:.1f}; "
                  f"checkpoint: {checkpoint}", soft_wrap=True, markup=False, highlight=False)


def show_local_progress(console, info: dict) -> None:
    losses = " ".join(f"{k}={v:.3g}" for k, v in info.items() if k.endswith("loss"))
    rate = info["env_steps"] / max(info["elapsed"], 1e-9)
    console.print(f"step {info['env_steps']:>8}  eval {info['eval_return']:>9.1f}  "
                  f"updates {info['rl_updates']:>8}  {rate:7.0f} steps/s  {losses}")


def service_flags(run_id, connect, listen, mode, env, algo, aux, preset, steps, seed, device, ablation, sets) -> dict:
    """Only the flags actually given, so the file and SPF_* variables fill in the rest."""
    flags: dict = {}
    if run_id is not None:
        flags["run_id"] = run_id
    bus_flags = {k: v for k, v in {"connect": connect, "listen": listen, "mode": mode}.items() if v}
    if bus_flags:
        flags["bus"] = bus_flags
    agent = {k: v for k, v in {"env": env, "algo": algo, "aux": aux, "preset": preset, "steps": steps,
                                "seed": seed, "device": device}.items() if v is not None}
    if ablation:
        agent["ablations"] = list(ablation)
    if sets:
        agent["overrides"] = parse_sets(sets)
    if agent:
        flags["agent"] = agent
    return flags


def settings_or_exit(config: Optional[str], flags: dict):
    from services.settings import ConfigError, load_settings

    try:
        cfg = load_settings(config, flags)
    except ConfigError as exc:
        typer.echo(f"spf: {exc}", err=True)
        raise typer.Exit(ExitCode.BAD_CONFIG) from exc
    check_env_or_exit(cfg.agent.env)
    return cfg


def run_service(start) -> None:
    """Run a service's main; a bus that cannot be joined is a one-line error (exit 3), not a traceback."""
    from services.protocol.bus import BusError

    try:
        code = start()
    except BusError as exc:
        typer.echo(f"spf: {exc}", err=True)
        raise typer.Exit(ExitCode.BUS_UNREACHABLE) from exc
    raise typer.Exit(int(code))


def setup_logging() -> None:
    import logging

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")


@app.command()
def learner(config: Optional[str] = ConfigOpt, run_id: Optional[str] = RunIdOpt, connect: list[str] = ConnectOpt,
            listen: list[str] = ListenOpt, mode: Optional[str] = ModeOpt, env: Optional[str] = SvcEnvOpt,
            algo: Optional[str] = SvcAlgoOpt, aux: Optional[str] = SvcAuxOpt, preset: Optional[str] = SvcPresetOpt,
            steps: Optional[int] = StepsOpt, seed: Optional[int] = SvcSeedOpt, device: Optional[str] = SvcDeviceOpt,
            ablation: list[str] = AblationOpt, set_: list[str] = SetOpt,
            resume: Optional[bool] = typer.Option(None, "--resume/--no-resume",
                                                  help="Continue from the latest checkpoint."),
            checkpoint_dir: Optional[str] = typer.Option(None, "--checkpoint-dir", help="Checkpoint directory."),
            free_running: Optional[bool] = typer.Option(None, "--free-running/--paced",
                                                        help="SAC: ignore the update-to-data ratio.")) -> None:
    """The learner: trains on transitions from the bus, publishes weights, grants credits."""
    flags = service_flags(run_id, connect, listen, mode, env, algo, aux, preset, steps, seed, device, ablation, set_)
    learner_flags = {k: v for k, v in {"resume": resume, "checkpoint_dir": checkpoint_dir,
                                       "free_running": free_running}.items() if v is not None}
    if learner_flags:
        flags["learner"] = learner_flags
    cfg = settings_or_exit(config, flags)
    setup_logging()
    from services.learner.process import run_learner

    run_service(lambda: run_learner(cfg))


@app.command()
def actor(config: Optional[str] = ConfigOpt, run_id: Optional[str] = RunIdOpt, connect: list[str] = ConnectOpt,
          listen: list[str] = ListenOpt, mode: Optional[str] = ModeOpt, env: Optional[str] = SvcEnvOpt,
          algo: Optional[str] = SvcAlgoOpt, aux: Optional[str] = SvcAuxOpt, preset: Optional[str] = SvcPresetOpt,
          steps: Optional[int] = StepsOpt, seed: Optional[int] = SvcSeedOpt, ablation: list[str] = AblationOpt,
          set_: list[str] = SetOpt,
          id: Optional[str] = typer.Option(None, "--id", help="Actor id (default: host name)."),
          envs: Optional[int] = typer.Option(None, "--envs", min=1, help="Envs stepped together (default 1).")) -> None:
    """An actor: steps its envs with the latest weights and streams transitions to the learner."""
    flags = service_flags(run_id, connect, listen, mode, env, algo, aux, preset, steps, seed, None, ablation, set_)
    actor_flags = {k: v for k, v in {"id": id, "envs": envs}.items() if v is not None}
    if actor_flags:
        flags["actor"] = actor_flags
    cfg = settings_or_exit(config, flags)
    setup_logging()
    from services.actor.process import run_actor

    run_service(lambda: run_actor(cfg))


@app.command()
def recorder(config: Optional[str] = ConfigOpt, run_id: Optional[str] = RunIdOpt, connect: list[str] = ConnectOpt,
             listen: list[str] = ListenOpt, mode: Optional[str] = ModeOpt,
             log_dir: Optional[str] = typer.Option(None, "--out", "-o", help="Folder for the MCAP files.")) -> None:
    """The recorder: writes every stream of the run to one MCAP file."""
    flags = service_flags(run_id, connect, listen, mode, None, None, None, None, None, None, None, [], [])
    if log_dir is not None:
        flags["recorder"] = {"log_dir": log_dir}
    cfg = settings_or_exit(config, flags)
    setup_logging()
    from services.recording.process import run_recorder

    run_service(lambda: run_recorder(cfg))


@app.command()
def router(listen: list[str] = typer.Option([], "--listen", help="Endpoints to listen on (default: the config "
                                                                 "file's, else tcp/0.0.0.0:7447)."),
           config: Optional[str] = typer.Option(None, "--config",
                                                help="Zenoh JSON5 router config (auth, ACL).")) -> None:
    """A Zenoh router in Python, for machines without Docker (compose uses the eclipse/zenoh image)."""
    setup_logging()
    from services.protocol.bus import run_router

    run_service(lambda: run_router(listen or ([] if config else ["tcp/0.0.0.0:7447"]), config) or 0)


@app.command()
def credentials(actors: int = typer.Option(0, "--actors", min=0,
                                           help="Actor ids 0 .. N-1 (what `spf up` and compose use)."),
                ids: list[str] = typer.Option([], "--id", help="An actor id (repeatable), in addition to --actors, "
                                                               "e.g. an actor on another machine."),
                out: str = typer.Option("deploy", "--out", "-o", help="Folder for the files written."),
                listen: str = typer.Option("tcp/0.0.0.0:7447", "--listen", help="The router's listen endpoint."),
                force: bool = typer.Option(False, "--force", help="Overwrite an existing credentials.txt."),
                envs_per_actor: int = typer.Option(1, "--envs-per-actor", min=1, max=256,
                                                   help="Envs each actor steps (actor.envs): the ACL allows exactly "
                                                        "these streams per identity, <id> for 1, "
                                                        "<id>-0..<id>-(K-1) for K."),
                tls: bool = typer.Option(False, "--tls", help="Also a CA and TLS certificates for the router and every "
                                                             "identity in <out>/tls/, <out>/zenoh-router-tls.json5 "
                                                             "(mutual TLS on tls/0.0.0.0:7447 and the per-identity ACL "
                                                             "over certificate names) and docker-compose.tls.yml."),
                host: list[str] = typer.Option(["localhost", "127.0.0.1"], "--host",
                                               help="With --tls: a name or address actors dial the router by "
                                                    "(repeatable).")) -> None:
    """Write <out>/credentials.txt and credentials.env (fresh random passwords, mode 600), <out>/zenoh-router-auth.json5
    (one user and ACL rule set per actor id: `actor-<id>` may put only on its own keys) and, for the --actors
    ids, <out>/docker-compose.auth.yml (one compose service and login per actor)."""
    from pathlib import Path

    from services import compose_auth
    from services.protocol import acl

    actor_ids = [str(i) for i in range(actors)] + ids
    if not actor_ids:
        raise typer.BadParameter("give --actors N and/or --id ID")
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    creds = folder / "credentials.txt"
    if creds.exists() and not force:
        typer.echo(f"{creds} exists; pass --force to replace it (every service then needs its new password)", err=True)
        raise typer.Exit(ExitCode.BAD_CONFIG)
    try:
        text = acl.credentials(actor_ids)
        acl_text = acl.router_config(actor_ids, listen, dictionary_file=str(creds), envs=envs_per_actor)
        compose_actors = [str(i) for i in range(actors)]
        override = compose_auth.compose_override(compose_actors) if compose_actors else None
        compose_auth.check_variables(actor_ids)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    write_private(creds, text)
    write_private(folder / "credentials.env", compose_auth.env_file(text))
    (folder / "zenoh-router-auth.json5").write_text(acl_text)
    written = [f"{creds} and {folder / 'credentials.env'} (mode 600)", str(folder / "zenoh-router-auth.json5")]
    if override is not None:
        (folder / "docker-compose.auth.yml").write_text(override)
        written.append(f"{folder / 'docker-compose.auth.yml'} (compose actors {', '.join(compose_actors)})")
    if tls:
        written.append(write_tls_files(folder, actor_ids, host, envs_per_actor, compose_actors))
    typer.echo(f"wrote {', '.join(written)} for learner, recorder and {len(actor_ids)} actors "
               f"({', '.join(acl.actor_user(a) for a in actor_ids)})")


def write_tls_files(folder, actor_ids: list[str], hosts: list[str], envs: int, compose_actors: list[str]) -> str:
    """A CA and a certificate per identity in <folder>/tls/, the router config with mutual TLS and the ACL over the
    certificates' common names, and (for the compose actors) its compose override; says what it wrote."""
    from services import compose_auth
    from services.protocol import acl
    from services.protocol import tls as tls_files

    tls_files.write_tls(folder / "tls", acl.users(actor_ids), hosts)
    (folder / "zenoh-router-tls.json5").write_text(
        tls_files.router_config("tls/0.0.0.0:7447", folder / "tls", actor_ids, envs))
    said = (f"{folder / 'tls'}/ (CA, router for {', '.join(hosts)}, one certificate per identity; keep "
            f"ca-key.pem off the machines), {folder / 'zenoh-router-tls.json5'} (mutual TLS and the ACL)")
    if compose_actors:
        (folder / "docker-compose.tls.yml").write_text(compose_auth.tls_compose_override(compose_actors))
        said += f" and {folder / 'docker-compose.tls.yml'}"
    return said


def write_private(path, text: str) -> None:
    """Write a secret: created mode 600, never readable by others in between."""
    import os

    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
