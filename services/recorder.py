"""Record every stream of one run into one MCAP file, and inspect such files.

Each concrete key gets its own channel (message encoding ``msgpack``, no schema: msgpack is
self-describing) holding the payloads exactly as received, malformed ones included, so a replay
puts identical bytes back on the bus. Metrics, episodes and evaluations are also written as JSON
on ``<key>/json`` channels with a JSON Schema, so Foxglove can plot them.

The Zenoh callback only stamps the receive time and enqueues; a dedicated writer thread does all
file I/O. Chunks are small (256 KiB) and zstd-compressed, written straight to the file (no
user-space buffer) and cut at least every ``flush_interval_s``, so a killed recorder loses at
most the chunk in progress; ``inspect_mcap`` recovers the complete chunks of such a file.
"""

from __future__ import annotations

import io
import json
import logging
import os
import queue
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import zenoh
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from services import bus, wire

logger = logging.getLogger(__name__)

CONFIG_METADATA = "spf.config"
RECORDING_METADATA = "spf.recording"
JSON_SUFFIX = "/json"
DEFAULT_CHUNK_SIZE = 256 * 1024
MCAP_MAGIC = b"\x89MCAP0\r\n"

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
    """Subscribes to ``spf/<run>/**`` and writes every message into one MCAP file at ``path``.

    ``config`` (the run config, JSON-serialisable) is stored as metadata ``spf.config``, one
    entry per top-level key with its value as JSON text. Raises :class:`RecorderError` at once if
    the file cannot be created or written; a write failure later is logged, kept in ``error``,
    stops the recording (messages are then dropped, never blocking the bus) and is raised by
    :meth:`close`.
    """

    def __init__(self, session: zenoh.Session, run: str, path: str | os.PathLike, config: dict[str, Any], *,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, flush_interval_s: float = 1.0,
                 queue_capacity: int = 65536, full_wait_s: float = 1.0):
        self.run = wire.validate_id(run, "run")
        if not isinstance(config, dict):
            raise TypeError(f"config must be a dict (e.g. model_dump(mode='json')), got {type(config).__name__}")
        self.path = Path(path)
        self.rejects = wire.RejectCounter(logger)
        self._flush_interval_s = flush_interval_s
        self._full_wait_s = full_wait_s
        self._queue: queue.Queue = queue.Queue(maxsize=queue_capacity)
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._channels: dict[str, int] = {}
        self._json_channels: dict[str, int] = {}
        self._json_schemas: dict[type, int] = {}
        self._dropped = 0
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
        self._subscriber = bus.subscribe(session, wire.run_wildcard(run), self._on_message)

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
            "schema_version": str(wire.SCHEMA_VERSION),
            "key_expr": wire.run_wildcard(self.run),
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
        if msg is not None and type(msg) in JSON_SCHEMAS:
            json_key = key + JSON_SUFFIX
            json_id = self._json_channels.get(json_key) or self._register_json_channel(json_key, type(msg))
            self._writer.add_message(json_id, log_time=receive_ns, data=json.dumps(message_json(msg)).encode(),
                                     publish_time=publish_ns, sequence=sequence)
            self._bump(json_key)

    def _decode(self, key: str, payload: bytes) -> wire.Message | None:
        expected_type = wire.message_type_for_key(key)
        if expected_type is None:
            return None
        return self.rejects.decode(key, payload, expected_type, self.run)

    def _register_channel(self, key: str) -> int:
        stream = _stream_of(key)
        channel_id = self._writer.register_channel(
            topic=key, message_encoding="msgpack", schema_id=0,
            metadata={"stream": stream, "schema_version": str(wire.SCHEMA_VERSION)})
        self._channels[key] = channel_id
        return channel_id

    def _register_json_channel(self, json_key: str, msg_type: type) -> int:
        schema_id = self._json_schemas.get(msg_type)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=f"spf.{msg_type.__name__}", encoding="jsonschema",
                data=json.dumps(JSON_SCHEMAS[msg_type]).encode())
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
        chunk written before the failure is recoverable by :func:`inspect_mcap`).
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
        return wire.parse_key(key)[1]
    except ValueError:
        return "unknown"


def config_metadata(config: dict[str, Any]) -> dict[str, str]:
    """The run config as MCAP metadata: each top-level key -> its value as JSON text."""
    return {str(name): json.dumps(value, sort_keys=True, default=str) for name, value in config.items()}


_HEADER_SCHEMA = {
    "run": {"type": "string"},
    "sender": {"type": "string"},
    "seq": {"type": "integer"},
    "t": {"type": "number", "description": "wall-clock seconds at send"},
}


