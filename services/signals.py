"""The one place services handle SIGINT and SIGTERM (Ctrl-C, `docker stop`): finish cleanly, never mid-write."""
from __future__ import annotations

import signal
import threading
from typing import Callable

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def stop_on_signals(on_stop: Callable[[], None]) -> Callable[[], None]:
    """Call ``on_stop()`` on SIGINT/SIGTERM; return a function that restores the previous handlers.

    Handlers can only be installed from the main thread; elsewhere this does nothing (pass the caller a
    stop event instead).
    """
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = {sig: signal.signal(sig, lambda *_: on_stop()) for sig in STOP_SIGNALS}

    def restore() -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    return restore


def stop_then_interrupt() -> tuple[threading.Event, Callable[[], None]]:
    """An event set by the first SIGINT/SIGTERM (a clean stop); the handlers are then restored, so a second
    Ctrl-C interrupts at once. Returns (event, restore)."""
    stop = threading.Event()

    def on_stop() -> None:
        stop.set()
        restore()

    restore = stop_on_signals(on_stop)
    return stop, restore
