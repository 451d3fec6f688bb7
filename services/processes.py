"""How spf starts its child processes: in a session of their own, at a niceness, tied to their parent.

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
import sys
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