def _object_schema(title: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {"$schema": "http://json-schema.org/draft-07/schema#", "title": title, "type": "object",
            "properties": {**_HEADER_SCHEMA, **properties}}


JSON_SCHEMAS: dict[type, dict[str, Any]] = {
    wire.Metrics: _object_schema("spf.Metrics", {
        "values": {"type": "object", "additionalProperties": {"type": "number"}},
    }),
    wire.Episode: _object_schema("spf.Episode", {
        "ret": {"type": "number"}, "length": {"type": "integer"},
        "policy_version": {"type": "integer"}, "env_steps": {"type": "integer"},
    }),
    wire.Eval: _object_schema("spf.Eval", {
        "env_steps": {"type": "integer"}, "policy_version": {"type": "integer"},
        "returns": {"type": "array", "items": {"type": "number"}},
        "lengths": {"type": "array", "items": {"type": "integer"}},
        "mean_return": {"type": "number", "description": "mean of returns (0 if none), for plotting"},
    }),
}


def message_json(msg: wire.Metrics | wire.Episode | wire.Eval) -> dict[str, Any]:
    """The JSON object written on a ``/json`` channel for one scalar message."""
    header = {"run": msg.header.run, "sender": msg.header.sender, "seq": msg.header.seq, "t": msg.header.t}
    if isinstance(msg, wire.Metrics):
        return {**header, "values": msg.values}
    if isinstance(msg, wire.Episode):
        return {**header, "ret": msg.ret, "length": msg.length, "policy_version": msg.policy_version,
                "env_steps": msg.env_steps}
    mean_return = sum(msg.returns) / len(msg.returns) if msg.returns else 0.0
    return {**header, "env_steps": msg.env_steps, "policy_version": msg.policy_version,
            "returns": msg.returns, "lengths": msg.lengths, "mean_return": mean_return}


def inspect_mcap(path: str | os.PathLike) -> dict[str, Any]:
    """Summarise an MCAP file: channels (topic, encodings, message count), time span, metadata.

    Uses the summary section when the file is complete; a file whose writer died has none, so
    it is then read linearly up to the first incomplete record (``complete`` is False).
    Returns ``{"path", "complete", "message_count", "channels": [...], "start_ns", "end_ns",
    "duration_s", "metadata": {name: {key: value}}, "config": {key: parsed JSON value}}``.
    """
    with open(path, "rb") as stream:
        if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise RecorderError(f"{path} is not an MCAP file (no MCAP magic at its start)")
        stream.seek(0)
        info = _inspect_with_summary(stream)
        if info is None:
            stream.seek(0)
            info = _inspect_linearly(stream)
    info["path"] = str(path)
    info["config"] = _parse_config(info["metadata"].get(CONFIG_METADATA, {}))
    return info


def _inspect_with_summary(stream: io.BufferedReader) -> dict[str, Any] | None:
    try:
        reader = make_reader(stream)
        summary = reader.get_summary()
        if summary is None or summary.statistics is None:
            return None
        metadata = {record.name: dict(record.metadata) for record in reader.iter_metadata()}
    except (McapError, ValueError, EOFError, OSError, KeyError, IndexError) as error:
        logger.info("no usable summary in MCAP file (%s); reading it linearly", error)
        return None
    stats = summary.statistics
    counts = dict(stats.channel_message_counts)
    channels = [_channel_info(channel, summary.schemas.get(channel.schema_id), counts.get(channel.id, 0))
                for channel in summary.channels.values()]
    start, end = (stats.message_start_time, stats.message_end_time) if stats.message_count else (0, 0)
    return _inspection(True, channels, start, end, metadata)


def _inspect_linearly(stream: io.BufferedReader) -> dict[str, Any]:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    counts: Counter[int] = Counter()
    metadata: dict[str, dict[str, str]] = {}
    start = end = None
    try:
        for record in StreamReader(stream, skip_magic=False).records:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Metadata):
                metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Message):
                counts[record.channel_id] += 1
                start = record.log_time if start is None else min(start, record.log_time)
                end = record.log_time if end is None else max(end, record.log_time)
    except Exception as error:  # noqa: BLE001 - a torn tail can fail in the reader or in zstd
        logger.info("MCAP file ends in an incomplete record (%s: %s)", type(error).__name__, error)
    infos = [_channel_info(channel, schemas.get(channel.schema_id), counts[channel.id])
             for channel in channels.values()]
    return _inspection(False, infos, start or 0, end or 0, metadata)


def _channel_info(channel: Channel, schema: Schema | None, count: int) -> dict[str, Any]:
    return {
        "id": channel.id,
        "topic": channel.topic,
        "message_encoding": channel.message_encoding,
        "schema_name": schema.name if schema else "",
        "schema_encoding": schema.encoding if schema else "",
        "count": count,
    }


def _inspection(complete: bool, channels: list[dict[str, Any]], start: int, end: int,
                metadata: dict[str, dict[str, str]]) -> dict[str, Any]:
    channels = sorted(channels, key=lambda c: c["topic"])
    return {
        "complete": complete,
        "message_count": sum(c["count"] for c in channels),
        "channels": channels,
        "start_ns": start,
        "end_ns": end,
        "duration_s": (end - start) / 1e9,
        "metadata": metadata,
    }


def _parse_config(entries: dict[str, str]) -> dict[str, Any]:
    """Undo :func:`config_metadata`; a value that is not JSON (another tool's) stays a string."""
    config: dict[str, Any] = {}
    for name, text in entries.items():
        try:
            config[name] = json.loads(text)
        except ValueError:
            config[name] = text
    return config


def format_inspection(info: dict[str, Any]) -> str:
    """A human-readable report of :func:`inspect_mcap`'s result."""
    state = "complete" if info["complete"] else "INCOMPLETE (no summary; recovered complete chunks)"
    lines = [
        f"{info['path']}: {state}",
        f"  {info['message_count']} messages on {len(info['channels'])} channels, "
        f"{info['duration_s']:.3f} s ({_format_ns(info['start_ns'])} .. {_format_ns(info['end_ns'])})",
        "  channels:",
    ]
    width = max((len(c["topic"]) for c in info["channels"]), default=0)
    for channel in info["channels"]:
        schema = f"  schema {channel['schema_name']} ({channel['schema_encoding']})" if channel["schema_name"] else ""
        lines.append(f"    {channel['topic']:<{width}}  {channel['count']:>9}  {channel['message_encoding']}{schema}")
    for name, entries in sorted(info["metadata"].items()):
        lines.append(f"  metadata {name}:")
        lines.extend(f"    {key} = {value}" for key, value in sorted(entries.items()))
    return "\n".join(lines)


def _format_ns(ns: int) -> str:
    if not ns:
        return "-"
    return time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(ns / 1e9)) + f".{ns % 10**9 // 10**6:03d}Z"
