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

This module supervises the runs. What runs (spec, run ids, recipes) is `sweep_plan`, the live table
`sweep_progress`, `spf sweep status` `sweep_status`, and the report, made from the recordings alone,
`sweep_report`.
"""
from __future__ import annotations

import json
import re
import signal
import subprocess
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from rich.console import Console
from rich.live import Live

from services.experiments.code_identity import code_identity, describe, record_code, same_code
from services.experiments.sweep_plan import (DONE_MARKER, SPEC_FILE, PlannedRun, SweepSpec, plan, run_state,
                                             validate, write_recipe)
from services.experiments.sweep_progress import (PLAIN_PROGRESS_EVERY_S, PROGRESS_EVERY_S, RunProgress, SweepBoard,
                                                 progress_line, write_progress)
from services.launcher import format_duration, free_port, last_error_line, wait_port
from services.processes import start_child, stop_child
from services.protocol import bus, keys
from services.signals import stop_on_signals


class CodeChanged(ValueError):
    """Resuming a sweep with code other than the code its runs started with."""


def up_command(spec: SweepSpec, recipe_file: Path, out: Path, router: str, resume: bool) -> list[str]:
    """The `spf` arguments of one run: its recipe file, and where and how it runs."""
    cmd = ["up", "--config", str(recipe_file), "--actors", str(spec.actors), "--out", str(out), "--router", router]
    if resume:
        cmd.append("--resume")
    if spec.tensorboard:
        cmd += ["--tensorboard", spec.tensorboard]
    return cmd


@dataclass
class Running:
    run: PlannedRun
    proc: subprocess.Popen
    log_path: Path
    started: float


class Sweep:
    """One sweep's supervisor: its router, its runs `parallel` at a time, their ends (done, stopped, failed)."""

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
                subs = [bus.ZenohTransport(session).subscribe(key, board.on_message)
                        for key in (keys.any_run_key("metrics", keys.LEARNER_SERVICE), keys.any_run_key("eval"))]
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
        recipe = write_recipe(folder, self.spec, run)
        command = up_command(self.spec, recipe, self.out, router, resume=state == "resume")
        proc = start_child(f"{run.run_id} ({state})", command, log_path, nice=self.spec.nice,
                           on_parent_death=signal.SIGINT)  # SIGINT: a clean stop, it checkpoints
        progress.status, progress.note = "starting", "resumed" if state == "resume" else ""
        self.console.print(f"{'resume' if state == 'resume' else 'start'} {run.run_id}", soft_wrap=True)
        return Running(run, proc, log_path, time.monotonic())

    def finish(self, running: Running, progress: RunProgress) -> None:
        code = running.proc.returncode
        progress.wall_s += time.monotonic() - running.started
        run_id = running.run.run_id
        if code == 0 and not self.stopping:
            (self.out / run_id / DONE_MARKER).write_text(json.dumps(
                {"run": run_id, "exit": 0, "finished_unix_s": time.time()}, indent=1))
            progress.status, progress.env_steps = "done", progress.total
            self.console.print(f"done {run_id} in {format_duration(progress.wall_s)}", soft_wrap=True)
        elif self.stopping:
            progress.status = "stopped"
            resumes = ("resumes from its checkpoint" if run_state(self.out, run_id) == "resume"
                       else "had no checkpoint yet: starts afresh")
            self.console.print(f"stopped {run_id} ({resumes} next time)", soft_wrap=True)
        else:
            reason = up_failure_line(running.log_path)
            self.failed[run_id] = reason
            progress.status, progress.note = "failed", f"exit {code}"
            self.console.print(f"[red]failed {run_id} (exit {code}): {reason}; log {running.log_path}", soft_wrap=True)
        write_progress(self.out / run_id, progress)  # with its end: `spf sweep status` must not show it running


def up_failure_line(log_path: Path) -> str:
    """What `spf up` said about a failed service (``learner exited 1: ...``), else the last error line."""
    try:
        lines = log_path.read_text(errors="replace").splitlines()
    except OSError:
        return f"(see {log_path})"
    said = [line.strip() for line in lines if re.match(r"^\s*[\w-]+ exited -?\d+: ", line)]
    return said[-1] if said else last_error_line(log_path)
