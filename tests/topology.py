"""Real service subprocesses for tests: a Python Zenoh router on loopback and `spf` services around it."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from services.launcher import free_port
from services.protocol import bus

__all__ = ["Topology", "free_port", "wait_until"]


def wait_until(condition, timeout: float = 30.0, interval: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(interval)
    return bool(condition())


@dataclass
class Topology:
    """Starts services with a shared environment; `stop()` ends whatever is still running."""

    tmp: Path
    run_id: str
    agent_env: dict[str, str]
    port: int = field(default_factory=free_port)
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def env(self, **extra: str) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("SPF_")}
        env.update(PYTHONUNBUFFERED="1", SPF_RUN_ID=self.run_id, SPF_BUS__MODE="client",
                   SPF_BUS__CONNECT=f'["{self.endpoint}"]', SPF_LEARNER__CHECKPOINT_DIR=str(self.tmp / "ckpt"),
                   SPF_RECORDER__LOG_DIR=str(self.tmp / "logs"))
        env.update(self.agent_env)
        env.update(extra)
        return env

    def start(self, name: str, *args: str, **env: str) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "ab")
        proc = subprocess.Popen([sys.executable, "-m", "services.cli", *args], stdout=log, stderr=subprocess.STDOUT,
                                env=self.env(**env))
        self.procs[name] = proc
        return proc

    def start_router(self) -> subprocess.Popen:
        proc = self.start("router", "router", "--listen", self.endpoint)
        assert wait_until(lambda: _port_open(self.port), 30), self.log("router")
        return proc

    def session(self):
        return bus.open_session(bus.BusConfig(mode="client", connect=[self.endpoint]))

    def log(self, name: str) -> str:
        path = self.tmp / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def wait(self, name: str, timeout: float) -> int:
        return self.procs[name].wait(timeout=timeout)

    def stop(self) -> None:
        for name, proc in reversed(list(self.procs.items())):
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0
