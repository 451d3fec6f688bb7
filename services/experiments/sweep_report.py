"""`spf sweep report`: results.md, the per-variant and per-run tables and the learning curves of a sweep,
made from its recordings alone (``<out>/*/*.mcap``, read through ``services.recording.reader``).

A report can gather several sources: sweeps' folders, folders of recordings, and the folders of earlier
reports (their runs.csv and curves/<run>.csv), so that runs whose recordings are gone (a lost disk, a sweep
split over machines) still count through what their report kept. A run found in recordings and in a report
is taken from the recordings; a run in two sources of the same kind is refused.

A run's score is the mean of its last FINAL_EVALS scheduled evaluations (every ``train.eval_interval`` env
steps, and the last one): an evaluation a stop made off that grid (code before the learner stopped doing so) is
kept in the curve CSV but neither scored nor drawn, so that where a run was interrupted does not change its score.
Its speed of learning is its mean return along the run (the area under the scheduled evaluations' curve over the
steps it spans: a sample-efficiency score that a fall at the very end does not decide). A variant's are over its
seeds', with rliable's confidence intervals and probabilities of improvement over BASELINES when it is installed. In a
sweep's folder only runs that finished (their done marker) count for the variants, in a folder of `spf up` runs
only those whose last evaluation is at their step budget; the others are listed as in progress.
"""
from __future__ import annotations

import csv
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from services.experiments import stats, sweep_reading
from services.experiments.code_identity import run_codes
from services.experiments.run_result import FINAL_EVALS, EvalPoint, RunResult
from services.experiments.sweep_plan import DONE_MARKER, SPEC_FILE
from services.launcher import format_duration
from services.offline.curves import RunCurve, VariantCurve, aggregate_seeds, variant_label
from services.protocol import messages
from services.recording import reader

FEW_SEEDS = 3  # at most this many seeds, a bootstrap interval of the mean is the min-max and the IQM the mean
BASELINES = ("SAC-RAW", "SAC-OFE")  # the report's probability of improvement is of every variant over these
RUNS_CSV, CURVES = "runs.csv", "curves"  # what a report writes, and what a later report reads back


RUN_COLUMNS = ["run", "env", "variant", "seed", "final_env_steps", "final_return", "wall_s", "files", "code",
               "finished"]
EVAL_INTERVAL = "eval_interval"  # a later runs.csv column: read when there (blank or absent: every evaluation counts)
MISSING_EVALS = "missing_evals"  # written, not read: RunResult.missing_scheduled, from the curve
CURVE_COLUMNS = ["env_steps", "policy_version", "mean_return", "min_return", "max_return", "episodes"]


def sweep_recordings(folder: Path) -> list[Path]:
    """``<folder>/<run>/*.mcap`` (not abandoned attempts), or the .mcap files in ``folder`` itself."""
    return sorted(folder.glob("*/*.mcap")) or sorted(folder.glob("*.mcap"))


def evals_of(recording: reader.Recording) -> list[EvalPoint]:
    """The evaluations (with episodes) one recording holds, in file order."""
    recorded = reader.iter_messages(recording.path, reader.topics_of_stream(recording, "eval"))
    return [EvalPoint(msg.env_steps, msg.policy_version, float(np.mean(msg.returns)), float(np.min(msg.returns)),
                      float(np.max(msg.returns)), len(msg.returns))
            for _, msg in reader.decoded(recording, recorded, messages.Eval) if msg.returns]


def merge_evals(files: list[list[EvalPoint]]) -> list[EvalPoint]:
    """One run's evaluations over its files in start order, by env step: where a step was evaluated in two
    files (before a kill and again after the resume), the later file's evaluation counts."""
    points = {p.env_steps: p for points in files for p in points}
    return [points[step] for step in sorted(points)]


def collect_results(paths: Iterable[Path]) -> list[RunResult]:
    """One result per run id: its evaluations over all its files (a later file wins at the same step), the
    wall time the recordings span (summed over files: a resumed run's pause does not count)."""
    by_run: dict[str, list[reader.Recording]] = {}
    for path in dict.fromkeys(Path(p) for p in paths):
        recording = reader.open_recording(path)
        by_run.setdefault(recording.run, []).append(recording)
    results = []
    for run, files in sorted(by_run.items()):
        files.sort(key=lambda r: r.inspection.start_ns)
        first = files[0]
        cfg = first.run_config()
        results.append(RunResult(run, cfg.train.env_id, variant_label(first), cfg.train.seed,
                                 [r.path for r in files], merge_evals([evals_of(r) for r in files]),
                                 sum(r.inspection.duration_s for r in files), run_codes(first.path.parent),
                                 eval_interval=cfg.train.eval_interval, total_steps=cfg.train.total_steps))
    return results


