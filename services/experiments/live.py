"""The live TensorBoard writer of `spf up --tensorboard DIR`: a bus subscriber process, like the recorder.

It subscribes to the run's metrics, episodes and eval streams, turns each message into the same rows as
`spf export tensorboard` (``scalars.row_of``) and writes them to ``<logdir>`` (event files flushed every few
seconds), until the run's stop message. The learner knows nothing of it: TensorBoard costs the training
loop nothing.
"""
from __future__ import annotations

import logging
import queue
import threading
import time

from services.protocol import bus, codec, keys, messages, refusals
from services.protocol.transport import Transport
from services.settings import ServiceConfig
from services.signals import stop_on_signals

from .export import tensorboard_writer, write_rows
from .scalars import GlobalSteps, row_of

log = logging.getLogger("spf.tensorboard")

ROLE = "tensorboard"


class LiveScalars:
    """One run's scalars on their way to TensorBoard: Zenoh's threads only stamp and enqueue messages, the
    main thread decodes them and writes their rows."""

    def __init__(self, run: str, writer, stop: threading.Event) -> None:
        self.run, self.writer, self.stop = run, writer, stop
        self.inbox: queue.Queue = queue.Queue()
        self.rejects = refusals.RejectCounter(log)
        self.steps = GlobalSteps()

    def on_data(self, key: str, payload: bytes) -> None:  # Zenoh's thread: stamp and enqueue only
        self.inbox.put((key, payload, time.time()))

    def on_control(self, key: str, payload: bytes) -> None:
        msg = self.rejects.decode(key, payload, messages.Control, self.run)
        if msg is not None and msg.command == "stop":
            self.stop.set()

    def drain(self, timeout: float) -> int:
        """Write every queued message's row, waiting up to ``timeout`` for the first; returns the scalars written."""
        n = 0
        try:
            key, payload, wall = self.inbox.get(timeout=timeout)
            while True:
                msg = self.rejects.decode(key, payload, codec.message_type_for_key(key), self.run)
                row = row_of(key, msg, self.steps, wall) if msg is not None else None
                if row is not None:
                    n += write_rows(self.writer, [row])
                key, payload, wall = self.inbox.get_nowait()
        except queue.Empty:
            return n

    def write_until_stop(self) -> int:
        """Write rows as they come until the stop; returns the scalars written."""
        written = 0
        while not self.stop.is_set():
            written += self.drain(0.5)
        time.sleep(0.5)  # messages published just before the stop are still in flight
        return written + self.drain(0.0)


def join_run(transport: Transport, scalars: LiveScalars) -> list:
    """Subscribe to the run's metrics, episodes, eval and control, and declare the writer alive (what `spf up`
    waits for); returns what to undeclare at the end, the liveliness token first."""
    run = scalars.run
    subs = [transport.subscribe(key, scalars.on_data)
            for key in (keys.metrics_wildcard(run), keys.episodes_wildcard(run), keys.eval_key(run))]
    subs.append(transport.subscribe(keys.control_key(run), scalars.on_control))
    token = transport.declare_alive(keys.alive_key(run, ROLE, "0"))
    return [token, *subs]


def run_tensorboard_writer(cfg: ServiceConfig, logdir: str) -> int:
    """Write the run's scalars to ``logdir`` until the stop message (or SIGINT/SIGTERM); 0 when done."""
    stop = threading.Event()
    stop_on_signals(stop.set)
    scalars = LiveScalars(cfg.run_id, tensorboard_writer(logdir), stop)
    session = bus.open_session(cfg.bus)
    try:
        declared = join_run(bus.ZenohTransport(session), scalars)
        log.info("tensorboard: run %s -> %s", cfg.run_id, logdir)
        written = scalars.write_until_stop()
        for declaration in declared:
            declaration.undeclare()
    finally:
        scalars.writer.close()
        session.close()
    log.info("tensorboard: %s closed, %d scalars", logdir, written)
    return 0
