"""The one MCAP reader: describe, iterate and salvage recordings, whole or torn.

    inspect_mcap(path)          an Inspection: channels, counts, time span, metadata (summary, else a linear read)
    open_recording(path)        a Recording: run id and its file's Inspection (channels, the recorded config)
    iter_messages(path, topics) messages in log-time order (chunk index, else salvaged chunks)
    salvage_records(stream)     the records of every complete chunk of a torn file, in file order

A recording (see docs/wire.md, *Recording*) has one ``msgpack`` channel per Zenoh key with the payloads
exactly as received, ``<key>/json`` twins for plotting, and metadata ``spf.config`` whose entry
``resolved`` is the run's full ``RunConfig``. A file whose writer died has no summary: it is read
linearly, and a chunk contributes only once it has been read whole and its CRC checked. Messages of a
complete file stream through the index in bounded memory; those of a torn one are sorted in memory
(``recording.recover`` it first to avoid that).
"""
from __future__ import annotations

import json
import logging
import time
from collections import Counter
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, BinaryIO, Iterable, Iterator

from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.summary import Summary

from spf_core.config import RunConfig
from services.protocol import codec, keys, refusals

from .format import CONFIG_METADATA, JSON_SUFFIX, MCAP_MAGIC, MSGPACK, RECORDING_METADATA

logger = logging.getLogger(__name__)


class RecordingError(ValueError):
    """A recording that cannot serve the request (no config, no such policy version, not an MCAP file)."""


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    """One recorded message: its channel topic (the Zenoh key), times in ns, and the payload bytes."""

    topic: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


@dataclass(frozen=True)
class ChannelInfo:
    """One channel of a recording: its topic (a Zenoh key, or its ``/json`` twin), encodings and message count."""

    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    count: int


@dataclass
class Inspection:
    """What `inspect_mcap` read of a file: channels (by topic), time span, metadata and the recorded config;
    ``complete`` is False for a file without a summary (its complete chunks were read linearly)."""

    path: str
    complete: bool
    channels: list[ChannelInfo]  # sorted by topic
    start_ns: int
    end_ns: int
    metadata: dict[str, dict[str, str]]
    config: dict[str, Any]

    @property
    def message_count(self) -> int:
        return sum(c.count for c in self.channels)

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9


@dataclass
class Recording:
    """What a recording is about: its run id, channels (topic -> encoding, count) and recorded config."""

    path: Path
    run: str
    inspection: Inspection

    @property
    def complete(self) -> bool:
        return self.inspection.complete

    @cached_property
    def channels(self) -> dict[str, ChannelInfo]:
        """By topic (built once: callers look channels up in loops)."""
        return {c.topic: c for c in self.inspection.channels}

    @property
    def config(self) -> dict[str, Any]:
        return self.inspection.config

    @property
    def msgpack_topics(self) -> list[str]:
        """The wire channels (not the ``/json`` twins), sorted."""
        return [c.topic for c in self.inspection.channels if c.message_encoding == MSGPACK]

    def run_config(self) -> RunConfig:
        """The resolved spf_core RunConfig the run trained with."""
        resolved = self.config.get("resolved")
        if not isinstance(resolved, dict):
            raise RecordingError(f"{self.path} has no resolved run config (metadata {CONFIG_METADATA}/resolved); "
                                 f"was it written by the spf recorder?")
        return RunConfig.recorded(resolved)