def results_of(folder: Path) -> list[RunResult]:
    """The runs of one source: its recordings when it has any, else the runs.csv of an earlier report."""
    paths = sweep_recordings(folder)
    if paths:
        results = collect_results(paths)
        mark_finished(folder, results)
        return results
    if (folder / RUNS_CSV).exists():
        return report_results(folder)
    raise reader.RecordingError(f"no recordings under {folder} (expected <run>/<run>-<time>.mcap) and no "
                                f"{RUNS_CSV} of an earlier report")


def report_results(folder: Path) -> list[RunResult]:
    """The runs an earlier report wrote down: a row of runs.csv each, its evaluations from curves/<run>.csv."""
    table = folder / RUNS_CSV
    rows = read_csv(table, RUN_COLUMNS)
    results = []
    for line, row in enumerate(rows, start=2):
        try:
            curve = folder / CURVES / f"{row['run']}.csv"
            evals = [EvalPoint(int(c["env_steps"]), int(c["policy_version"]), float(c["mean_return"]),
                               float(c["min_return"]), float(c["max_return"]), int(c["episodes"]))
                     for c in read_csv(curve, CURVE_COLUMNS)]
            results.append(RunResult(row["run"], row["env"], row["variant"], int(row["seed"]), [],
                                     evals, float(row["wall_s"]) if row["wall_s"] else None, row["code"].split(),
                                     row["finished"] == "yes", int(row.get(EVAL_INTERVAL) or 0) or None))
        except ValueError as exc:
            raise ValueError(f"{table}, line {line} (run {row['run']!r}): {exc}") from exc
    return results


def read_csv(path: Path, columns: list[str]) -> list[dict[str, str]]:
    """The rows of a report's CSV, refused with the file named when it is missing or lacks a column."""
    try:
        with open(path, newline="") as f:
            table = csv.DictReader(f)
            missing = [c for c in columns if c not in (table.fieldnames or [])]
            if missing:
                raise ValueError(f"{path} lacks the column(s) {', '.join(missing)}")
            return list(table)
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror}") from None


def gather_results(sources: Iterable[Path]) -> list[RunResult]:
    """Every run of every source, by run id; recordings win over a report, and two recordings or two reports
    of one run are refused (which one holds the truth is for the user to say)."""
    taken: dict[str, tuple[RunResult, Path]] = {}
    for folder in sources:
        for result in results_of(folder):
            if result.run in taken:
                earlier, where = taken[result.run]
                if bool(earlier.files) == bool(result.files):  # files: the run's recordings (none: from a report)
                    raise ValueError(f"run {result.run} is in both {where} and {folder}: name one of them")
                if earlier.files:
                    continue
            taken[result.run] = (result, folder)
    return [taken[run][0] for run in sorted(taken)]


@dataclass
class VariantSummary:
    env_id: str
    variant: str
    runs: int
    final_step: int
    mean: float
    low: float
    high: float
    wall_s: list[float | None]
    finals: list[float] = field(default_factory=list)
    # each seed's mean return along the run (RunResult.mean_over_run)
    over_run: list[float] = field(default_factory=list)
    stats: object | None = None  # stats.VariantStats of the finals when rliable is installed
    over_run_stats: object | None = None  # and of over_run

    @property
    def mean_over_run(self) -> float:
        """The seeds' mean of their mean return along the run."""
        return float(np.mean(self.over_run))


