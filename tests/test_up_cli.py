"""`spf up` as a user meets it at its edges, as real subprocesses: Ctrl-C mid-run, a run id used twice,
a `--listen` port something else holds."""
from __future__ import annotations

import hashlib
import signal
import socket
import subprocess
import sys
import time

import pytest

from services.exit_codes import ExitCode
from tests.test_up_supervision import SpfUp

SPF = [sys.executable, "-m", "services.cli"]


def spf(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*SPF, *args], capture_output=True, text=True, timeout=timeout)


def digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory):
    """A run stopped by Ctrl-C once its learner has begun: (SpfUp, exit status)."""
    up = SpfUp(tmp_path_factory.mktemp("up"), "cut", 100_000, 1, "--checkpoint-every", "50")
    up.wait_line("join: ")
    learner_log = up.base / "logs" / "learner.log"

    def learner_text() -> str:
        return learner_log.read_text() if learner_log.exists() else ""

    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and "learner: run cut" not in learner_text():
        time.sleep(0.2)
    up.proc.send_signal(signal.SIGINT)
    return up, up.finish(timeout=120)


@pytest.mark.slow
def test_ctrl_c_on_up_exits_130_saying_interrupted_and_how_to_resume(interrupted):
    up, rc = interrupted
    assert rc == ExitCode.INTERRUPTED == 130, up.report
    line = next(l for l in up.lines if l.startswith("interrupted at "))
    assert line.endswith("--resume") and "--run-id cut" in line and "spf up" in line, line
    assert (up.base / "checkpoints" / "latest.pt").exists()  # what --resume continues from


@pytest.mark.slow
def test_a_used_run_id_without_resume_is_refused_and_its_checkpoint_kept(interrupted):
    up, _ = interrupted
    ckpt = up.base / "checkpoints" / "latest.pt"
    before, recordings = digest(ckpt), sorted(up.base.glob("*.mcap"))
    out = spf("up", "--env", "Pendulum-v1", "--run-id", "cut", "--out", str(up.run_dir), "--steps", "400")
    assert out.returncode == ExitCode.BAD_CONFIG, out.stdout + out.stderr
    assert "--resume" in out.stderr and "new --run-id" in out.stderr and "Traceback" not in out.stderr, out.stderr
    assert digest(ckpt) == before and sorted(up.base.glob("*.mcap")) == recordings


def test_a_busy_listen_port_exits_3_naming_it_and_leaves_no_run_folder(tmp_path):
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        out = spf("up", "--env", "Pendulum-v1", "--run-id", "busy", "--out", str(tmp_path), "--steps", "400",
                  "--listen", f"tcp/127.0.0.1:{port}")
    assert out.returncode == ExitCode.BUS_UNREACHABLE == 3, out.stdout + out.stderr
    assert f"--listen tcp/127.0.0.1:{port}" in out.stderr and "Traceback" not in out.stderr + out.stdout
    assert not (tmp_path / "busy").exists()

