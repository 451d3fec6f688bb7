"""`spf up`: the whole topology on one machine, as local processes.

    router (Zenoh, loopback) <- recorder, learner, N actors (client mode), like docker compose

Each service is a real subprocess running the CLI's own subcommand with one shared config file
(written to <run_dir>/service.json). The launcher watches the bus for a live display, stops
everything when the learner finishes (or on Ctrl-C), and exits non-zero if any service failed.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console
from rich.live import Live
from rich.table import Table

from services.protocol import bus, wire
from services.settings import ServiceConfig


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.1)
    return False


@dataclass
class Service:
    name: str
    proc: subprocess.Popen
    log_path: Path


def spf_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *args]


def start(name: str, args: list[str], log_dir: Path) -> Service:
    log_path = log_dir / f"{name}.log"
    log = open(log_path, "wb")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(spf_command(*args), stdout=log, stderr=subprocess.STDOUT, env=env,
                            start_new_session=True)  # Ctrl-C reaches the launcher only; it stops the rest in order
    return Service(name, proc, log_path)


@dataclass
class Dashboard:
    """What the live display shows, fed by the bus."""

    learner: dict = field(default_factory=dict)
    actors: dict = field(default_factory=dict)
    episodes: dict = field(default_factory=dict)
    eval_return: float | None = None
    eval_steps: int = 0

    def on_message(self, key: str, payload: bytes) -> None:
        _, stream, who = wire.parse_key(key)
        try:
            if stream == "metrics":
                values = wire.decode(payload, wire.Metrics, None).values
                (self.learner.update(values) if who == "learner" else self.actors.setdefault(who, {}).update(values))
            elif stream == "episodes":
                self.episodes.pop(who, None)  # re-inserted last: the newest episode comes last
                self.episodes[who] = wire.decode(payload, wire.Episode, None).ret
            elif stream == "eval":
                msg = wire.decode(payload, wire.Eval, None)
                self.eval_return, self.eval_steps = sum(msg.returns) / len(msg.returns), msg.env_steps
        except wire.WireError:
            pass  # the services count bad messages; the display just skips them

    def latest_episode(self, actor: str) -> float | None:
        """The last episode of an actor's envs (streams `<actor>` or `<actor>-<k>`)."""
        returns = [r for who, r in self.episodes.items() if who == actor or who.startswith(f"{actor}-")]
        return returns[-1] if returns else None

    def table(self, total_steps: int, services: list[Service]) -> Table:
        t = Table(title="spf up", show_header=False, expand=False)
        L = self.learner
        t.add_row("env steps", f"{int(L.get('env_steps', 0)):,} / {total_steps:,}")
        t.add_row("updates", f"{int(L.get('rl_updates', 0)):,}  ({L.get('updates_per_s', 0):.1f}/s)")
        t.add_row("policy version", str(int(L.get("policy_version", 0))))
        t.add_row("eval return", "-" if self.eval_return is None else f"{self.eval_return:.1f} @ {self.eval_steps:,}")
        for actor, values in sorted(self.actors.items()):
            ep = self.latest_episode(actor.removeprefix("actor-"))
            t.add_row(actor, f"{values.get('steps_per_s', 0):.0f} steps/s  v{int(values.get('policy_version', -1))}"
                             f"  last episode {'-' if ep is None else f'{ep:.1f}'}")
        t.add_row("services", "  ".join(f"{s.name}:{'up' if s.proc.poll() is None else s.proc.returncode}"
                                        for s in services))
        return t


