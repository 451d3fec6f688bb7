"""Cutting MCAP files the way a killed writer leaves them, and counting what a reader must still get."""
from __future__ import annotations

from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk


def cut_inside_last_chunk(source: Path, target: Path) -> tuple[int, int]:
    """Copy ``source`` cut in the middle of its last chunk (no footer, no summary).

    Returns (cut offset, start offset of the torn chunk).
    """
    with open(source, "rb") as stream:
        chunks = sorted(make_reader(stream).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 2, "the recording should span several chunks"
    cut = chunks[-1].chunk_start_offset + chunks[-1].chunk_length // 2
    target.write_bytes(source.read_bytes()[:cut])
    return cut, chunks[-1].chunk_start_offset


def messages_in_complete_chunks(source: Path, cut: int, topic: str | None = None) -> int:
    """Messages (on ``topic``, or all) of the chunks that end before ``cut``, counted from the intact original."""
    with open(source, "rb") as stream:
        indexed = make_reader(stream)
        summary = indexed.get_summary()
        channel_ids = {c.id for c in summary.channels.values() if topic is None or c.topic == topic}
        complete = [c for c in summary.chunk_indexes if c.chunk_start_offset + c.chunk_length <= cut]
        count = 0
        for index in complete:
            stream.seek(index.chunk_start_offset + 9)  # opcode + record length
            chunk = Chunk.read(ReadDataStream(stream))
            count += sum(isinstance(r, Message) and r.channel_id in channel_ids for r in breakup_chunk(chunk))
    return count
