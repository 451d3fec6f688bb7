"""`spf sweep`: every (variant, seed) through the real distributed system, then a results table and curves.

    spf sweep --env Hopper-v5 --algo sac --aux raw,ofe,spf --seeds 0-2 --steps 200000 --parallel 2 --out runs/hopper
    spf sweep report runs/hopper

Each run is an `spf up --config <out>/<run>/recipe.json` subprocess (the recipe the sweep validated, written as
the config file that runs) with its own run id (``<env>-<algo>-<aux>-s<seed>``) and its own folder
``<out>/<run>/`` (logs, MCAP recording, checkpoints), all joining one Zenoh router that the sweep starts
(run ids keep their key spaces apart: ``spf/<run>/**``). The sweep watches every run's learner metrics
and evaluations on that router for one live table. It is resumable: a run that finished has
``<out>/<run>/sweep-done.json`` and is skipped; a run with a checkpoint resumes from it (the learner's
``--resume``); any other is started afresh (recordings of an attempt that left no checkpoint are moved
to ``<out>/<run>/abandoned/``). Ctrl-C stops the running runs cleanly (each learner checkpoints); so does a killed sweep
(its children get SIGINT when it dies, Linux's PR_SET_PDEATHSIG), and the router goes with it.

The report is made from the recordings alone (``<out>/*/*.mcap``, read through ``services.recording.reader``).
"""
from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
from rich.console import Console
from rich.live import Live
from rich.table import Table

from services.experiments import stats
from services.experiments.code_identity import code_identity, describe, same_code
from services.launcher import format_duration, free_port, last_error_line, wait_port
from services.offline.curves import variant_label
from services.processes import start_child, stop_child
from services.protocol import bus, codec, errors, keys, messages
from services.recording import reader
from services.signals import stop_on_signals

DONE_MARKER = "sweep-done.json"
SPEC_FILE = "sweep.json"
RECIPE_FILE = "recipe.json"  # <run>/recipe.json: the config its `spf up --config` runs
CODE_FILE = "code.json"  # per run: the code of each attempt (more than one distinct: the run is mixed)
PROGRESS_FILE = "progress.json"  # per run: the live table's row, rewritten every PROGRESS_EVERY_S
PROGRESS_EVERY_S = 10.0
PLAIN_PROGRESS_EVERY_S = 30.0  # without a terminal: one plain line per running run this often
SPS_WINDOW_S = 15.0
FINAL_EVALS = 3  # a run's final return: the mean of its last 3 evaluations (each over train.eval_episodes episodes)
BASELINES = ("SAC-RAW", "SAC-OFE")  # the report's probability of improvement is of every variant over these


def data_home() -> Path:
    """``$XDG_DATA_HOME`` or ``~/.local/share``: where a user's sweeps live, outside any checkout."""
    return Path(os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share")


SWEEP_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]{0,63}\Z")  # a folder name: no separator, not hidden


def sweep_folder(name: str) -> Path:
    """``<data home>/spf/sweeps/<name>``: the default folder of the sweep called ``name`` (e.g. ``hopper-0.2m``)."""
    if not SWEEP_NAME.match(name):
        raise ValueError(f"invalid sweep name {name!r}: use 1-64 letters, digits, '.', '-' or '_', not starting "
                         f"with '.' (for example 'hopper-0.2m')")
    return data_home() / "spf" / "sweeps" / name


def default_name(spec: "SweepSpec") -> str:
    """``Hopper-v5-sac``: the task and the algos, when the sweep is given no --name."""
    return run_id_for(spec.env, "-".join(spec.algos), "", 0).removesuffix("--s0")


class CodeChanged(ValueError):
    """Resuming a sweep with code other than the code its runs started with."""