def summarise(results: list[RunResult]) -> list[VariantSummary]:
    groups: dict[tuple[str, str], list[RunResult]] = {}
    for r in results:
        if r.final is not None and r.finished:
            groups.setdefault((r.env_id, r.variant), []).append(r)
    out = []
    for (env_id, variant), runs in sorted(groups.items()):
        finals = np.array([r.final_return for r in runs])
        out.append(VariantSummary(env_id, variant, len(runs), min(r.final.env_steps for r in runs),
                                  float(finals.mean()), float(finals.min()), float(finals.max()),
                                  [r.wall_s for r in runs], finals.tolist(), [r.mean_over_run for r in runs]))
    if stats.available():
        for env_id in {s.env_id for s in out}:
            mine = [s for s in out if s.env_id == env_id]
            finals_stats = stats.variant_stats({s.variant: s.finals for s in mine}).values()
            over_run_stats = stats.variant_stats({s.variant: s.over_run for s in mine}).values()
            for s, v, w in zip(mine, finals_stats, over_run_stats):
                s.stats, s.over_run_stats = v, w
    return out


def improvements(summaries: list[VariantSummary]) -> dict[tuple[str, str, str], "stats.Interval"]:
    """(env, X, Y) -> P(X > Y) with its CI, for Y in BASELINES (rliable; empty without it)."""
    if not stats.available():
        return {}
    out = {}
    for env_id in sorted({s.env_id for s in summaries}):
        finals = {s.variant: s.finals for s in summaries if s.env_id == env_id}
        improvements = stats.probability_of_improvement(finals, list(BASELINES))
        out.update({(env_id, x, y): p for (x, y), p in improvements.items()})
    return out


@dataclass
class Report:
    markdown: Path
    variants_csv: Path
    runs_csv: Path
    figure: Path | None
    curves: list[Path]
    summaries: list[VariantSummary]
    results: list[RunResult]


def write_report(sources: str | Path | Iterable[str | Path], dest: str | Path | None = None) -> Report:
    """results.md, results.csv (per variant), runs.csv (per run), curves/<run>.csv, curves.png in ``dest``
    (default: the first source), from one source or several (see the module's docstring)."""
    folders = [Path(sources)] if isinstance(sources, (str, Path)) else [Path(s) for s in sources]
    dest = Path(dest) if dest is not None else folders[0]
    results = gather_results(folders)
    summaries = summarise(results)
    dest.mkdir(parents=True, exist_ok=True)
    curve_files = [write_curve(dest / CURVES / f"{r.run}.csv", r) for r in results]
    variants_csv = write_variants_csv(dest / "results.csv", summaries)
    runs_csv = write_runs_csv(dest / RUNS_CSV, results)
    figure, better = draw_figures(results, summaries, dest)
    markdown = dest / "results.md"
    markdown.write_text(results_markdown(folders, summaries, results, figure, dest, better))
    return Report(markdown, variants_csv, runs_csv, figure, curve_files, summaries, results)


def mark_finished(folder: Path, results: list[RunResult]) -> None:
    """In a sweep's folder a run without its done marker is still running or to be resumed: its numbers so far
    stay out of the variant table. A folder of recordings alone (`spf up` runs, a batch system's lines of `spf sweep
    plan`) has no markers: there a run has finished once its last evaluation is at its step budget (the learner's
    last evaluation is at the budget), so a job stopped short of it (a time limit, a preemption) is in progress."""
    for r in results:
        if (folder / SPEC_FILE).exists():
            r.finished = (folder / r.run / DONE_MARKER).exists()
        else:
            r.finished = r.final is not None and r.total_steps is not None and r.final.env_steps >= r.total_steps


