"""Start spf services as real subprocesses around a Python Zenoh router, for the benchmarks."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from services.protocol import bus
from services.launcher import free_port, wait_port


class BenchTopology:
    def __init__(self, workdir: Path, run_id: str, env: dict[str, str]):
        self.workdir, self.run_id = workdir, run_id
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.base_env = {k: v for k, v in os.environ.items() if not k.startswith("SPF_")}
        self.base_env.update(PYTHONUNBUFFERED="1", SPF_RUN_ID=run_id, SPF_BUS__MODE="client",
                             SPF_BUS__CONNECT=f'["{self.endpoint}"]', SPF_LEARNER__CHECKPOINT_DIR=str(workdir / "ckpt"),
                             SPF_RECORDER__LOG_DIR=str(workdir / "logs"), **env)
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *args: str) -> subprocess.Popen:
        log = open(self.workdir / f"{name}.log", "ab")
        self.procs[name] = subprocess.Popen([sys.executable, "-m", "services.cli", *args], stdout=log,
                                            stderr=subprocess.STDOUT, env=self.base_env)
        return self.procs[name]

    def __enter__(self) -> "BenchTopology":
        self.start("router", "router", "--listen", self.endpoint)
        if not wait_port(self.port, 30):
            raise RuntimeError("router did not start")
        return self

    def session(self):
        return bus.open_session(bus.BusConfig(mode="client", connect=[self.endpoint]))

    def __exit__(self, *exc) -> None:
        for proc in reversed(list(self.procs.values())):
            if proc.poll() is None:
                proc.terminate()
        deadline = time.monotonic() + 20
        for proc in self.procs.values():
            try:
                proc.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                proc.kill()