# ---- the plan ------------------------------------------------------------------------------------------------
def parse_seeds(text: str) -> list[int]:
    """``"0-2"`` -> [0, 1, 2]; ``"0,3,5-6"`` -> [0, 3, 5, 6]."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m or (m.group(2) is not None and int(m.group(2)) < int(m.group(1))):
            raise ValueError(f"--seeds {text!r}: use numbers and ranges such as 0-2 or 0,3,5-6")
        seeds.extend(range(int(m.group(1)), int(m.group(2) or m.group(1)) + 1))
    return list(dict.fromkeys(seeds))


def parse_list(text: str, what: str) -> list[str]:
    items = [x.strip() for x in text.split(",") if x.strip()]
    if not items:
        raise ValueError(f"--{what} {text!r} names nothing")
    return items


@dataclass
class SweepSpec:
    """What to run: the product algos x auxes x seeds on one task, and how."""

    env: str
    algos: list[str]
    auxes: list[str]
    seeds: list[int]
    steps: int | None = None
    preset: str = "small"
    actors: int = 2
    parallel: int = 1
    sets: list[str] = field(default_factory=list)
    ablations: list[str] = field(default_factory=list)
    tensorboard: str | None = None  # live event files go to <tensorboard>/<run-id>/
    checkpoint_every: int | None = None
    nice: int = 0


@dataclass(frozen=True)
class PlannedRun:
    run_id: str
    algo: str
    aux: str
    seed: int
    ablations: tuple[str, ...] = ()


def split_variant(token: str) -> tuple[str, tuple[str, ...]]:
    """``spf+mse`` -> (``spf``, (``mse``,)): an aux kind with this variant's own ablations."""
    aux, *ablations = token.split("+")
    return aux, tuple(ablations)


def run_id_for(env: str, algo: str, aux: str, seed: int) -> str:
    """``Hopper-v5-sac-spf-s0``: letters, digits, '-' and '_' only (it is a key-expression chunk)."""
    return re.sub(r"[^A-Za-z0-9_-]", "-", f"{env}-{algo}-{aux}-s{seed}")


def plan(spec: SweepSpec) -> list[PlannedRun]:
    """Seeds outermost, so that with --parallel 1 every variant has a first seed early."""
    return [planned_run(spec.env, algo, token, seed) for seed in spec.seeds for algo in spec.algos
            for token in spec.auxes]


def planned_run(env: str, algo: str, token: str, seed: int) -> PlannedRun:
    aux, ablations = split_variant(token)
    return PlannedRun(run_id_for(env, algo, "-".join((aux, *ablations)), seed), algo, aux, seed, ablations)


def recipe(spec: SweepSpec, run: PlannedRun) -> dict:
    """The run's recipe as a service config (the run id, the agent, the learner's checkpoint interval): what
    `validate` checks is the file `spf up --config` runs (`write_recipe`), nothing translated twice."""
    from spf_core.config import deep_merge, parse_override

    agent: dict = {"env": spec.env, "algo": run.algo, "aux": run.aux, "preset": spec.preset, "seed": run.seed}
    if spec.steps is not None:
        agent["steps"] = spec.steps
    if spec.ablations or run.ablations:
        agent["ablations"] = [*spec.ablations, *run.ablations]
    for text in spec.sets:
        agent["overrides"] = deep_merge(agent.get("overrides", {}), parse_override(text))
    config: dict = {"run_id": run.run_id, "agent": agent}
    if spec.checkpoint_every is not None:
        config["learner"] = {"checkpoint_every": spec.checkpoint_every}
    return config


def write_recipe(folder: Path, spec: SweepSpec, run: PlannedRun) -> Path:
    """``<run>/recipe.json``: the config file the run's `spf up` starts from."""
    path = folder / RECIPE_FILE
    path.write_text(json.dumps(recipe(spec, run), indent=1))
    return path


def validate(spec: SweepSpec) -> dict[str, int]:
    """Resolve every run's recipe and check the task before anything starts; {run: total steps}.

    Raises ValueError naming the run and the problem."""
    from spf_core.envs import check_env

    from services.settings import ConfigError, load_settings

    check_env(spec.env)
    totals = {}
    for run in plan(spec):
        try:
            totals[run.run_id] = load_settings(None, recipe(spec, run)).agent.resolve().train.total_steps
        except ConfigError as exc:
            raise ValueError(f"run {run.run_id}: {exc}") from exc
    return totals


def run_state(out: Path, run_id: str) -> str:
    """``done`` (finished in an earlier sweep), ``resume`` (has a checkpoint) or ``new``."""
    folder = out / run_id
    if (folder / DONE_MARKER).exists():
        return "done"
    if (folder / "checkpoints" / "latest.pt").exists():
        return "resume"
    return "new"


def up_command(spec: SweepSpec, recipe_file: Path, out: Path, router: str, resume: bool) -> list[str]:
    """The `spf` arguments of one run: its recipe file, and where and how it runs."""
    cmd = ["up", "--config", str(recipe_file), "--actors", str(spec.actors), "--out", str(out), "--router", router]
    if resume:
        cmd.append("--resume")
    if spec.tensorboard:
        cmd += ["--tensorboard", spec.tensorboard]
    return cmd


