"""The one MCAP writer: record every stream of one run into one MCAP file.

Each concrete key gets its own channel (message encoding ``msgpack``, no schema: msgpack is
self-describing) holding the payloads exactly as received, malformed ones included, so a replay
puts identical bytes back on the bus. Metrics, episodes and evaluations are also written as JSON
on ``<key>/json`` channels with a JSON Schema, so Foxglove can plot them.

The Zenoh callback only stamps the receive time and enqueues; a dedicated writer thread does all
file I/O. Chunks are small (256 KiB) and zstd-compressed, written straight to the file (no
user-space buffer) and cut at least every ``flush_interval_s``, so a killed recorder loses at
most the chunk in progress; ``recording.reader`` reads the complete chunks of such a file and
``recording.recover`` rewrites them into a valid one.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from services.protocol import codec, keys, messages, refusals
from services.protocol.errors import WireError
from services.protocol.transport import OnMessage, Transport

from .format import CONFIG_METADATA, DEFAULT_CHUNK_SIZE, JSON_SUFFIX, MSGPACK, RECORDING_METADATA

logger = logging.getLogger(__name__)


_STOP = object()


class RecorderError(RuntimeError):
    """The recording cannot be written (unwritable path, disk full); other services are unaffected."""


class _UnbufferedFile:
    """A binary file whose every write goes straight to the OS.

    The MCAP writer wraps a raw file in a BufferedWriter and only flushes it at the end, so a
    finished chunk could sit in user space when the process dies. Writes happen once per chunk,
    so skipping the buffer costs nothing.
    """

    def __init__(self, path: Path):
        self._raw = open(path, "wb", buffering=0)

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            written = self._raw.write(view)
            view = view[written:]
        return len(data)

    def tell(self) -> int:
        return self._raw.tell()

    def flush(self) -> None:
        """Nothing is buffered here."""

    def close(self) -> None:
        self._raw.close()


class Recorder:
    """Subscribes to ``spf/<run>/**`` and writes every message of the run (`only_run`) into one MCAP file at ``path``.

    ``config`` (the run config, JSON-serialisable) is stored as metadata ``spf.config``, one
    entry per top-level key with its value as JSON text. When the learner's own config arrives
    (``spf/<run>/config``), it is written again as ``spf.config`` with ``config_source`` "learner";
    readers take the last one, so the recording holds the learner's truth whatever the recorder's
    settings (no ``config_source``: only the recorder's own config was ever known). Raises :class:`RecorderError`
    at once if the file cannot be created or written; a write failure later is logged, kept in ``error``,
    stops the recording (messages are then dropped, never blocking the bus) and is raised by
    :meth:`close`.
    """

    def __init__(self, transport: Transport, run: str, path: str | os.PathLike, config: dict[str, Any], *,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, flush_interval_s: float = 1.0,
                 queue_capacity: int = 65536, full_wait_s: float = 1.0):
        self.run = keys.validate_id(run, "run")
        if not isinstance(config, dict):
            raise TypeError(f"config must be a dict (e.g. model_dump(mode='json')), got {type(config).__name__}")
        self.path = Path(path)
        self.rejects = refusals.RejectCounter(logger)
        self.foreign = refusals.RejectCounter(logger)  # keys that only intersect spf/<run>/**: not recorded
        self._flush_interval_s = flush_interval_s
        self._full_wait_s = full_wait_s
        self._queue: queue.Queue = queue.Queue(maxsize=queue_capacity)
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._channels: dict[str, int] = {}
        self._json_channels: dict[str, int] = {}
        self._json_schemas: dict[type, int] = {}
        self._dropped = 0
        self._learner_config: dict[str, Any] | None = None
        self._error: RecorderError | None = None
        self._closed = False
        self._file = _open_output(self.path)
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._guard_io("start the file", lambda: self._start_file(config))
        if self._error is not None:
            self._file.close()
            raise self._error
        self._last_flush = time.monotonic()
        self._thread = threading.Thread(target=self._write_loop, name=f"recorder-{run}", daemon=True)
        self._thread.start()
        self._subscriber = transport.subscribe(keys.run_wildcard(run), only_run(run, self.foreign, self._on_message))

    def _on_message(self, key: str, payload: bytes) -> None:
        if self._error is not None:
            self._count_drop(key, "recording stopped after a write error")
            return
        try:
            self._queue.put((key, payload, time.time_ns()), timeout=self._full_wait_s)
        except queue.Full:
            self._count_drop(key, f"writer queue full for {self._full_wait_s} s")

    def _count_drop(self, key: str, why: str) -> None:
        with self._lock:
            self._dropped += 1
            first = self._dropped == 1
        if first:
            logger.warning("recorder %s: dropping messages (first on %s): %s", self.path, key, why)

    def _start_file(self, config: dict[str, Any]) -> None:
        self._writer.start(profile="", library="spf-recorder")
        self._writer.add_metadata(CONFIG_METADATA, config_metadata(config))
        self._writer.add_metadata(RECORDING_METADATA, {
            "run": self.run,
            "schema_version": str(messages.SCHEMA_VERSION),
            "key_expr": keys.run_wildcard(self.run),
            "started_unix_s": f"{time.time():.6f}",
        })

    def _write_loop(self) -> None:
        while True:
            try:
                item = self._queue.get(timeout=self._flush_interval_s)
            except queue.Empty:
                item = None
            if item is _STOP:
                break
            if item is not None and self._error is None:
                self._guard_io("write a message", lambda: self._write_message(*item))
            if self._error is None and time.monotonic() - self._last_flush >= self._flush_interval_s:
                self._guard_io("flush a chunk", self._flush_chunk)
        if self._error is None:
            self._guard_io("finalise the file", self._writer.finish)

    def _flush_chunk(self) -> None:
        self._writer.flush()
        self._last_flush = time.monotonic()

    def _write_message(self, key: str, payload: bytes, receive_ns: int) -> None:
        channel_id = self._channels.get(key) or self._register_channel(key)
        msg = self._decode(key, payload)
        publish_ns = int(msg.header.t * 1e9) if msg is not None else receive_ns
        sequence = msg.header.seq & 0xFFFFFFFF if msg is not None else 0
        self._writer.add_message(channel_id, log_time=receive_ns, data=payload,
                                 publish_time=publish_ns, sequence=sequence)
        self._bump(key)
        if msg is not None and type(msg) in codec.JSON_SCHEMAS:
            json_key = key + JSON_SUFFIX
            json_id = self._json_channels.get(json_key) or self._register_json_channel(json_key, type(msg))
            self._writer.add_message(json_id, log_time=receive_ns, data=json.dumps(codec.message_json(msg)).encode(),
                                     publish_time=publish_ns, sequence=sequence)
            self._bump(json_key)
        if type(msg) is messages.RunConfigMessage and msg.config != self._learner_config:
            self._learner_config = msg.config
            self._writer.add_metadata(CONFIG_METADATA, config_metadata({**msg.config, "config_source": "learner"}))

    def offer(self, key: str, payload: bytes) -> None:
        """Record a payload fetched rather than received (the learner's config from its queryable)."""
        self._on_message(key, payload)

    def _decode(self, key: str, payload: bytes) -> codec.Message | None:
        expected_type = codec.message_type_for_key(key)
        if expected_type is None:
            return None
        return self.rejects.decode(key, payload, expected_type, self.run)

    def _register_channel(self, key: str) -> int:
        stream = _stream_of(key)
        channel_id = self._writer.register_channel(
            topic=key, message_encoding=MSGPACK, schema_id=0,
            metadata={"stream": stream, "schema_version": str(messages.SCHEMA_VERSION)})
        self._channels[key] = channel_id
        return channel_id

    def _register_json_channel(self, json_key: str, msg_type: type) -> int:
        schema_id = self._json_schemas.get(msg_type)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=f"spf.{msg_type.__name__}", encoding="jsonschema",
                data=json.dumps(codec.JSON_SCHEMAS[msg_type]).encode())
            self._json_schemas[msg_type] = schema_id
        channel_id = self._writer.register_channel(topic=json_key, message_encoding="json", schema_id=schema_id)
        self._json_channels[json_key] = channel_id
        return channel_id

    def _bump(self, topic: str) -> None:
        with self._lock:
            self._counts[topic] += 1

    def _guard_io(self, action: str, step: Any) -> None:
        """Run a file step; on failure remember it as ``error`` and stop recording.

        Anything is caught, not only OSError: the writer thread must never die silently, or the
        queue would fill and every message would wait ``full_wait_s`` in Zenoh's callback.
        """
        try:
            step()
        except OSError as error:
            self._fail(f"recorder cannot {action} in {self.path}: {error.strerror or error}. "
                       f"Free disk space or choose a writable log directory; this recording stops here.")
        except Exception as error:  # noqa: BLE001 - see docstring
            logger.exception("recorder failed to %s", action)
            self._fail(f"recorder failed to {action} in {self.path}: {type(error).__name__}: {error}")

    def _fail(self, message: str) -> None:
        self._error = RecorderError(message)
        logger.error("%s", message)

    def counts(self) -> dict[str, int]:
        """Messages written so far, per channel topic (JSON channels included)."""
        with self._lock:
            return dict(self._counts)

    @property
    def dropped(self) -> int:
        """Messages received but not written (queue full, or after a write error)."""
        with self._lock:
            return self._dropped

    @property
    def error(self) -> RecorderError | None:
        """The write error that stopped the recording, if any."""
        return self._error

    def close(self, timeout: float = 30.0) -> None:
        """Stop receiving, write what is queued, finalise the file (summary, footer) and close it.

        Raises :class:`RecorderError` if a write failed (the file is then incomplete, but every
        chunk written before the failure is recoverable by ``recording.recover``).
        """
        if self._closed:
            return
        self._closed = True
        self._subscriber.undeclare()
        self._queue.put(_STOP)
        self._thread.join(timeout)
        if self._thread.is_alive():
            logger.error("recorder %s: writer did not finish within %.0f s", self.path, timeout)
        else:
            self._file.close()
        if self._error is not None:
            raise self._error

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def only_run(run: str, foreign: refusals.RejectCounter, on_message: OnMessage) -> OnMessage:
    """``on_message`` for the keys of run ``run``; any other key (one that only intersects ``spf/<run>/**``, such
    as ``spf/*/control``) is counted in ``foreign`` instead."""
    def on_run_message(key: str, payload: bytes) -> None:
        if keys.in_run(key, run):
            on_message(key, payload)
        else:
            foreign.count(WireError("run", f"{key!r:.120} is not a key of run {run!r}"), key)
    return on_run_message


def _open_output(path: Path) -> _UnbufferedFile:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return _UnbufferedFile(path)
    except OSError as error:
        raise RecorderError(
            f"cannot create MCAP file {path}: {error.strerror or error}. "
            f"Choose a writable log directory.") from None


def _stream_of(key: str) -> str:
    try:
        return keys.parse_key(key)[1]
    except ValueError:
        return "unknown"


def config_metadata(config: dict[str, Any]) -> dict[str, str]:
    """The run config as MCAP metadata: each top-level key -> its value as JSON text."""
    return {str(name): json.dumps(value, sort_keys=True, default=str) for name, value in config.items()}
