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
from services.settings import ServiceConfig
from services.signals import stop_on_signals

from .export import tensorboard_writer, write_rows
from .scalars import GlobalSteps, row_of

log = logging.getLogger("spf.tensorboard")

ROLE = "tensorboard"


def run_tensorboard_writer(cfg: ServiceConfig, logdir: str) -> int:
    """Write the run's scalars to ``logdir`` until the stop message (or SIGINT/SIGTERM); 0 when done."""
    stop = threading.Event()
    stop_on_signals(stop.set)
    run = cfg.run_id
    inbox: queue.Queue = queue.Queue()
    rejects = refusals.RejectCounter(log)

    def on_data(key: str, payload: bytes) -> None:  # Zenoh's thread: stamp and enqueue only
        inbox.put((key, payload, time.time()))

    def on_control(key: str, payload: bytes) -> None:
        msg = rejects.decode(key, payload, messages.Control, run)
        if msg is not None and msg.command == "stop":
            stop.set()

    writer = tensorboard_writer(logdir)
    steps = GlobalSteps()
    written = 0
    session = bus.open_session(cfg.bus)
    try:
        subs = [bus.subscribe(session, key, on_data)
                for key in (keys.metrics_wildcard(run), keys.episodes_wildcard(run), keys.eval_key(run))]
        subs.append(bus.subscribe(session, keys.control_key(run), on_control))
        token = bus.declare_alive(session, keys.alive_key(run, ROLE, "0"))
        log.info("tensorboard: run %s -> %s", run, logdir)

        def drain(timeout: float) -> int:
            n = 0
            try:
                key, payload, wall = inbox.get(timeout=timeout)
                while True:
                    msg = rejects.decode(key, payload, codec.message_type_for_key(key), run)
                    row = row_of(key, msg, steps, wall) if msg is not None else None
                    if row is not None:
                        n += write_rows(writer, [row])
                    key, payload, wall = inbox.get_nowait()
            except queue.Empty:
                return n

        while not stop.is_set():
            written += drain(0.5)
        time.sleep(0.5)  # messages published just before the stop are still in flight
        written += drain(0.0)
        token.undeclare()
        for sub in subs:
            sub.undeclare()
    finally:
        writer.close()
        session.close()
    log.info("tensorboard: %s closed, %d scalars", logdir, written)
    return 0