# ---- progress from the bus ---------------------------------------------------------------------------------------
@dataclass
class RunProgress:
    total: int
    status: str = "pending"
    env_steps: int = 0
    eval_return: float | None = None
    eval_steps: int = 0
    started: float | None = None
    wall_s: float = 0.0
    note: str = ""
    updates_per_s: float = 0.0
    samples: deque = field(default_factory=lambda: deque(maxlen=256))
    # Zenoh's callback thread appends samples while the table reads them (iterating a deque that another
    # thread appends to raises "deque mutated during iteration": it ended a sweep once).
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def record(self, env_steps: int) -> None:
        with self.lock:
            self.env_steps = env_steps
            self.samples.append((time.monotonic(), env_steps))

    def sps(self) -> float | None:
        """Env steps per second over the last SPS_WINDOW_S seconds of learner metrics."""
        with self.lock:
            samples = list(self.samples)
        if len(samples) < 2:
            return None
        t1, s1 = samples[-1]
        t0, s0 = next(((t, s) for t, s in samples if t1 - t <= SPS_WINDOW_S), samples[0])
        return (s1 - s0) / (t1 - t0) if t1 > t0 and s1 > s0 else None

    def eta_s(self) -> float | None:
        rate = self.sps()
        return (self.total - self.env_steps) / rate if rate else None


class SweepBoard:
    """Every run's progress, fed by learner metrics and evaluations on the shared router."""

    def __init__(self, totals: dict[str, int]):
        self.runs = {run: RunProgress(total) for run, total in totals.items()}

    def on_message(self, key: str, payload: bytes) -> None:
        try:
            run, stream, who = keys.parse_key(key)
            progress = self.runs.get(run)
            if progress is None:
                return
            if stream == "metrics" and who == "learner":
                values = codec.decode(payload, messages.Metrics, run).values
                progress.updates_per_s = float(values.get("updates_per_s", progress.updates_per_s))
                if values.get("env_steps") is not None:
                    progress.record(int(values["env_steps"]))
            elif stream == "eval":
                msg = codec.decode(payload, messages.Eval, run)
                if msg.returns:
                    progress.eval_return, progress.eval_steps = float(np.mean(msg.returns)), msg.env_steps
        except (ValueError, errors.WireError):
            pass  # the services count bad messages; the table skips them

    def eta_s(self, parallel: int) -> float | None:
        """The slowest running run's ETA, plus the pending runs' steps at the mean rate, ``parallel`` at once."""
        running = [r for r in self.runs.values() if r.status in ("running", "starting")]
        pending = [r for r in self.runs.values() if r.status == "pending"]
        if not running and not pending:  # all finished, or the rest stopped (unknown until resumed)
            return 0.0 if all(r.status in ("done", "skipped") for r in self.runs.values()) else None
        rates = [r.sps() for r in running if r.sps()]
        if not rates or len(rates) < len(running):
            return None
        return max(r.eta_s() for r in running) + sum(r.total for r in pending) / (float(np.mean(rates)) * parallel)

    def table(self, title: str, parallel: int) -> Table:
        done = sum(r.status in ("done", "skipped") for r in self.runs.values())
        t = Table(title=f"{title}: {done}/{len(self.runs)} done, ETA {format_s(self.eta_s(parallel))}")
        for name, justify in (("run", "left"), ("status", "left"), ("env steps", "right"), ("steps/s", "right"),
                              ("eval return", "right"), ("ETA", "right")):
            t.add_column(name, justify=justify, no_wrap=True)
        for run, r in self.runs.items():
            sps = r.sps()
            running = r.status == "running"
            t.add_row(run, r.status + (f" ({r.note})" if r.note else ""),
                      f"{r.env_steps:,}/{r.total:,} {100 * r.env_steps / max(r.total, 1):3.0f}%",
                      "-" if sps is None or not running else f"{sps:.0f}",
                      "-" if r.eval_return is None else f"{r.eval_return:.1f} @{r.eval_steps:,}",
                      format_s(r.eta_s()) if running else ("0s" if r.status in ("done", "skipped") else "-"))
        return t


format_s = format_duration


# ---- running -----------------------------------------------------------------------------------------------------
def record_code(folder: Path, identity: dict) -> None:
    """Append this attempt's code to ``<run>/code.json`` (one entry per attempt)."""
    path = folder / CODE_FILE
    try:
        attempts = json.loads(path.read_text())
    except (OSError, ValueError):
        attempts = []
    attempts.append({"code": describe(identity), "identity": identity, "unix_s": time.time()})
    path.write_text(json.dumps(attempts, indent=1))


