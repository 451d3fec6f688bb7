"""TensorBoard event files and CSV tables from recordings.

    export_tensorboard(paths, logdir)   one event-file directory per run: <logdir>/<run>/
    export_csv(paths, out)              one folder per run: <out>/<run>/<group>.csv (learner.csv, actor-0.csv,
                                        episodes-0.csv, eval.csv), columns wall_s, global_env_steps, then the values

Every metrics, episode and evaluation message of the recordings becomes one row (see ``scalars``), stepped
by global env steps. Files of the same run (a restarted recorder, a resumed sweep run) are one run: their
messages are merged in log-time order.
"""
from __future__ import annotations

import csv
import heapq
import logging
from pathlib import Path
from typing import Iterable, Iterator

from services.protocol import codec, messages, refusals
from services.recording import reader

from .scalars import SCALAR_STREAMS, EpisodeClock, GlobalSteps, Row, row_of

logger = logging.getLogger(__name__)


def recorded_rows(paths: Iterable[str | Path]) -> dict[str, list[Row]]:
    """{run: rows in log-time order} of every scalar stream of the recordings."""
    by_run: dict[str, list[reader.Recording]] = {}
    for path in dict.fromkeys(Path(p).resolve() for p in paths):
        recording = reader.open_recording(path)
        by_run.setdefault(recording.run, []).append(recording)
    out: dict[str, list[Row]] = {}
    for run, recordings in by_run.items():
        steps, clock = GlobalSteps(), EpisodeClock()
        rejects = refusals.RejectCounter(logger)
        streams = [_scalar_messages(r) for r in recordings]
        rows = []
        for message in heapq.merge(*streams, key=lambda m: m.log_time):
            expected = codec.message_type_for_key(message.topic)
            msg = rejects.decode(message.topic, message.data, expected, run) if expected else None
            if isinstance(msg, messages.TransitionBatch):
                rows += clock.batch(run, msg)
                continue
            row = row_of(message.topic, msg, steps, message.log_time / 1e9) if msg is not None else None
            if row is not None:
                rows += clock.episode(row) if row.group.startswith("episodes/") else [row]
        out[run] = rows + clock.rest()
    return out


def _scalar_messages(recording: reader.Recording) -> Iterator[reader.RecordedMessage]:
    """The scalar streams, and the transitions that episodes are stepped by."""
    topics = [t for stream in (*SCALAR_STREAMS, "transitions") for t in reader.topics_of_stream(recording, stream)]
    return reader.iter_messages(recording.path, topics)


def require_tensorboard() -> None:
    """Raise RuntimeError (saying what to install) unless the tensorboard package is there."""
    import importlib.util

    if importlib.util.find_spec("tensorboard") is None:
        raise RuntimeError("TensorBoard files need the tensorboard package: pip install 'spf[tensorboard]'")


def tensorboard_writer(logdir: str | Path):
    """A TensorBoard SummaryWriter on ``logdir`` (torch's, which writes TensorBoard's own event format)."""
    require_tensorboard()
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(log_dir=str(logdir), flush_secs=5)


def write_rows(writer, rows: Iterable[Row]) -> int:
    """Add every value of ``rows`` as a scalar (tag ``<group>/<name>``, step = global env steps); returns the count."""
    n = 0
    for row in rows:
        for tag, value in row.tags().items():
            writer.add_scalar(tag, value, global_step=row.step, walltime=row.wall_s)
            n += 1
    return n


def export_tensorboard(paths: Iterable[str | Path], logdir: str | Path) -> dict[str, int]:
    """Write ``<logdir>/<run>/events.out.tfevents.*`` for every run; returns {run: scalars written}."""
    counts = {}
    for run, rows in recorded_rows(paths).items():
        writer = tensorboard_writer(Path(logdir) / run)
        try:
            counts[run] = write_rows(writer, rows)
        finally:
            writer.close()
    return counts


def group_file_name(group: str) -> str:
    """``episodes/0`` -> ``episodes-0.csv``."""
    return group.replace("/", "-") + ".csv"


def export_csv(paths: Iterable[str | Path], out: str | Path) -> dict[str, list[Path]]:
    """Write ``<out>/<run>/<group>.csv`` for every run and group; returns {run: files}."""
    written: dict[str, list[Path]] = {}
    for run, rows in recorded_rows(paths).items():
        by_group: dict[str, list[Row]] = {}
        for row in rows:
            by_group.setdefault(row.group, []).append(row)
        folder = Path(out) / run
        folder.mkdir(parents=True, exist_ok=True)
        written[run] = []
        for group, group_rows in sorted(by_group.items()):
            names = list(dict.fromkeys(name for row in group_rows for name in row.values))
            path = folder / group_file_name(group)
            with open(path, "w", newline="") as f:
                table = csv.writer(f)
                table.writerow(["wall_s", "global_env_steps", *names])
                for row in group_rows:
                    table.writerow([f"{row.wall_s:.6f}", row.step, *(_cell(row.values.get(n)) for n in names)])
            written[run].append(path)
    return written


def _cell(value: float | None) -> str:
    if value is None:
        return ""
    return str(int(value)) if float(value).is_integer() else repr(float(value))
