"""`spf up`: the whole topology on one machine, as local processes.

    router (Zenoh, loopback) <- recorder, learner, N actors (client mode), like docker compose

Each service is a real subprocess running the CLI's own subcommand with one shared config file
(written to <run_dir>/service.json). The launcher watches the bus for a live display, stops
everything when the learner finishes (or on Ctrl-C), and supervises: an actor or the recorder that
dies is restarted (same id, so the learner continues its seqs and steps) after a back-off that
doubles per restart, at most `MAX_RESTARTS` times; then it is marked dead. It exits 0 when the
learner reached its step budget, whatever was restarted (and says what), else non-zero.

It always prints its router endpoint and the one `spf actor` command that joins the run from
another process or, with `--listen tcp/0.0.0.0:PORT`, another machine.
"""
from __future__ import annotations

import enum
import json
import os
import re
import shlex
import signal
import socket
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console
from rich.live import Live
from rich.table import Table

from spf_core.config import deep_merge
from spf_core.cores import available_cores
from services.processes import start_child, stop_child
from services.protocol import bus, codec, errors, keys, messages
from services.protocol.transport import Transport
from services.settings import ServiceConfig
from services.signals import stop_on_signals


def endpoint_reachable(endpoint: str, timeout: float = 1.0) -> bool:
    """Whether a ``tcp/<host>:<port>`` endpoint accepts a connection (other kinds: assumed so)."""
    kind, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if kind != "tcp" or not port.isdigit():
        return True
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            return True
    except OSError:
        return False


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


MAX_RESTARTS = 5
RESTART_BACKOFF_S = 1.0  # doubled per restart of the same service, at most RESTART_BACKOFF_MAX_S
RESTART_BACKOFF_MAX_S = 30.0


class Role(enum.Enum):
    """What a supervised process is: it decides restarts, the stop order and what a death means."""

    ROUTER = "router"
    RECORDER = "recorder"
    TENSORBOARD = "tensorboard"
    LEARNER = "learner"
    ACTOR = "actor"

    @property
    def restarts(self) -> bool:
        """Actors and the recorder come back after a crash (a new file for the recorder); the rest do not."""
        return self in (Role.ACTOR, Role.RECORDER)


@dataclass
class Service:
    name: str
    role: Role
    proc: subprocess.Popen
    log_path: Path
    args: list[str] = field(default_factory=list)
    restarts: int = 0
    restart_at: float | None = None  # monotonic time of the pending restart
    dead: bool = False  # died once more than MAX_RESTARTS allow
    exits: list[int] = field(default_factory=list)  # the return codes of the processes that died

    @property
    def up(self) -> bool:
        return self.proc.poll() is None

    def state(self) -> str:
        if self.dead:
            return f"DEAD ({self.proc.returncode})"
        if self.up:
            return "up" + (f" (restarts {self.restarts})" if self.restarts else "")
        if self.restart_at is not None:
            return f"restarting ({self.proc.returncode})"
        return str(self.proc.returncode)


PROGRESS_WINDOW_S = 30.0  # the rate and ETA are over this much of the past
PLAIN_PROGRESS_EVERY_S = 30.0  # without a terminal: one progress line this often


def format_duration(seconds: float | None) -> str:
    """``3h26m`` / ``4m05s`` / ``12s``; ``-`` when unknown."""
    if seconds is None:
        return "-"
    seconds = int(seconds)
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m" if seconds >= 3600 else (
        f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s")


def start(role: Role, args: list[str], log_dir: Path, name: str | None = None) -> Service:
    """Start one service (named after its role unless ``name`` says otherwise), its output appended to
    ``<log_dir>/<name>.log``."""
    name = name or role.value
    log_path = log_dir / f"{name}.log"
    return Service(name, role, start_child(name, args, log_path), log_path, args)


def supervise(s: Service, now: float, log_dir: Path) -> str | None:
    """Restart ``s`` if it died (not a clean exit 0), after its back-off; returns what happened, if anything."""
    if s.dead or s.up:
        return None
    if s.restart_at is None:
        if s.proc.returncode == 0:
            return None  # it left cleanly (the run's stop): nothing to restart
        s.exits.append(s.proc.returncode)
        if s.restarts >= MAX_RESTARTS:
            s.dead = True
            return f"{s.name} died ({s.proc.returncode}) after {s.restarts} restarts: dead"
        s.restart_at = now + min(RESTART_BACKOFF_S * 2 ** s.restarts, RESTART_BACKOFF_MAX_S)
        return f"{s.name} died ({s.proc.returncode}); restarting in {s.restart_at - now:.0f} s"
    if now >= s.restart_at:
        s.proc = start(s.role, s.args, log_dir, name=s.name).proc
        s.restarts += 1
        s.restart_at = None
        return f"{s.name} restarted ({s.restarts} of at most {MAX_RESTARTS})"
    return None