def run_codes(folder: Path) -> list[str]:
    """The distinct codes a run's attempts ran (empty when unrecorded)."""
    try:
        return list(dict.fromkeys(a["code"] for a in json.loads((folder / CODE_FILE).read_text())))
    except (OSError, ValueError, KeyError, TypeError):
        return []


def write_progress(folder: Path, progress: RunProgress) -> None:
    row = {"status": progress.status, "env_steps": progress.env_steps, "total": progress.total,
           "steps_per_s": progress.sps(), "updates_per_s": progress.updates_per_s, "eval_return": progress.eval_return,
           "eval_steps": progress.eval_steps, "eta_s": progress.eta_s(), "unix_s": time.time()}
    tmp = folder / (PROGRESS_FILE + ".tmp")
    tmp.write_text(json.dumps(row, indent=1))
    os.replace(tmp, folder / PROGRESS_FILE)


def progress_line(run_id: str, p: RunProgress) -> str:
    """``run 12,000/200,000 (6.0%) 15.2 steps/s 15.1 updates/s eval 312.4 @ 10,000 ETA 3h26m``."""
    sps = p.sps()
    evaluation = "-" if p.eval_return is None else f"{p.eval_return:.1f} @ {p.eval_steps:,}"
    return (f"{run_id} {p.env_steps:,}/{p.total:,} ({100 * p.env_steps / max(p.total, 1):.1f}%) "
            f"{'-' if sps is None else f'{sps:.1f}'} steps/s {p.updates_per_s:.1f} updates/s eval {evaluation} "
            f"ETA {format_s(p.eta_s())}")


@dataclass
class Running:
    run: PlannedRun
    proc: subprocess.Popen
    log_path: Path
    started: float


