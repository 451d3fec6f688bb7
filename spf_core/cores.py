"""The CPU cores a process may run on. Torch-free, so that `spf up` can count them without loading torch
(which costs it seconds of start-up before the first service starts)."""
from __future__ import annotations

import os


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask; cgroup-pinned containers included)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1