def write_csv(path: Path, header: list[str], rows: Iterable[list]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        table = csv.writer(f)
        table.writerow(header)
        table.writerows(rows)
    return path


def write_curve(path: Path, result: RunResult) -> Path:
    """``curves/<run>.csv``: every evaluation of one run, by env step (what curves.png draws, as numbers)."""
    return write_csv(path, CURVE_COLUMNS,
                     ([p.env_steps, p.policy_version, f"{p.mean_return:.3f}", f"{p.min_return:.3f}",
                       f"{p.max_return:.3f}", p.episodes] for p in result.evals))


def write_variants_csv(path: Path, summaries: list[VariantSummary]) -> Path:
    """``results.csv``: a row per variant; the confidence-interval columns are empty without rliable."""
    return write_csv(path, ["env", "variant", "runs", "final_env_steps", "final_return_mean", "final_return_min",
                            "final_return_max", "wall_s_mean", "mean_ci_low", "mean_ci_high", "iqm", "iqm_ci_low",
                            "iqm_ci_high", "mean_over_run", "mean_over_run_ci_low", "mean_over_run_ci_high"],
                     (variant_row(s) for s in summaries))


def variant_row(s: VariantSummary) -> list:
    ci = ([f"{x:.3f}" for x in (s.stats.mean.low, s.stats.mean.high, s.stats.iqm.point, s.stats.iqm.low,
                                s.stats.iqm.high)] if s.stats is not None else [""] * 5)
    over_run_ci = ([f"{s.over_run_stats.mean.low:.3f}", f"{s.over_run_stats.mean.high:.3f}"]
                   if s.over_run_stats is not None else ["", ""])
    return [s.env_id, s.variant, s.runs, s.final_step, f"{s.mean:.3f}", f"{s.low:.3f}", f"{s.high:.3f}",
            mean_known(s.wall_s), *ci, f"{s.mean_over_run:.3f}", *over_run_ci]


def mean_known(values: list[float | None]) -> str:
    known = [v for v in values if v is not None]
    return f"{np.mean(known):.1f}" if known else ""


def write_runs_csv(path: Path, results: list[RunResult]) -> Path:
    """``runs.csv``: a row per run, finished or not (a run with no evaluation yet has empty finals); blank
    files for a run read back from an earlier report, blank wall_s where it is unknown."""
    return write_csv(path, [*RUN_COLUMNS, EVAL_INTERVAL, MISSING_EVALS],
                     ([r.run, r.env_id, r.variant, r.seed, r.final.env_steps if r.final else "",
                       f"{r.final_return:.3f}" if r.final else "", "" if r.wall_s is None else f"{r.wall_s:.1f}",
                       len(r.files) or "", " ".join(r.codes), "yes" if r.finished else "no", r.eval_interval or "",
                       " ".join(map(str, r.missing_scheduled))]
                      for r in results))


def draw_figures(results: list[RunResult], summaries: list[VariantSummary], dest: Path) -> tuple[Path | None, dict]:
    """curves.png (the finished runs, as the variant table) once a variant has a final return, improvement.png
    when rliable gives P(X > Y); the curves' path (None: not drawn) and those probabilities, for results.md."""
    from services.offline import plots

    figure = None
    if summaries:
        figure = dest / "curves.png"
        plots.save_figure(plots.curves_figure(variant_curves(results)), figure)
    better = improvements(summaries)
    if better:
        plots.plot_improvements(better, dest / "improvement.png")
    return figure, better


def variant_curves(results: list[RunResult]) -> list[VariantCurve]:
    """Per (task, variant) the finished runs' scheduled evaluations, seeds averaged on a common step grid."""
    groups: dict[tuple[str, str], list[RunCurve]] = {}
    for r in results:
        if r.finished and r.evals:
            points = r.scheduled
            curve = RunCurve(Path(r.run), r.variant, r.env_id, np.array([p.env_steps for p in points]),
                             np.array([p.mean_return for p in points]))
            groups.setdefault((r.env_id, r.variant), []).append(curve)
    return [aggregate_seeds(runs) for _, runs in sorted(groups.items())]


def describe_sources(folders: list[Path], results: list[RunResult]) -> str:
    """``the recordings in `a` and `b``` / ``..., and an earlier report in `c```: where the runs came from."""
    has_recordings = {f: bool(sweep_recordings(f)) for f in folders}
    recorded = [f"`{f.resolve().name}`" for f in folders if has_recordings[f]]
    reports = [f"`{f.resolve().name}`" for f in folders if not has_recordings[f]]
    from_reports = sum(1 for r in results if not r.files)
    parts = [f"the recordings in {', '.join(recorded)}"] if recorded else []
    if reports:
        parts.append(f"the runs.csv and curves of an earlier report in {', '.join(reports)} ({from_reports} runs whose "
                     "recordings are gone)")
    return " and ".join(parts)


def definitions(folders: list[Path], summaries: list[VariantSummary], results: list[RunResult],
                with_stats: bool) -> str:
    """results.md's first paragraph: where the runs came from and what each number of its tables means."""
    text = (f"Generated by `spf sweep report` from {len(results)} runs: {describe_sources(folders, results)}. "
            f"Final return of a run: the mean of its last {FINAL_EVALS} scheduled deterministic-policy evaluations by "
            "the learner (each the mean over its episodes; scheduled: every `train.eval_interval` env steps and the "
            "last, not the ones an interrupted attempt made off that grid, which only its curve CSV keeps); per "
            "variant the mean and min-max over seeds")
    if not with_stats:
        text += "; `pip install -e \".[stats]\"` adds rliable's confidence intervals and probabilities of improvement"
    else:
        text += ("; mean and interquartile mean (IQM) with 95% stratified-bootstrap confidence intervals (rliable, "
                 f"{stats.BOOTSTRAP_REPS} resamples): with a handful of seeds these intervals are wide, and two "
                 "variants whose intervals overlap are not told apart; the mean over the run with the same interval")
        if any(s.runs <= FEW_SEEDS for s in summaries):
            text += (f". With {FEW_SEEDS} seeds or fewer the 95% interval of the mean is the seeds' min-max (a "
                     "resample that draws the lowest seed every time comes 1 in 27 times or more, above 2.5%) "
                     "and the IQM trims no seed, so it equals the mean")
    return text + (". Mean over the run: how fast a run learned, the area under its scheduled evaluations' curve "
                   "divided by the env steps it spans (its mean return along the run). Wall time: the time each "
                   "run's recordings span (`-`: not known).")


def results_markdown(folders: list[Path], summaries: list[VariantSummary], results: list[RunResult],
                     figure: Path | None, dest: Path, better: dict | None = None) -> str:
    with_stats = all(s.stats is not None for s in summaries)
    lines = [definitions(folders, summaries, results, with_stats), ""]
    head = "| env | variant | seeds | final env steps | final return mean | min | max |"
    rule = "|---|---|---|---|---|---|---|"
    if with_stats:
        head, rule = head + " mean [95% CI] | IQM [95% CI] |", rule + "---|---|"
    lines += [head + " mean over the run | wall time per run |", rule + "---|---|"]
    for s in summaries:
        walls = ", ".join(format_duration(w) for w in s.wall_s)
        cis = f" {s.stats.mean} | {s.stats.iqm} |" if with_stats else ""
        over_run = s.over_run_stats.mean if with_stats else f"{s.mean_over_run:.1f}"
        lines.append(f"| {s.env_id} | {s.variant} | {s.runs} | {s.final_step:,} | {s.mean:.1f} | {s.low:.1f} | "
                     f"{s.high:.1f} |{cis} {over_run} | {walls} |")
    if better:
        lines += ["", "Probability of improvement P(X > Y) over seeds (Mann-Whitney), with its 95% CI:", "",
                  "| env | X | Y | P(X > Y) [95% CI] |", "|---|---|---|---|"]
        for (env_id, x, y), p in sorted(better.items()):
            lines.append(f"| {env_id} | {x} | {y} | {p.point:.2f} [{p.low:.2f}, {p.high:.2f}] |")
        lines += ["", "![probability of improvement](improvement.png)"]
    lone = sorted(s.variant for s in summaries if s.runs < stats.MIN_RUNS_FOR_P)
    if with_stats and lone:
        lines += ["", f"No probability of improvement for {', '.join(lone)}: one run each, and P(X > Y) of one run "
                      f"against others is 0 or 1 with an interval of no width; it needs {stats.MIN_RUNS_FOR_P} seeds "
                      f"or more of both variants."]
    lines += run_table_lines(results)
    lines += sweep_reading.reading_lines(results, BASELINES, with_stats)
    if figure is not None:
        lines += ["", f"![learning curves]({os.path.relpath(figure, dest)})"]
    return "\n".join(lines) + "\n"


def run_table_lines(results: list[RunResult]) -> list[str]:
    """The report's table of runs, one row a run (a run still in progress is marked so)."""
    lines = ["", "| run | variant | seed | final env steps | final return | mean over the run | wall time | files "
                 "| code |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        final = r.final
        code = "-" if not r.codes else (r.codes[0] if len(r.codes) == 1 else "mixed: " + ", ".join(r.codes))
        code += "" if r.finished else " (in progress: not in the variant table)"
        lines.append(f"| {r.run} | {r.variant} | {r.seed} | {f'{final.env_steps:,}' if final else '-'} | "
                     f"{f'{r.final_return:.1f}' if final else '-'} | {f'{r.mean_over_run:.1f}' if final else '-'} | "
                     f"{format_duration(r.wall_s)} | {len(r.files) or '-'} | "
                     f"{code} |")
    return lines