def join_command(cfg: ServiceConfig, endpoint: str, actor_id: str) -> str:
    """The one `spf actor` command that joins this run at ``endpoint`` with the run's recipe."""
    a = cfg.agent
    args = ["spf", "actor", "--run-id", cfg.run_id, "--mode", "client", "--connect", endpoint, "--env", a.env,
            "--algo", a.algo, "--aux", a.aux, "--preset", a.preset, "--seed", str(a.seed)]
    if a.steps is not None:
        args += ["--steps", str(a.steps)]
    for ablation in a.ablations:
        args += ["--ablation", ablation]
    for path, value in _flatten(a.overrides):
        args += ["--set", f"{path}={json.dumps(value)}"]
    return shlex.join([*args, "--id", actor_id])


def _flatten(tree: dict, prefix: str = "") -> list[tuple[str, object]]:
    out: list[tuple[str, object]] = []
    for key, value in tree.items():
        path = f"{prefix}{key}"
        out += _flatten(value, path + ".") if isinstance(value, dict) and value else [(path, value)]
    return out


def advertised_endpoint(listen: str) -> str:
    """What another machine connects to: a wildcard listen address becomes this host's name."""
    protocol, _, address = listen.partition("/")
    host, _, port = address.rpartition(":")
    if host in ("0.0.0.0", "[::]", "::"):
        host = socket.gethostname()
    return f"{protocol}/{host}:{port}"