def open_recording(path: str | Path) -> Recording:
    """Describe a recording (complete or torn) from its summary or a linear read."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"recording {path} does not exist")
    info = inspect_mcap(path)
    if not info.channels and not info.metadata:
        raise RecordingError(f"{path} holds no MCAP records; is it an MCAP file?")
    return Recording(path, _run_id(info), info)


def _run_id(info: Inspection) -> str:
    """The run id from metadata ``spf.recording``, else from the config, else from the first spf key."""
    run = info.metadata.get(RECORDING_METADATA, {}).get("run") or info.config.get("run_id")
    if isinstance(run, str) and run:
        return run
    for channel in info.channels:
        try:
            return keys.parse_key(channel.topic.removesuffix(JSON_SUFFIX))[0]
        except ValueError:
            continue
    raise RecordingError(f"{info.path}: cannot tell the run id (no {RECORDING_METADATA} metadata, no spf keys)")


def iter_messages(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[RecordedMessage]:
    """The messages on ``topics`` (all when None) in log-time order; equal log times keep file order.

    A complete file streams through its chunk index; a torn one (no summary) is read linearly up to its
    last complete chunk and sorted in memory, with a stable sort so ties still keep file order.
    """
    wanted = None if topics is None else set(topics)
    with open(path, "rb") as stream:
        reader, summary = _indexed_reader(stream)
        if summary is not None and summary.chunk_indexes:
            selected = None if wanted is None else sorted(wanted)
            for _, channel, message in reader.iter_messages(topics=selected, log_time_order=True):
                yield _recorded(channel.topic, message)
            return
        stream.seek(0)
        channels: dict[int, str] = {}
        salvaged: list[RecordedMessage] = []
        for record in salvage_records(stream, SalvageState()):
            if isinstance(record, Channel):
                channels[record.id] = record.topic
            elif isinstance(record, Message) and record.channel_id in channels:
                topic = channels[record.channel_id]
                if wanted is None or topic in wanted:
                    salvaged.append(_recorded(topic, record))
    yield from sorted(salvaged, key=lambda m: m.log_time)


def _recorded(topic: str, message: Message) -> RecordedMessage:
    return RecordedMessage(topic, message.log_time, message.publish_time, message.sequence, bytes(message.data))


def _indexed_reader(stream: BinaryIO) -> tuple[Any, Summary | None]:
    """A seeking reader and its summary when the file has a usable summary, else (None, None)."""
    try:
        reader = make_reader(stream)
        summary = reader.get_summary()
    except Exception as error:  # noqa: BLE001 - a torn file fails in many ways (no footer, bad offsets)
        logger.info("no usable MCAP summary (%s: %s); reading linearly", type(error).__name__, error)
        return None, None
    return (reader, summary) if summary is not None else (None, None)


def decoded(recording: Recording, messages: Iterable[RecordedMessage], expected_type: type[codec.M],
            rejects: refusals.RejectCounter | None = None) -> Iterator[tuple[RecordedMessage, codec.M]]:
    """Strictly decode ``messages`` as ``expected_type`` of the recording's run; bad ones are counted, skipped."""
    rejects = rejects or refusals.RejectCounter(logger)
    for message in messages:
        msg = rejects.decode(message.topic, message.data, expected_type, recording.run)
        if msg is not None:
            yield message, msg


def topics_of_stream(recording: Recording, stream: str) -> list[str]:
    """The recording's msgpack topics of one stream (``transitions``, ``weights``, ``eval`` ...)."""
    out = []
    for topic in recording.msgpack_topics:
        try:
            if keys.parse_key(topic)[1] == stream:
                out.append(topic)
        except ValueError:
            continue
    return out


def inspect_mcap(path: str | Path) -> Inspection:
    """Summarise an MCAP file: channels (topic, encodings, message count), time span, metadata, config.

    Uses the summary section when the file is complete; a file whose writer died has none, so its
    complete chunks are read linearly (``complete`` is False). This only reads: ``recording.recover``
    writes a repaired file. Raises RecordingError for a file that is not MCAP.
    """
    with open(path, "rb") as stream:
        if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise RecordingError(f"{path} is not an MCAP file (no MCAP magic at its start)")
        stream.seek(0)
        reader, summary = _indexed_reader(stream)
        if summary is not None and summary.statistics is not None:
            channels, start, end, metadata = _inspect_with_summary(reader, summary)
            complete = True
        else:
            stream.seek(0)
            channels, start, end, metadata = _inspect_linearly(stream)
            complete = False
    return Inspection(str(path), complete, sorted(channels, key=lambda c: c.topic), start, end, metadata,
                      _parse_config(metadata.get(CONFIG_METADATA, {})))


Inspected = tuple[list[ChannelInfo], int, int, dict[str, dict[str, str]]]  # channels, start, end (ns), metadata


def _inspect_with_summary(reader: Any, summary: Summary) -> Inspected:
    metadata = {record.name: dict(record.metadata) for record in reader.iter_metadata()}
    stats = summary.statistics
    counts = dict(stats.channel_message_counts)
    channels = [_channel_info(channel, summary.schemas.get(channel.schema_id), counts.get(channel.id, 0))
                for channel in summary.channels.values()]
    start, end = (stats.message_start_time, stats.message_end_time) if stats.message_count else (0, 0)
    return channels, start, end, metadata


