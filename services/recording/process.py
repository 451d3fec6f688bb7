"""The recorder process: one MCAP file per run (per recorder start), until the run's stop message."""
from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

from services.exit_codes import ExitCode
from services.protocol import bus, keys, messages, refusals
from services.settings import ServiceConfig
from services.signals import stop_on_signals

from .writer import Recorder, RecorderError

log = logging.getLogger("spf.recorder")

STOP_GRACE_S = 5.0  # after the stop message, wait this long at most for the other services to leave


def recording_path(log_dir: str, run_id: str) -> Path:
    """<log_dir>/<run>-<UTC time>.mcap: a restarted recorder starts a new file of the same run."""
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    path = Path(log_dir) / f"{run_id}-{stamp}.mcap"
    n = 1
    while path.exists():
        path = Path(log_dir) / f"{run_id}-{stamp}-{n}.mcap"
        n += 1
    return path


def recorded_config(cfg: ServiceConfig) -> dict:
    """The recorder's own config, written only if no learner ever publishes its config (see `Recorder`)."""
    return cfg.recorded()


def run_recorder(cfg: ServiceConfig) -> int:
    """Record the run into a new MCAP file until its stop message (or SIGINT/SIGTERM); an exit code."""
    stop = threading.Event()
    stop_on_signals(stop.set)
    path = recording_path(cfg.recorder.log_dir, cfg.run_id)
    session = bus.open_session(cfg.bus)
    rejects = refusals.RejectCounter(log)
    try:
        recorder = open_recorder(session, cfg, path)
        if recorder is None:
            return ExitCode.RECORDING_UNWRITABLE
        record_until_stop(session, recorder, stop, rejects)
        return close_recording(recorder, rejects)
    finally:
        session.close()


def open_recorder(session, cfg: ServiceConfig, path: Path) -> Recorder | None:
    """The recorder writing ``path``; None (and the reason logged) when it cannot be written."""
    try:
        Path(cfg.recorder.log_dir).mkdir(parents=True, exist_ok=True)
        return Recorder(bus.ZenohTransport(session), cfg.run_id, path, recorded_config(cfg))
    except (RecorderError, OSError) as exc:
        log.error("recorder: cannot record run %s: %s", cfg.run_id, exc)
        return None


def record_until_stop(session, recorder: Recorder, stop: threading.Event, rejects: refusals.RejectCounter) -> None:
    """Declare the recorder alive and record until the stop message or a write error, then give the other
    services up to ``STOP_GRACE_S`` to leave."""
    run = recorder.run

    def on_control(key: str, payload: bytes) -> None:
        msg = rejects.decode(key, payload, messages.Control, run)
        if msg is not None and msg.command == "stop":
            stop.set()

    control = bus.subscribe(session, keys.control_key(run), on_control)
    own_key = keys.alive_key(run, *keys.RECORDER)
    others = bus.Presence(bus.ZenohTransport(session), keys.alive_wildcard(run))
    token = bus.declare_alive(session, own_key)
    config = bus.fetch_latest(session, keys.config_key(run), timeout=2.0)  # a learner already running
    if config is not None:
        recorder.offer(keys.config_key(run), config)
    log.info("recorder: run %s -> %s", run, recorder.path)
    while not stop.wait(0.5):
        if recorder.error is not None:
            log.error("recorder: %s", recorder.error)
            break
    # The learner's last messages (final trace, weights, metrics) follow its stop: it leaves after them.
    if stop.is_set() and not others.wait_gone(lambda key: key != own_key, STOP_GRACE_S):
        log.warning("recorder: %s still up %.0f s after the stop; closing the file anyway",
                    sorted(others.up() - {own_key}), STOP_GRACE_S)
    others.close()
    token.undeclare()
    control.undeclare()


def close_recording(recorder: Recorder, rejects: refusals.RejectCounter) -> int:
    """Close the file and report what was lost; an exit code."""
    try:
        recorder.close()
    except RecorderError as exc:
        log.error("recorder: %s (complete chunks are recoverable)", exc)
        return ExitCode.RECORDING_UNWRITABLE
    finally:
        report_losses(recorder, rejects)
    log.info("recorder: %s closed, %d messages", recorder.path, sum(recorder.counts().values()))
    return ExitCode.OK


def report_losses(recorder: Recorder, control_rejects: refusals.RejectCounter) -> None:
    """Say at exit what was received but not written, and what failed strict decoding (kept in the file)."""
    rejected = {k: v for k, v in recorder.rejects.counts().items() if v}
    rejected_kinds = f" ({', '.join(f'{k} {v}' for k, v in sorted(rejected.items()))})" if rejected else ""
    log.info("recorder: %d messages dropped (not written); %d rejected by strict decoding but kept as received%s; "
             "%d on keys of no run or another run (not written); %d bad control messages", recorder.dropped,
             sum(rejected.values()), rejected_kinds,
             recorder.foreign.total, control_rejects.total)
