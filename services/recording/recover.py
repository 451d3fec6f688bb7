"""Rewrite a recording whose writer was killed into a valid, indexed MCAP file (`spf recover`).

The records come from ``reader.salvage_records``: every complete chunk, in file order.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from .reader import RecordingError, SalvageState, salvage_records
from .format import DEFAULT_CHUNK_SIZE


@dataclass
class RecoveryReport:
    """What ``recover`` kept: messages per topic, chunks, and how many bytes at the tail were lost."""

    source: Path
    output: Path
    per_topic: Counter
    chunks: int
    file_bytes: int
    good_bytes: int
    input_complete: bool
    stop_reason: str

    @property
    def messages(self) -> int:
        return sum(self.per_topic.values())

    @property
    def bytes_lost(self) -> int:
        return self.file_bytes - self.good_bytes


def default_recovered_path(broken: str | Path) -> Path:
    """``run.mcap`` -> ``run.recovered.mcap`` next to it."""
    broken = Path(broken)
    return broken.with_name(broken.stem + ".recovered.mcap")


def recover(broken: str | Path, fixed: str | Path | None = None) -> RecoveryReport:
    """Rewrite ``broken`` (a file whose writer was killed) into a valid, indexed MCAP file ``fixed``.

    Keeps the header's profile, every schema, channel, metadata and attachment, and every message of every
    complete chunk, in file order with their times and sequence numbers. Records after the first torn
    one are lost (the report says how many bytes). Raises RecordingError if nothing could be read.
    """
    broken, fixed = Path(broken), Path(fixed) if fixed is not None else default_recovered_path(broken)
    if fixed.resolve() == broken.resolve():
        raise RecordingError(f"refusing to overwrite {broken} in place; choose another output with -o")
    state = SalvageState()
    per_topic: Counter = Counter()
    fixed.parent.mkdir(parents=True, exist_ok=True)
    tmp = fixed.with_name(fixed.name + ".tmp")  # renamed when complete: a failed recovery leaves no half file
    try:
        with open(broken, "rb") as source, open(tmp, "wb") as sink:
            copier = _RecordCopier(Writer(sink, chunk_size=DEFAULT_CHUNK_SIZE, compression=CompressionType.ZSTD))
            for record in salvage_records(source, state):
                topic = copier.copy(record)
                if topic is not None:
                    per_topic[topic] += 1
            if not copier.started:
                raise RecordingError(f"{broken} is not a readable MCAP file ({state.stop_reason or 'no header'})")
            copier.finish()
        tmp.replace(fixed)
    finally:
        tmp.unlink(missing_ok=True)
    return RecoveryReport(broken, fixed, per_topic, state.chunks, broken.stat().st_size, state.good_end,
                          state.complete, state.stop_reason)


class _RecordCopier:
    """Writes salvaged records into a fresh MCAP writer, renumbering schema and channel ids as it registers them."""

    def __init__(self, writer: Writer):
        self.writer = writer
        self.started = False
        self._schemas: dict[int, int] = {0: 0}
        self._channels: dict[int, tuple[int, str]] = {}

    def copy(self, record: Any) -> str | None:
        """Copy one record; returns the topic when it was a message."""
        if isinstance(record, Header):
            self.writer.start(profile=record.profile, library="spf-recover")
            self.started = True
            return None
        if not self.started:  # a file always starts with its header; anything else first is not an MCAP we wrote
            raise RecordingError(f"MCAP data before the header ({type(record).__name__})")
        if isinstance(record, Schema) and record.id not in self._schemas:
            self._schemas[record.id] = self.writer.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel) and record.id not in self._channels:
            new_id = self.writer.register_channel(record.topic, record.message_encoding,
                                                  self._schemas.get(record.schema_id, 0), dict(record.metadata))
            self._channels[record.id] = (new_id, record.topic)
        elif isinstance(record, Metadata):
            self.writer.add_metadata(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            self.writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
        elif isinstance(record, Message) and record.channel_id in self._channels:
            new_id, topic = self._channels[record.channel_id]
            self.writer.add_message(new_id, record.log_time, record.data, record.publish_time, record.sequence)
            return topic
        return None

    def finish(self) -> None:
        self.writer.finish()
