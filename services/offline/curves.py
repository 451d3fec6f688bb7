"""Learning curves of recorded runs: evaluation return vs global env steps, seeds averaged per variant."""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from services.protocol import keys, messages
from services.recording.reader import (Recording, RecordingError, decoded, iter_messages, open_recording,
                                       topics_of_stream)

logger = logging.getLogger(__name__)


@dataclass
class RunCurve:
    """One run's evaluation history: mean deterministic return at each global env step."""

    path: Path
    label: str
    env_id: str
    steps: np.ndarray
    returns: np.ndarray


@dataclass
class VariantCurve:
    """Several runs (seeds) of one variant on one task, on a common step grid: mean and min-max band."""

    label: str
    env_id: str
    steps: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    runs: int


LABEL_FIELDS = ("variant", "algo", "aux", "run", "env")


def variant_label(recording: Recording, label_by: str = "variant") -> str:
    """The legend label of a run: ``SAC-SPF`` (variant, with ablations), ``SPF`` (aux), ``SAC`` (algo), the run
    id, the env id, or ``field=value`` for any dotted field of the resolved config (e.g. ``encoder.block``)."""
    cfg = recording.run_config()
    if label_by == "variant":
        agent = recording.config.get("agent", {})
        marks = [*(agent.get("ablations") or []),
                 *(variant_label(recording, f) for f in agent.get("variant_fields") or [])]
        base = f"{cfg.algo}-{cfg.aux.kind}".upper()
        return f"{base} ({', '.join(marks)})" if marks else base
    if label_by == "algo":
        return cfg.algo.upper()
    if label_by == "aux":
        return cfg.aux.kind.upper()
    if label_by == "run":
        return recording.run
    if label_by == "env":
        return cfg.train.env_id
    value: Any = cfg.model_dump(mode="json")
    for part in label_by.split("."):
        if not isinstance(value, dict) or part not in value:
            raise ValueError(f"--label-by {label_by!r}: use one of {', '.join(LABEL_FIELDS)} or a dotted config "
                             f"field such as aux.kind or encoder.block")
        value = value[part]
    return f"{label_by}={json.dumps(value) if not isinstance(value, str) else value}"


def run_curve(recording: Recording, label_by: str = "variant", metric: str | None = None) -> RunCurve:
    """The run's Eval messages as (env steps, mean return), sorted by steps; a repeated step keeps the last.

    With `metric`, the learner's metric of that name (e.g. ``future_cos_edge``) at each env step instead.
    """
    by_step = eval_by_step(recording) if metric is None else learner_metric_by_step(recording, metric)
    steps = np.array(sorted(by_step), dtype=np.int64)
    returns = np.array([by_step[s] for s in steps], dtype=np.float64)
    return RunCurve(recording.path, variant_label(recording, label_by), recording.run_config().train.env_id, steps,
                    returns)


def eval_by_step(recording: Recording) -> dict[int, float]:
    by_step: dict[int, float] = {}
    for _, msg in decoded(recording, iter_messages(recording.path, topics_of_stream(recording, "eval")), messages.Eval):
        if msg.returns:
            by_step[msg.env_steps] = float(np.mean(msg.returns))
    return by_step


def learner_metric_by_step(recording: Recording, metric: str) -> dict[int, float]:
    topics = [t for t in topics_of_stream(recording, "metrics") if keys.parse_key(t)[2] == keys.LEARNER_SERVICE]
    by_step: dict[int, float] = {}
    for _, msg in decoded(recording, iter_messages(recording.path, topics), messages.Metrics):
        if metric in msg.values and "env_steps" in msg.values:
            by_step[int(msg.values["env_steps"])] = float(msg.values[metric])
    return by_step


def aggregate_seeds(runs: list[RunCurve]) -> VariantCurve:
    """Mean, min and max over runs at every step any of them evaluated; a run only counts inside its own range."""
    grid = np.unique(np.concatenate([r.steps for r in runs]))
    stacked = np.stack([np.interp(grid, r.steps, r.returns, left=np.nan, right=np.nan) for r in runs])
    return VariantCurve(runs[0].label, runs[0].env_id, grid, np.nanmean(stacked, axis=0), np.nanmin(stacked, axis=0),
                        np.nanmax(stacked, axis=0), len(runs))


def merge_run_files(curves: list[RunCurve]) -> RunCurve:
    """One run recorded in several files (a restarted recorder opens a new one): union of its evaluations."""
    by_step: dict[int, float] = {}
    for curve in sorted(curves, key=lambda c: c.path.stat().st_mtime):
        by_step.update(zip(curve.steps.tolist(), curve.returns.tolist()))
    steps = np.array(sorted(by_step), dtype=np.int64)
    return RunCurve(curves[0].path, curves[0].label, curves[0].env_id, steps,
                    np.array([by_step[s] for s in steps], dtype=np.float64))


def learning_curves(paths: Iterable[str | Path], label_by: str = "variant",
                    metric: str | None = None) -> list[VariantCurve]:
    """One curve per (task, label), runs with the same label averaged as seeds; runs without evals are skipped.

    Files of the same run id are one run, not seeds: their evaluations are merged first.
    """
    paths = list(paths)
    by_run: dict[str, list[RunCurve]] = {}
    for path in dict.fromkeys(Path(p).resolve() for p in paths):  # a file named twice is still one run
        recording = open_recording(path)
        by_run.setdefault(recording.run, []).append(run_curve(recording, label_by, metric))
    groups: dict[tuple[str, str], list[RunCurve]] = {}
    for run, files in by_run.items():
        curve = merge_run_files(files)
        if len(curve.steps) == 0:
            logger.warning("run %s has no evaluations; left out of the curves", run)
            continue
        groups.setdefault((curve.env_id, curve.label), []).append(curve)
    if not groups:
        what = "an evaluation (spf/<run>/eval)" if metric is None else f"a learner metric {metric!r}"
        why = ""
        if metric is not None and metric.startswith("future_"):
            needs = max((learner_metric_by_step(open_recording(p), "future_needs_steps") for p in paths), key=len)
            longest = max((learner_metric_by_step(open_recording(p), "future_longest_episode") for p in paths), key=len)
            if needs:
                why = (f": the learner never measured it, no episode was long enough (a state needs "
                       f"{int(max(needs.values()))} steps after it; the longest had {int(max(longest.values()))})")
        raise RecordingError(f"none of the recordings holds {what}{why}")
    return [aggregate_seeds(runs) for _, runs in sorted(groups.items())]