class Sweep:
    def __init__(self, spec: SweepSpec, out: Path, console: Console, allow_code_change: bool = False,
                 progress_every_s: float = PLAIN_PROGRESS_EVERY_S):
        self.spec, self.out, self.console = spec, out, console
        self.runs = plan(spec)
        self.stopping = False
        self.failed: dict[str, str] = {}
        self._running: dict[str, Running] = {}
        self.allow_code_change = allow_code_change
        self.progress_every_s = progress_every_s
        self.code = code_identity()

    def check_code(self) -> None:
        """Refuse to go on with other code than the runs started with (CodeChanged names both)."""
        started = [r.run_id for r in self.runs if run_state(self.out, r.run_id) != "new"]
        try:
            before = json.loads((self.out / SPEC_FILE).read_text()).get("code")
        except (OSError, ValueError):
            before = None
        if started and before and not same_code(before, self.code) and not self.allow_code_change:
            raise CodeChanged(f"{self.out} was started with code {describe(before)}, this is {describe(self.code)} "
                              f"({len(started)} runs begun); run the sweep from a checkout of {describe(before)} "
                              f"(git worktree add DIR {str(before.get('commit'))[:12]}), or pass --allow-code-change "
                              f"(the report then marks those runs as mixed)")

    def write_spec(self) -> None:
        path = self.out / SPEC_FILE
        try:
            code = json.loads(path.read_text()).get("code") or self.code
        except (OSError, ValueError):
            code = self.code
        path.write_text(json.dumps({**asdict(self.spec), "code": code}, indent=1))

    def run(self) -> int:
        """Run what is left of the sweep; 0 all finished, 1 a run failed, 130 interrupted."""
        totals = validate(self.spec)  # raises before anything starts
        self.out.mkdir(parents=True, exist_ok=True)
        self.check_code()
        self.write_spec()
        board = SweepBoard(totals)
        pending = []
        for run in self.runs:
            if run_state(self.out, run.run_id) == "done":
                board.runs[run.run_id].status = "skipped"
                board.runs[run.run_id].env_steps = totals[run.run_id]
            else:
                pending.append(run)
        if not pending:
            self.console.print(f"every run of {self.out} has finished; nothing to do")
            return 0
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        router = start_child("router", ["router", "--listen", endpoint], self.out / "router.log", nice=self.spec.nice,
                             on_parent_death=signal.SIGTERM)
        restore_signals = stop_on_signals(self.on_signal)
        try:
            if not wait_port(port, 30):
                raise RuntimeError(f"the sweep's Zenoh router did not start; see {self.out / 'router.log'}")
            session = bus.open_session(bus.BusConfig(mode="client", connect=[endpoint], listen=[]))
            try:
                subs = [bus.subscribe(session, key, board.on_message)
                        for key in (keys.any_run_key("metrics", "learner"), keys.any_run_key("eval"))]
                self.loop(pending, board, endpoint)
                for sub in subs:
                    sub.undeclare()
            finally:
                session.close()
        finally:
            restore_signals()
            stop_child(router)
        if self.stopping:
            return 130
        return 1 if self.failed else 0

    def on_signal(self, *_: object) -> None:
        first = not self.stopping
        self.stopping = True
        for running in list(self._running.values()):
            if running.proc.poll() is None:  # first: a clean stop (the learner checkpoints); again: terminate
                running.proc.send_signal(signal.SIGINT if first else signal.SIGTERM)

    def loop(self, pending: list[PlannedRun], board: SweepBoard, router: str) -> None:
        title = f"spf sweep {self.out}"
        marks = {"progress": time.monotonic(), "plain": time.monotonic()}
        with Live(board.table(title, self.spec.parallel), console=self.console, refresh_per_second=1,
                  auto_refresh=self.console.is_terminal) as live:
            while (pending and not self.stopping) or self._running:
                self.report_progress(board, marks)
                while pending and not self.stopping and len(self._running) < self.spec.parallel:
                    run = pending.pop(0)
                    self._running[run.run_id] = self.start(run, board.runs[run.run_id], router)
                for run_id, running in list(self._running.items()):
                    if running.proc.poll() is not None:
                        self.finish(running, board.runs[run_id])
                        del self._running[run_id]
                for run_id, running in self._running.items():
                    r = board.runs[run_id]
                    if r.status == "starting" and r.samples:
                        r.status = "running"
                live.update(board.table(title, self.spec.parallel))
                time.sleep(0.5)
            live.update(board.table(title, self.spec.parallel))

    def report_progress(self, board: SweepBoard, marks: dict[str, float]) -> None:
        """Every run's row to its progress.json; without a terminal also one plain line per running run."""
        now = time.monotonic()
        if now - marks["progress"] >= PROGRESS_EVERY_S:
            marks["progress"] = now
            for run_id in self._running:
                write_progress(self.out / run_id, board.runs[run_id])
        if not self.console.is_terminal and now - marks["plain"] >= self.progress_every_s:
            marks["plain"] = now
            for run_id in self._running:
                self.console.print(progress_line(run_id, board.runs[run_id]), soft_wrap=True)

    def start(self, run: PlannedRun, progress: RunProgress, router: str) -> Running:
        folder = self.out / run.run_id
        state = run_state(self.out, run.run_id)
        if state == "new":
            stale = list(folder.glob("*.mcap"))
            if stale:  # an attempt killed before its first checkpoint: its recording is of no run
                (folder / "abandoned").mkdir(parents=True, exist_ok=True)
                for path in stale:
                    path.rename(folder / "abandoned" / path.name)
        folder.mkdir(parents=True, exist_ok=True)
        log_path = folder / "up.log"
        record_code(folder, self.code)
        command = up_command(self.spec, write_recipe(folder, self.spec, run), self.out, router, resume=state == "resume")
        proc = start_child(f"{run.run_id} ({state})", command, log_path, nice=self.spec.nice,
                           on_parent_death=signal.SIGINT)  # SIGINT: a clean stop, it checkpoints
        progress.status, progress.note = "starting", "resumed" if state == "resume" else ""
        self.console.print(f"{'resume' if state == 'resume' else 'start'} {run.run_id}", soft_wrap=True)
        return Running(run, proc, log_path, time.monotonic())

    def finish(self, running: Running, progress: RunProgress) -> None:
        code = running.proc.returncode
        progress.wall_s += time.monotonic() - running.started
        write_progress(self.out / running.run.run_id, progress)
        run_id = running.run.run_id
        if code == 0 and not self.stopping:
            (self.out / run_id / DONE_MARKER).write_text(json.dumps(
                {"run": run_id, "exit": 0, "finished_unix_s": time.time()}, indent=1))
            progress.status, progress.env_steps = "done", progress.total
            self.console.print(f"done {run_id} in {format_s(progress.wall_s)}", soft_wrap=True)
        elif self.stopping:
            progress.status = "stopped"
            resumes = "resumes from its checkpoint" if run_state(self.out, run_id) == "resume" else "had no checkpoint yet: starts afresh"
            self.console.print(f"stopped {run_id} ({resumes} next time)", soft_wrap=True)
        else:
            reason = up_failure_line(running.log_path)
            self.failed[run_id] = reason
            progress.status, progress.note = "failed", f"exit {code}"
            self.console.print(f"[red]failed {run_id} (exit {code}): {reason}; log {running.log_path}", soft_wrap=True)