def _inspect_linearly(stream: BinaryIO) -> Inspected:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    counts: Counter[int] = Counter()
    metadata: dict[str, dict[str, str]] = {}
    start = end = None
    state = SalvageState()
    for record in salvage_records(stream, state):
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
    if state.stop_reason:
        logger.info("MCAP file ends in an incomplete record (%s)", state.stop_reason)
    infos = [_channel_info(channel, schemas.get(channel.schema_id), counts[channel.id])
             for channel in channels.values()]
    return infos, start or 0, end or 0, metadata


@dataclass
class SalvageState:
    """How far a linear read got: the end offset of the last record read whole, chunks, why it stopped."""

    good_end: int = 0
    chunks: int = 0
    complete: bool = False  # the footer was reached: nothing was torn
    stop_reason: str = ""


_KEPT_RECORDS = (Header, Schema, Channel, Metadata, Message, Attachment)


def salvage_records(stream: BinaryIO, state: SalvageState) -> Iterator[Header | Schema | Channel | Metadata |
                                                                         Message | Attachment]:
    """The data-section records of an MCAP stream, read linearly, up to the first one that is not whole.

    A chunk's records come out only once the whole chunk has been read and its CRC checked, so a torn
    chunk contributes nothing. The summary section (after DataEnd) repeats what came before and is skipped.
    """
    in_summary = False
    try:
        for record in StreamReader(stream, skip_magic=False, emit_chunks=True).records:
            if isinstance(record, Chunk):
                inner = breakup_chunk(record, validate_crc=True)
                state.chunks += 1
                state.good_end = stream.tell()
                yield from inner
                continue
            state.good_end = stream.tell()
            if isinstance(record, DataEnd):
                in_summary = True
            elif isinstance(record, Footer):
                state.complete = True
            elif not in_summary and isinstance(record, _KEPT_RECORDS):
                yield record
        state.good_end = stream.tell()  # past the closing magic
    except Exception as error:  # noqa: BLE001 - a torn tail fails in the reader, in struct, or in zstd
        state.stop_reason = f"{type(error).__name__}: {error}" if str(error) else type(error).__name__


def _channel_info(channel: Channel, schema: Schema | None, count: int) -> ChannelInfo:
    return ChannelInfo(channel.id, channel.topic, channel.message_encoding, schema.name if schema else "",
                       schema.encoding if schema else "", count)


def _parse_config(entries: dict[str, str]) -> dict[str, Any]:
    """Undo :func:`config_metadata`; a value that is not JSON (another tool's) stays a string."""
    config: dict[str, Any] = {}
    for name, text in entries.items():
        try:
            config[name] = json.loads(text)
        except ValueError:
            config[name] = text
    return config


def format_inspection(info: Inspection) -> str:
    """A human-readable report of :func:`inspect_mcap`'s result."""
    state = "complete" if info.complete else "INCOMPLETE (no summary; complete chunks read)"
    lines = [
        f"{info.path}: {state}",
        f"  {info.message_count} messages on {len(info.channels)} channels, "
        f"{info.duration_s:.3f} s ({_format_ns(info.start_ns)} .. {_format_ns(info.end_ns)})",
        "  channels:",
    ]
    width = max((len(c.topic) for c in info.channels), default=0)
    for channel in info.channels:
        schema = f"  schema {channel.schema_name} ({channel.schema_encoding})" if channel.schema_name else ""
        lines.append(f"    {channel.topic:<{width}}  {channel.count:>9}  {channel.message_encoding}{schema}")
    for name, entries in sorted(info.metadata.items()):
        lines.append(f"  metadata {name}:")
        lines.extend(f"    {key} = {value}" for key, value in sorted(entries.items()))
    return "\n".join(lines)


def _format_ns(ns: int) -> str:
    if not ns:
        return "-"
    return time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(ns / 1e9)) + f".{ns % 10**9 // 10**6:03d}Z"


def inspection_totals(infos: list[Inspection]) -> str:
    """Totals over several files of one run (a restarted recorder opens a new file): messages per topic, span."""
    totals: Counter[str] = Counter()
    for info in infos:
        for channel in info.channels:
            totals[channel.topic] += channel.count
    spans = [(i.start_ns, i.end_ns) for i in infos if i.message_count]
    seconds = (max(e for _, e in spans) - min(s for s, _ in spans)) / 1e9 if spans else 0.0
    lines = [f"== {len(infos)} files: {sum(totals.values())} messages over {seconds:.1f} s"]
    lines.extend(f"  {topic:48s} {count:>9}" for topic, count in sorted(totals.items()))
    return "\n".join(lines)