@dataclass
class Dashboard:
    """What the live display shows, fed by the bus."""

    learner: dict = field(default_factory=dict)
    actors: dict = field(default_factory=dict)
    episodes: dict = field(default_factory=dict)
    eval_return: float | None = None
    eval_steps: int = 0
    eval_version: int = 0
    samples: list = field(default_factory=list)  # (monotonic s, env steps) of the last PROGRESS_WINDOW_S

    def on_message(self, key: str, payload: bytes) -> None:
        try:
            _, stream, who = keys.parse_key(key)
            if stream == "metrics":
                values = codec.decode(payload, messages.Metrics, None).values
                shown = self.learner if who == keys.LEARNER_SERVICE else self.actors.setdefault(who, {})
                shown.update(values)
            elif stream == "episodes":
                self.episodes[who] = codec.decode(payload, messages.Episode, None).ret
            elif stream == "eval":
                msg = codec.decode(payload, messages.Eval, None)
                self.eval_return, self.eval_steps = sum(msg.returns) / len(msg.returns), msg.env_steps
                self.eval_version = msg.policy_version
        except errors.WireError:
            pass  # the services count bad messages; the display just skips them

    def last_episode(self, actor_id: str) -> float | None:
        """The return of an episode this actor finished lately, on any of its envs (streams <id>-<k>)."""
        rets = [r for who, r in self.episodes.items() if who == actor_id or who.startswith(actor_id + "-")]
        return rets[-1] if rets else None

    def record_rate(self) -> None:
        """Remember (time, env steps) for the rate and ETA (a window of the last PROGRESS_WINDOW_S)."""
        now, steps = time.monotonic(), int(self.learner.get("env_steps", 0))
        self.samples.append((now, steps))
        while len(self.samples) > 2 and now - self.samples[0][0] > PROGRESS_WINDOW_S:
            self.samples.pop(0)

    def steps_per_s(self) -> float | None:
        if len(self.samples) < 2 or self.samples[-1][0] - self.samples[0][0] < 1.0:
            return None
        (t0, s0), (t1, s1) = self.samples[0], self.samples[-1]
        return (s1 - s0) / (t1 - t0)

    def progress_line(self, total_steps: int) -> str:
        """``env steps 12,000/200,000 (6.0%)  15.2 steps/s  15.1 updates/s  eval 312.4 @ 10,000  ETA 3h26m``."""
        steps, rate = int(self.learner.get("env_steps", 0)), self.steps_per_s()
        eta = (total_steps - steps) / rate if rate else None
        evaluation = "-" if self.eval_return is None else f"{self.eval_return:.1f} @ {self.eval_steps:,}"
        rate_text = "-" if rate is None else f"{rate:.1f}"
        return (f"env steps {steps:,}/{total_steps:,} ({100 * steps / max(total_steps, 1):.1f}%)  "
                f"{rate_text} steps/s  {self.learner.get('updates_per_s', 0):.1f} updates/s  "
                f"eval {evaluation}  ETA {format_duration(eta)}"
                + (f"  STALLED {self.learner['stalled_s']:.0f} s" if self.learner.get("stalled_s", 0) > 0 else ""))

    def table(self, total_steps: int, services: list[Service]) -> Table:
        t = Table(title="spf up", show_header=False, expand=False)
        L = self.learner
        steps, rate = int(L.get("env_steps", 0)), self.steps_per_s()
        t.add_row("env steps", f"{steps:,} / {total_steps:,} ({100 * steps / max(total_steps, 1):.0f}%)  ETA "
                               f"{format_duration((total_steps - steps) / rate if rate else None)}")
        t.add_row("updates", f"{int(L.get('rl_updates', 0)):,}  ({L.get('updates_per_s', 0):.1f}/s)")
        t.add_row("policy version", str(int(L.get("policy_version", 0))))
        if L.get("stalled_s", 0) > 0:  # the learner says it has accepted no batch for that long (its log has the books)
            t.add_row("STALLED", f"no batch accepted for {L['stalled_s']:.0f} s: see the learner's log for its books")
        t.add_row("eval return", "-" if self.eval_return is None else f"{self.eval_return:.1f} @ {self.eval_steps:,} "
                                                                      f"(v{self.eval_version})")
        if "future_cos_edge" in L:  # is SPF learning the future, or only satisfying its loss?
            t.add_row("spf vs future", f"row cosine edge {L['future_cos_edge']:.2f} mid {L['future_cos_mid']:.2f}  "
                                       f"|pred|/|true| {L['future_mag_ratio']:.2f}  loss {L.get('aux_loss', 0):.3f}")
        elif "future_needs_steps" in L:
            fits = f"; aux.gamma {L['future_fits_gamma']:g} would fit" if "future_fits_gamma" in L else ""
            t.add_row("spf vs future", f"not measured: no episode long enough (needs {int(L['future_needs_steps'])} "
                                       f"steps after a state, longest {int(L['future_longest_episode'])}{fits})")
        by_name = {s.name: s for s in services}
        for actor, values in sorted(self.actors.items()):
            ep = self.last_episode(keys.actor_of_service(actor) or actor)
            service = by_name.get(actor)
            if service is not None and not service.up:  # its last metrics are stale: say so instead
                t.add_row(actor, service.state())
                continue
            t.add_row(actor, f"{values.get('steps_per_s', 0):.0f} steps/s  v{int(values.get('policy_version', -1))}"
                             f"  last episode {'-' if ep is None else f'{ep:.1f}'}")
        t.add_row("services", "  ".join(f"{s.name}:{s.state()}" for s in services))
        return t