def up_failure_line(log_path: Path) -> str:
    """What `spf up` said about a failed service (``learner exited 1: ...``), else the last error line."""
    try:
        lines = log_path.read_text(errors="replace").splitlines()
    except OSError:
        return f"(see {log_path})"
    said = [line.strip() for line in lines if re.match(r"^\s*[\w-]+ exited -?\d+: ", line)]
    return said[-1] if said else last_error_line(log_path)


# ---- status of a sweep on disk -------------------------------------------------------------------------------------
@dataclass
class RunStatus:
    run: str
    state: str  # done, running, resumable, new
    env_steps: int  # of the checkpoint (what a resume continues from), or the live count while running
    total: int
    updates_per_s: float | None
    eta_s: float | None
    eval_return: float | None
    eval_steps: int
    codes: list[str]


def load_spec(folder: Path) -> tuple[SweepSpec, dict | None]:
    """The spec a sweep folder was started with and its code; ValueError if it is not a sweep folder."""
    try:
        raw = json.loads((folder / SPEC_FILE).read_text())
    except (OSError, ValueError) as error:
        raise ValueError(f"{folder} is not a sweep folder (no readable {SPEC_FILE}: {error})") from None
    names = SweepSpec.__dataclass_fields__
    return SweepSpec(**{k: v for k, v in raw.items() if k in names}), raw.get("code")


def sweep_status(folder: Path) -> list[RunStatus]:
    """Per planned run: done / running (progress written in the last 30 s) / resumable / new, with its numbers."""
    from spf_core.checkpoint import load_checkpoint

    spec, _ = load_spec(folder)
    totals = validate(spec)
    rows = []
    for run in plan(spec):
        run_folder, total = folder / run.run_id, totals[run.run_id]
        try:
            live = json.loads((run_folder / PROGRESS_FILE).read_text())
        except (OSError, ValueError):
            live = {}
        state = {"done": "done", "resume": "resumable", "new": "new"}[run_state(folder, run.run_id)]
        steps = total if state == "done" else 0
        if state == "resumable":
            steps = int(load_checkpoint(run_folder / "checkpoints" / "latest.pt")["extra"]["env_steps"])
        if state != "done" and live and time.time() - live.get("unix_s", 0) < 3 * PROGRESS_EVERY_S:
            state, steps = "running", int(live.get("env_steps", steps))
        rate = live.get("steps_per_s")
        rows.append(RunStatus(run.run_id, state, steps, total, live.get("updates_per_s"),
                              (total - steps) / rate if rate and state != "done" else (0.0 if state == "done" else None),
                              live.get("eval_return"), int(live.get("eval_steps", 0)), run_codes(run_folder)))
    return rows


# ---- the report ----------------------------------------------------------------------------------------------------
@dataclass
class EvalPoint:
    env_steps: int
    policy_version: int
    mean_return: float
    min_return: float
    max_return: float
    episodes: int


@dataclass
class RunResult:
    run: str
    env_id: str
    variant: str
    seed: int
    files: list[Path]
    evals: list[EvalPoint]
    wall_s: float
    codes: list[str] = field(default_factory=list)  # the code of each attempt (sweep runs); two or more: mixed
    finished: bool = True  # False: a sweep run without its done marker (still running or to be resumed)

    @property
    def final(self) -> EvalPoint | None:
        return self.evals[-1] if self.evals else None

    @property
    def final_return(self) -> float | None:
        """The run's score: the mean of its last FINAL_EVALS evaluations' mean returns (fewer if it has fewer)."""
        return float(np.mean([p.mean_return for p in self.evals[-FINAL_EVALS:]])) if self.evals else None


def sweep_recordings(folder: Path) -> list[Path]:
    """``<folder>/<run>/*.mcap`` (not abandoned attempts), or the .mcap files in ``folder`` itself."""
    return sorted(folder.glob("*/*.mcap")) or sorted(folder.glob("*.mcap"))


def evals_of(recording: reader.Recording) -> list[EvalPoint]:
    """The evaluations (with episodes) one recording holds, in file order."""
    recorded = reader.iter_messages(recording.path, reader.topics_of_stream(recording, "eval"))
    return [EvalPoint(msg.env_steps, msg.policy_version, float(np.mean(msg.returns)), float(np.min(msg.returns)),
                      float(np.max(msg.returns)), len(msg.returns))
            for _, msg in reader.decoded(recording, recorded, messages.Eval) if msg.returns]


