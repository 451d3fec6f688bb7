"""How spf starts and stops its child processes (`spf up`'s services, `spf sweep`'s router and runs):
in a session of their own, at a niceness, tied to their parent, their output appended to a log.

Every service and sweep run is started with ``start_new_session=True`` so a Ctrl-C reaches only the
supervisor, which then stops the rest in order. On Linux with scheduler autogroups
(``/proc/sys/kernel/sched_autogroup_enabled``, the default on desktop kernels) a new session is also a new
*autogroup*, and autogroups share the CPU equally whatever their processes' niceness: a ``nice 19`` sweep in
its own sessions takes half of the cores from the user's shell. So a child started in a new session gives
its autogroup its own niceness (``/proc/self/autogroup``); ``--nice`` then means what it says.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

AUTOGROUP = Path("/proc/self/autogroup")


def spf_command(*args: str) -> list[str]:
    """The command line that runs ``spf <args>`` with this interpreter."""
    return [sys.executable, "-m", "services.cli", *args]


def autogroup_nice(path: Path = AUTOGROUP) -> int | None:
    """This process's autogroup niceness, None where the kernel has no autogroups."""
    try:
        return int(path.read_text().split("nice")[1])
    except (OSError, IndexError, ValueError):
        return None


def give_autogroup_my_niceness(path: Path = AUTOGROUP) -> None:
    """Set this process's autogroup niceness to its own (raising it needs no privilege); nothing elsewhere."""
    try:
        path.write_text(str(os.getpriority(os.PRIO_PROCESS, 0)))
    except OSError:
        pass  # no autogroups (other kernels, or disabled): plain niceness already applies


def die_with_parent(sig: signal.Signals) -> None:
    """Get ``sig`` if the parent dies, even by SIGKILL (Linux's PR_SET_PDEATHSIG; elsewhere nothing)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(sig))  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def child_setup(nice: int = 0, on_parent_death: signal.Signals | None = None):
    """A ``preexec_fn`` for a child started with ``start_new_session=True`` (it runs after the setsid):
    ``nice`` more niceness, the same for its new autogroup, and ``on_parent_death`` if the parent dies."""
    def preexec() -> None:
        if on_parent_death is not None:
            die_with_parent(on_parent_death)
        if nice:
            os.nice(nice)
        give_autogroup_my_niceness()

    return preexec


def start_child(name: str, args: list[str], log_path: Path, *, env: dict[str, str] | None = None, nice: int = 0,
                on_parent_death: signal.Signals | None = None) -> subprocess.Popen:
    """Start ``spf <args>`` in a session of its own (a Ctrl-C reaches only the supervisor, which stops the rest
    in order); its output is appended to ``log_path`` after a line naming the start, so a restart or a resumed
    run keeps what the earlier attempts said. Plain tracebacks, so a death is one line `last_error_line` reads."""
    with open(log_path, "ab") as log:
        log.write(f"==== spf: start {name} {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}\n".encode())
        log.flush()
        child_env = dict(os.environ if env is None else env, PYTHONUNBUFFERED="1", TYPER_STANDARD_TRACEBACK="1")
        return subprocess.Popen(spf_command(*args), stdout=log, stderr=subprocess.STDOUT, env=child_env,
                                start_new_session=True, preexec_fn=child_setup(nice, on_parent_death))


def stop_child(proc: subprocess.Popen, grace_s: float = 0.0, term_s: float = 10.0) -> int:
    """Wait ``grace_s`` for a clean exit (0: none), then SIGTERM and ``term_s``, then SIGKILL; the exit status."""
    try:
        if grace_s:
            return proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        pass
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=term_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()