class Topology:
    """``router``: join that running router instead of starting one; ``listen``: the endpoint of the router it
    starts (default a free loopback port); ``tensorboard``: also run the live TensorBoard writer (a bus
    subscriber like the recorder) into ``<tensorboard>/<run>/``."""

    def __init__(self, cfg: ServiceConfig, actors: int, run_dir: Path, console: Console, router: str | None = None,
                 tensorboard: str | None = None, listen: str | None = None):
        self.cfg, self.n_actors, self.run_dir, self.console = cfg, actors, run_dir, console
        self.shared_router, self.tensorboard = router, tensorboard
        if router:
            self.port, self.listen = None, router
        elif listen:
            self.port, self.listen = int(listen.rpartition(":")[2]), listen
        else:
            self.port = free_port()
            self.listen = f"tcp/127.0.0.1:{self.port}"
        self.endpoint = router or f"tcp/127.0.0.1:{self.port}"  # what the local services connect to
        self.budget_reached = False
        self.services: list[Service] = []
        self.dashboard = Dashboard()
        self.interrupted = False

    def write_config(self) -> Path:
        cfg = self.cfg.model_copy(deep=True)
        cfg.bus = cfg.bus.model_copy(update={"mode": "client", "connect": [self.endpoint], "listen": []})
        if cfg.agent.resolve().train.torch_threads == 0:  # auto: the learner leaves a core per actor
            threads = {"train": {"torch_threads": max(1, available_cores() - self.n_actors)}}
            cfg.agent = cfg.agent.model_copy(update={"overrides": deep_merge(cfg.agent.overrides, threads)})
        path = self.run_dir / "service.json"
        path.write_text(json.dumps(cfg.model_dump(mode="json", exclude_defaults=False), indent=1))
        return path

    def run(self) -> int:
        restore_signals = stop_on_signals(self.on_interrupt)  # Ctrl-C or SIGTERM, even while starting: a clean stop
        try:
            return self._start()
        finally:
            restore_signals()

    def _start(self) -> int:
        logs = self.run_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        config = str(self.write_config())
        if self.shared_router is None:
            router = start(Role.ROUTER, ["router", "--listen", self.listen], logs)
            self.services.append(router)
            if not wait_port(self.port, 30):
                self.console.print(f"[red]router did not start; see {router.log_path}")
                return self.shutdown(failed=True)
        advertised = advertised_endpoint(self.listen)
        self.console.print(f"router: {self.listen}", soft_wrap=True, markup=False, highlight=False)
        self.console.print(f"join: {join_command(self.cfg, advertised, 'remote-1')}", soft_wrap=True, markup=False,
                           highlight=False)
        client = self.cfg.bus.model_copy(update={"mode": "client", "connect": [self.endpoint], "listen": []})
        session = bus.open_session(client)
        try:
            return self._run(bus.ZenohTransport(session), config, logs)
        finally:
            session.close()

    def _run(self, transport: Transport, config: str, logs: Path) -> int:
        run = self.cfg.run_id
        up: set[str] = set()
        watcher = transport.watch_alive(keys.alive_wildcard(run),
                                        lambda key, alive: (up.add if alive else up.discard)(key))
        subs = [transport.subscribe(key, self.dashboard.on_message)
                for key in (keys.metrics_wildcard(run), keys.episodes_wildcard(run), keys.eval_key(run))]
        learner = self.start_services(up, config, logs)
        if learner is None:
            return self.shutdown(failed=True)  # (after a Ctrl-C too: SIGINT stops what did start)
        if self.interrupted:
            self.on_interrupt()  # a Ctrl-C while the services started: the learner, started since, stops the run
        try:
            failed = self.supervise_until_done(learner, logs)
            failed = failed or learner.proc.returncode not in (None, 0)  # a dead learner: stop the rest at once
            self.budget_reached = learner.proc.returncode == 0 and not self.interrupted and not failed
        finally:
            watcher.undeclare()
            for sub in subs:
                sub.undeclare()
        return self.shutdown(failed=failed)

    def start_services(self, up: set[str], config: str, logs: Path) -> Service | None:
        """The recorder (and the TensorBoard writer), each waited for so that nothing of the run goes unrecorded,
        then the learner and the actors; returns the learner, or None when a subscriber did not come up."""
        run = self.cfg.run_id
        self.services.append(start(Role.RECORDER, ["recorder", "--config", config], logs))
        if not self.wait_alive(up, keys.alive_key(run, *keys.RECORDER), 60):
            self.console.print("[red]recorder did not come up; see its log")
            return None
        if self.tensorboard:
            self.services.append(start(Role.TENSORBOARD, ["tensorboard-writer", "--config", config, "--out",
                                                       str(Path(self.tensorboard) / run)], logs))
            if not self.wait_alive(up, keys.alive_key(run, *keys.TENSORBOARD_WRITER), 60):
                self.console.print("[red]the TensorBoard writer did not come up; see its log")
                return None
        learner = start(Role.LEARNER, ["learner", "--config", config], logs)
        self.services.append(learner)
        for i in range(self.n_actors):
            self.services.append(start(Role.ACTOR, ["actor", "--config", config, "--id", str(i)], logs,
                                       name=keys.actor_service(str(i))))
        return learner

    def supervise_until_done(self, learner: Service, logs: Path) -> bool:
        """The live display and the restarts until the learner exits; True when training could not go on."""
        total = self.cfg.agent.resolve().train.total_steps
        plain_at, failed = time.monotonic(), False
        with Live(self.dashboard.table(total, self.services), console=self.console, refresh_per_second=2,
                  auto_refresh=self.console.is_terminal) as live:
            while learner.proc.poll() is None:
                try:
                    learner.proc.wait(timeout=0.5)  # the learner's exit ends the wait at once, not at the next tick
                except subprocess.TimeoutExpired:
                    pass
                self.dashboard.record_rate()
                if not self.console.is_terminal and time.monotonic() - plain_at >= PLAIN_PROGRESS_EVERY_S:
                    plain_at = time.monotonic()  # a log file gets a line now and then, not a redrawn table
                    live.console.print(self.dashboard.progress_line(total), soft_wrap=True, markup=False)
                self.restart_crashed(live, logs)
                live.update(self.dashboard.table(total, self.services))
                if self.cannot_go_on():
                    failed = True
                    break
            live.update(self.dashboard.table(total, self.services))
        return failed

    def restart_crashed(self, live: Live, logs: Path) -> None:
        for s in self.services:  # crashed actors and the recorder come back, up to a limit
            if s.role.restarts:
                event = supervise(s, time.monotonic(), logs)
                if event:
                    live.console.print(event)

    def cannot_go_on(self) -> bool:
        """With no actor able to come back, or no router, training cannot go on: everything stops."""
        actors = [s for s in self.services if s.role is Role.ACTOR]
        router_down = any(s.role is Role.ROUTER and s.proc.poll() is not None for s in self.services)
        return router_down or all(s.dead for s in actors)

    def wait_alive(self, up: set[str], key: str, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self.interrupted:
            if key in up:
                return True
            if any(s.proc.poll() is not None for s in self.services):
                return False
            time.sleep(0.1)
        return False

    def on_interrupt(self) -> None:
        self.interrupted = True
        for s in self.services:
            if s.role is Role.LEARNER and s.proc.poll() is None:
                s.proc.send_signal(signal.SIGINT)  # the learner checkpoints and tells everyone to stop

    def shutdown(self, failed: bool) -> int:
        """Learner, actors and recorder exit on the learner's stop message; the router goes last."""
        router = [s for s in self.services if s.role is Role.ROUTER]
        others = [s for s in self.services if s.role is not Role.ROUTER]
        died = [s for s in self.services if s.proc.poll() not in (None, 0)]  # failed by themselves, not stopped by us
        # A shared router that is gone (a sweep that died) carries no stop message: stop the others directly.
        if failed or (self.shared_router is not None and not endpoint_reachable(self.shared_router)):
            for s in others:
                if s.proc.poll() is None:
                    s.proc.send_signal(signal.SIGINT)
        for s in others:
            if s.restart_at is not None or s.dead:
                continue  # died, and its restart was never due: nothing left to stop
            stop_child(s.proc, grace_s=60)
        bad = {s.name: s.proc.returncode for s in others
               if s.proc.returncode != 0 and s.restart_at is None and not s.dead}
        for s in router:
            if s.proc.poll() is not None:
                bad["router"] = s.proc.returncode  # it died before we stopped it
            stop_child(s.proc)
        restarted = {s.name: s.restarts for s in others if s.restarts}
        exits = {s.name: s.exits for s in others if s.exits}
        dead = [s.name for s in others if s.dead]
        self.console.print(f"restarts: {sum(restarted.values())} {restarted or ''}".rstrip()
                           + (f"; exits of the processes that died: {exits}" if exits else "")
                           + (f"; dead: {dead}" if dead else ""), markup=False, highlight=False)
        vital = {s.name for s in self.services if s.role in (Role.LEARNER, Role.ROUTER)}
        if self.budget_reached and not vital & bad.keys():
            if bad:
                self.console.print(f"step budget reached; services that exited non-zero at the end: {bad}",
                                   markup=False)
            return 0
        if bad or failed or dead:
            self.console.print()  # below the live table
            for s in died:
                self.console.print(f"[red]{s.name} exited {s.proc.returncode}: {last_error_line(s.log_path)}",
                                   soft_wrap=True)
            self.console.print(f"[red]services failed: {bad}; logs in {self.run_dir / 'logs'}", soft_wrap=True)
            return 1
        return 0


_EXCEPTION_LINE = re.compile(r"^([A-Za-z_][\w.]*(Error|Exception|Exit|Interrupt|Warning)|spf)\b:")


def last_error_line(log_path: Path, tail_bytes: int = 64 * 1024) -> str:
    """The reason a service died, from its log: the last exception line of a traceback, else the last
    ERROR log line, else the last line; the log's path when it is empty."""
    try:
        with open(log_path, "rb") as f:
            f.seek(max(f.seek(0, os.SEEK_END) - tail_bytes, 0))
            lines = [line.strip() for line in f.read().decode(errors="replace").splitlines() if line.strip()]
    except OSError:
        lines = []
    for pattern in (_EXCEPTION_LINE.match, lambda line: " ERROR " in line):
        found = [line for line in lines if pattern(line)]
        if found:
            return found[-1]
    return lines[-1] if lines else f"(no output; see {log_path})"