def merge_evals(files: list[list[EvalPoint]]) -> list[EvalPoint]:
    """One run's evaluations over its files in start order, by env step: where a step was evaluated in two
    files (before a kill and again after the resume), the later file's evaluation counts."""
    points = {p.env_steps: p for points in files for p in points}
    return [points[step] for step in sorted(points)]


def collect_results(paths: Iterable[Path]) -> list[RunResult]:
    """One result per run id: its evaluations over all its files (a later file wins at the same step), the
    wall time the recordings span (summed over files: a resumed run's pause does not count)."""
    by_run: dict[str, list[reader.Recording]] = {}
    for path in dict.fromkeys(Path(p) for p in paths):
        recording = reader.open_recording(path)
        by_run.setdefault(recording.run, []).append(recording)
    results = []
    for run, files in sorted(by_run.items()):
        files.sort(key=lambda r: r.inspection.start_ns)
        first = files[0]
        cfg = first.run_config()
        results.append(RunResult(run, cfg.train.env_id, variant_label(first), cfg.train.seed,
                                 [r.path for r in files], merge_evals([evals_of(r) for r in files]),
                                 sum(r.inspection.duration_s for r in files), run_codes(first.path.parent)))
    return results


@dataclass
class VariantSummary:
    env_id: str
    variant: str
    runs: int
    final_step: int
    mean: float
    low: float
    high: float
    wall_s: list[float]
    finals: list[float] = field(default_factory=list)
    stats: object | None = None  # stats.VariantStats when rliable is installed


def summarise(results: list[RunResult]) -> list[VariantSummary]:
    groups: dict[tuple[str, str], list[RunResult]] = {}
    for r in results:
        if r.final is not None and r.finished:
            groups.setdefault((r.env_id, r.variant), []).append(r)
    out = []
    for (env_id, variant), runs in sorted(groups.items()):
        finals = np.array([r.final_return for r in runs])
        out.append(VariantSummary(env_id, variant, len(runs), min(r.final.env_steps for r in runs), float(finals.mean()),
                                  float(finals.min()), float(finals.max()), [r.wall_s for r in runs], finals.tolist()))
    if stats.available():
        for env_id in {s.env_id for s in out}:
            mine = [s for s in out if s.env_id == env_id]
            for s, v in zip(mine, stats.variant_stats({s.variant: s.finals for s in mine}).values()):
                s.stats = v
    return out


def improvements(summaries: list[VariantSummary]) -> dict[tuple[str, str, str], "stats.Interval"]:
    """(env, X, Y) -> P(X > Y) with its CI, for Y in BASELINES (rliable; empty without it)."""
    if not stats.available():
        return {}
    out = {}
    for env_id in sorted({s.env_id for s in summaries}):
        finals = {s.variant: s.finals for s in summaries if s.env_id == env_id}
        out.update({(env_id, x, y): p for (x, y), p in stats.probability_of_improvement(finals, list(BASELINES)).items()})
    return out


@dataclass
class Report:
    markdown: Path
    variants_csv: Path
    runs_csv: Path
    figure: Path | None
    curves: list[Path]
    summaries: list[VariantSummary]
    results: list[RunResult]