class Topology:
    def __init__(self, cfg: ServiceConfig, actors: int, run_dir: Path, console: Console):
        self.cfg, self.n_actors, self.run_dir, self.console = cfg, actors, run_dir, console
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.services: list[Service] = []
        self.dashboard = Dashboard()
        self.interrupted = False

    def write_config(self) -> Path:
        cfg = self.cfg.model_copy(deep=True)
        cfg.bus = cfg.bus.model_copy(update={"mode": "client", "connect": [self.endpoint], "listen": []})
        path = self.run_dir / "service.json"
        path.write_text(json.dumps(cfg.model_dump(mode="json", exclude_defaults=False), indent=1))
        return path

    def run(self) -> int:
        logs = self.run_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        config = str(self.write_config())
        router = start("router", ["router", "--listen", self.endpoint], logs)
        self.services.append(router)
        if not wait_port(self.port, 30):
            self.console.print(f"[red]router did not start; see {router.log_path}")
            return self.shutdown(failed=True)
        session = bus.open_session(self.cfg.bus.model_copy(update={"mode": "client", "connect": [self.endpoint], "listen": []}))
        try:
            return self._run(session, config, logs)
        finally:
            session.close()

    def _run(self, session, config: str, logs: Path) -> int:
        run = self.cfg.run_id
        up: set[str] = set()
        watcher = bus.watch_alive(session, wire.alive_wildcard(run), lambda key, alive: (up.add if alive else up.discard)(key))
        subs = [bus.subscribe(session, key, self.dashboard.on_message)
                for key in (wire.metrics_wildcard(run), wire.episodes_wildcard(run), wire.eval_key(run))]
        self.services.append(start("recorder", ["recorder", "--config", config], logs))
        if not self.wait_alive(up, wire.alive_key(run, "recorder", "0"), 60):
            self.console.print("[red]recorder did not come up; see its log")
            return self.shutdown(failed=True)
        learner = start("learner", ["learner", "--config", config], logs)
        self.services.append(learner)
        for i in range(self.n_actors):
            self.services.append(start(f"actor-{i}", ["actor", "--config", config, "--id", str(i)], logs))
        previous = signal.signal(signal.SIGINT, self.on_interrupt)
        total = self.cfg.agent.resolve().train.total_steps
        failed = False
        try:
            with Live(self.dashboard.table(total, self.services), console=self.console, refresh_per_second=2) as live:
                while learner.proc.poll() is None:
                    time.sleep(0.5)
                    live.update(self.dashboard.table(total, self.services))
                    # A failed recorder or actor is reported at the end, but training goes on without it;
                    # with no actor or no router left it cannot, so everything stops.
                    actors = [s for s in self.services if s.name.startswith("actor-")]
                    router_down = self.services[0].proc.poll() is not None
                    if router_down or all(s.proc.poll() not in (None, 0) for s in actors):
                        failed = True
                        break
                live.update(self.dashboard.table(total, self.services))
        finally:
            signal.signal(signal.SIGINT, previous)
            watcher.undeclare()
            for sub in subs:
                sub.undeclare()
        return self.shutdown(failed=failed)

    def wait_alive(self, up: set[str], key: str, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if key in up:
                return True
            if any(s.proc.poll() is not None for s in self.services):
                return False
            time.sleep(0.1)
        return False

    def on_interrupt(self, *_: object) -> None:
        self.interrupted = True
        for s in self.services:
            if s.name == "learner" and s.proc.poll() is None:
                s.proc.send_signal(signal.SIGINT)  # the learner checkpoints and tells everyone to stop

    def shutdown(self, failed: bool) -> int:
        """Learner, actors and recorder exit on the learner's stop message; the router goes last."""
        router = [s for s in self.services if s.name == "router"]
        others = [s for s in self.services if s.name != "router"]
        if failed:
            for s in others:
                if s.proc.poll() is None:
                    s.proc.send_signal(signal.SIGINT)
        for s in others:
            self.stop(s, grace=60)
        bad = {s.name: s.proc.returncode for s in others if s.proc.returncode != 0}
        for s in router:
            if s.proc.poll() is not None:
                bad["router"] = s.proc.returncode  # it died before we stopped it
            self.stop(s, grace=0)
        if bad or failed:
            self.console.print(f"[red]services failed: {bad}; logs in {self.run_dir / 'logs'}")
            return 1
        return 0

    @staticmethod
    def stop(s: Service, grace: float) -> None:
        """Wait `grace` seconds for a clean exit, then SIGTERM, then SIGKILL."""
        try:
            s.proc.wait(timeout=grace) if grace else s.proc.send_signal(signal.SIGTERM)
            s.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            s.proc.send_signal(signal.SIGTERM)
            try:
                s.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                s.proc.kill()
                s.proc.wait()


def default_run_id() -> str:
    return time.strftime("run-%Y%m%d-%H%M%S", time.gmtime())


def place_run(cfg: ServiceConfig, run_dir: Path) -> Path:
    """Where `spf up` keeps a run: <run_dir>/<run id>/ (logs/, the MCAP files, checkpoints/).

    A run id not set by flag, file or environment becomes a fresh time-stamped one.
    """
    if "run_id" not in cfg.model_fields_set:
        cfg.run_id = default_run_id()
    base = run_dir / cfg.run_id
    cfg.learner.checkpoint_dir = str(base / "checkpoints")
    cfg.recorder.log_dir = str(base)
    base.mkdir(parents=True, exist_ok=True)
    return base