def write_report(folder: str | Path, dest: str | Path | None = None) -> Report:
    """results.md, results.csv (per variant), runs.csv (per run), curves/<run>.csv, curves.png in ``dest``."""
    from services.offline import plots

    folder = Path(folder)
    dest = Path(dest) if dest is not None else folder
    paths = sweep_recordings(folder)
    if not paths:
        raise reader.RecordingError(f"no recordings under {folder} (expected <run>/<run>-<time>.mcap)")
    results = collect_results(paths)
    if (folder / SPEC_FILE).exists():  # a sweep: only runs that finished count for the variants
        for r in results:
            r.finished = (folder / r.run / DONE_MARKER).exists()
    summaries = summarise(results)
    dest.mkdir(parents=True, exist_ok=True)
    curve_files = []
    for r in results:
        path = dest / "curves" / f"{r.run}.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w", newline="") as f:
            table = csv.writer(f)
            table.writerow(["env_steps", "policy_version", "mean_return", "min_return", "max_return", "episodes"])
            for p in r.evals:
                table.writerow([p.env_steps, p.policy_version, f"{p.mean_return:.3f}", f"{p.min_return:.3f}",
                                f"{p.max_return:.3f}", p.episodes])
        curve_files.append(path)
    variants_csv, runs_csv = dest / "results.csv", dest / "runs.csv"
    with open(variants_csv, "w", newline="") as f:
        table = csv.writer(f)
        table.writerow(["env", "variant", "runs", "final_env_steps", "final_return_mean", "final_return_min",
                        "final_return_max", "wall_s_mean", "mean_ci_low", "mean_ci_high", "iqm", "iqm_ci_low",
                        "iqm_ci_high"])
        for s in summaries:
            ci = ([f"{x:.3f}" for x in (s.stats.mean.low, s.stats.mean.high, s.stats.iqm.point, s.stats.iqm.low,
                                        s.stats.iqm.high)] if s.stats is not None else [""] * 5)
            table.writerow([s.env_id, s.variant, s.runs, s.final_step, f"{s.mean:.3f}", f"{s.low:.3f}", f"{s.high:.3f}",
                            f"{np.mean(s.wall_s):.1f}", *ci])
    with open(runs_csv, "w", newline="") as f:
        table = csv.writer(f)
        table.writerow(["run", "env", "variant", "seed", "final_env_steps", "final_return", "wall_s", "files"])
        for r in results:
            table.writerow([r.run, r.env_id, r.variant, r.seed, r.final.env_steps if r.final else "",
                            f"{r.final_return:.3f}" if r.final else "", f"{r.wall_s:.1f}", len(r.files)])
    figure = None
    if summaries:
        figure = dest / "curves.png"
        plots.plot_curves(paths, figure, "variant")
    better = improvements(summaries)
    if better:
        plots.plot_improvements(better, dest / "improvement.png")
    markdown = dest / "results.md"
    markdown.write_text(results_markdown(folder, summaries, results, figure, dest, better))
    return Report(markdown, variants_csv, runs_csv, figure, curve_files, summaries, results)


def results_markdown(folder: Path, summaries: list[VariantSummary], results: list[RunResult], figure: Path | None,
                     dest: Path, better: dict | None = None) -> str:
    with_stats = all(s.stats is not None for s in summaries)
    lines = [f"Generated by `spf sweep report` from the recordings of {len(results)} runs in `{folder.resolve().name}`. "
             f"Final return of a run: the mean of its last {FINAL_EVALS} deterministic-policy evaluations by the "
             "learner (each the mean over its episodes); per variant the mean and min-max over seeds"
             + ("; mean and interquartile mean (IQM) with 95% stratified-bootstrap confidence intervals (rliable, "
                f"{stats.BOOTSTRAP_REPS} resamples): with a handful of seeds these intervals are wide, and two "
                "variants whose intervals overlap are not told apart" if with_stats else
                "; `pip install -e \".[stats]\"` adds rliable's confidence intervals and probabilities of improvement")
             + ". Wall time: the time each run's recordings span.", ""]
    head = "| env | variant | seeds | final env steps | final return mean | min | max |"
    rule = "|---|---|---|---|---|---|---|"
    if with_stats:
        head, rule = head + " mean [95% CI] | IQM [95% CI] |", rule + "---|---|"
    lines += [head + " wall time per run |", rule + "---|"]
    for s in summaries:
        walls = ", ".join(format_s(w) for w in s.wall_s)
        cis = f" {s.stats.mean} | {s.stats.iqm} |" if with_stats else ""
        lines.append(f"| {s.env_id} | {s.variant} | {s.runs} | {s.final_step:,} | {s.mean:.1f} | {s.low:.1f} | "
                     f"{s.high:.1f} |{cis} {walls} |")
    if better:
        lines += ["", "Probability of improvement P(X > Y) over seeds (Mann-Whitney), with its 95% CI:", "",
                  "| env | X | Y | P(X > Y) [95% CI] |", "|---|---|---|---|"]
        for (env_id, x, y), p in sorted(better.items()):
            lines.append(f"| {env_id} | {x} | {y} | {p.point:.2f} [{p.low:.2f}, {p.high:.2f}] |")
        lines += ["", "![probability of improvement](improvement.png)"]
    lines += ["", "| run | variant | seed | final env steps | final return | wall time | files | code |",
              "|---|---|---|---|---|---|---|---|"]
    for r in results:
        final = r.final
        code = "-" if not r.codes else (r.codes[0] if len(r.codes) == 1 else "mixed: " + ", ".join(r.codes))
        code += "" if r.finished else " (in progress: not in the variant table)"
        lines.append(f"| {r.run} | {r.variant} | {r.seed} | {f'{final.env_steps:,}' if final else '-'} | "
                     f"{f'{r.final_return:.1f}' if final else '-'} | {format_s(r.wall_s)} | {len(r.files)} | {code} |")
    if figure is not None:
        lines += ["", f"![learning curves]({os.path.relpath(figure, dest)})"]
    return "\n".join(lines) + "\n"
