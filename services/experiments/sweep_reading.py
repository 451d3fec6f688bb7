"""What results.md adds below its tables to read them by: the runs whose curves lack scheduled evaluations, the
final returns the off-grid rule changed, a late-window score that does not hinge on the last 3 evaluations, and
how many seeds a difference of the observed size would need.

The late window: a run's scheduled evaluations from LATE_FROM of its last env step on (140k-200k of a 200k
run), their plain mean (a missing one is left out, not interpolated, and the report says how many it had).
Per variant the seeds' mean with the same interval as the final return's (rliable's bootstrap; with
FEW_SEEDS or fewer, the seeds' min-max). The seeds needed: ``stats.seeds_for_power``, from the runs' pooled
spread, for each variant against each baseline, on the final return and on the late window.
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from services.experiments import stats

if TYPE_CHECKING:
    from services.experiments.run_result import RunResult

LATE_FROM = 0.7  # the late window starts at 70% of a run's last env step: 140k of 200k


def late_window(run: "RunResult") -> list[float]:
    """The mean returns of a run's scheduled evaluations from LATE_FROM of its last env step on."""
    if not run.evals:
        return []
    start = LATE_FROM * run.evals[-1].env_steps
    return [p.mean_return for p in run.scheduled if p.env_steps >= start]


def late_window_slots(run: "RunResult") -> int:
    """How many scheduled evaluations the late window should hold: those it has and those the curve lacks."""
    start = LATE_FROM * run.evals[-1].env_steps
    return len(late_window(run)) + sum(1 for step in run.missing_scheduled if step >= start)


def off_grid_changes(results: list["RunResult"]) -> list[tuple["RunResult", float]]:
    """The runs whose final return the off-grid rule changed, each with what it would be with every evaluation
    of its curve counted."""
    out = []
    for r in results:
        if r.evals:
            counted = dataclasses.replace(r, eval_interval=None).final_return
            if not np.isclose(counted, r.final_return, rtol=0, atol=1e-9):
                out.append((r, counted))
    return out


def finished_by_variant(results: list["RunResult"]) -> dict[tuple[str, str], list["RunResult"]]:
    """(env, variant) -> its finished runs with evaluations, the runs the variant table counts."""
    groups: dict[tuple[str, str], list["RunResult"]] = {}
    for r in results:
        if r.evals and r.finished:
            groups.setdefault((r.env_id, r.variant), []).append(r)
    return dict(sorted(groups.items()))


def variant_interval(values: dict[str, list[float]]) -> dict[str, stats.Interval]:
    """Each variant's mean with the report's interval: rliable's bootstrap, or the min-max without rliable."""
    if stats.available():
        return {v: s.mean for v, s in stats.variant_stats(values).items()}
    return {v: stats.Interval(float(np.mean(x)), float(np.min(x)), float(np.max(x))) for v, x in values.items()}


def missing_lines(results: list["RunResult"]) -> list[str]:
    """A sentence naming each run whose curve lacks scheduled evaluations (none: no sentence)."""
    gaps = [f"{r.run} at {' and '.join(f'{s:,}' for s in r.missing_scheduled)}" for r in results if r.missing_scheduled]
    if not gaps:
        return []
    return ["", "Scheduled evaluations missing from a run's curve (every `train.eval_interval` env steps up to its "
                "last; runs.csv's `missing_evals`): " + "; ".join(gaps) + ". Such a run's final return is the mean "
                "of the last scheduled evaluations it has, its mean over the run interpolates across the gap, and its "
                "late-window mean leaves them out."]


def off_grid_lines(results: list["RunResult"]) -> list[str]:
    """A sentence naming each final return the off-grid rule changed, from what to what."""
    changes = off_grid_changes(results)
    if not changes:
        return []
    named = "; ".join(f"{r.run} {counted:.1f} -> {r.final_return:.1f}" for r, counted in changes)
    return ["", f"Leaving the off-grid evaluations out changed {len(changes)} final return"
                f"{'s' if len(changes) > 1 else ''} (every evaluation of the curve counted -> scheduled ones only): "
                f"{named}."]


def late_window_lines(results: list["RunResult"], with_stats: bool) -> list[str]:
    """The late-window table: per variant the seeds' mean with its interval, and each seed's."""
    groups = finished_by_variant(results)
    if not groups:
        return []
    interval = "95% CI" if with_stats else "min, max"
    lines = ["", "Late window, a score that rests on more evaluations than the final return's: the mean of each run's "
                 f"scheduled evaluations from "
                 f"{LATE_FROM:.0%} of its last env step on; per variant the seeds' mean [{interval}]:", "",
             f"| env | variant | seeds | late window | late-window mean [{interval}] | per seed (seed: mean) |",
             "|---|---|---|---|---|---|"]
    for env_id in sorted({env for env, _ in groups}):
        mine = {v: runs for (env, v), runs in groups.items() if env == env_id}
        means = variant_interval({v: [float(np.mean(late_window(r))) for r in runs] for v, runs in mine.items()})
        for variant, runs in mine.items():
            last = runs[0].evals[-1].env_steps
            per_seed = ", ".join(f"{r.seed}: {np.mean(late_window(r)):.1f}{seed_count(r)}" for r in runs)
            lines.append(f"| {env_id} | {variant} | {len(runs)} | {LATE_FROM * last:,.0f}-{last:,} | "
                         f"{means[variant]} | {per_seed} |")
    return lines


def seed_count(run: "RunResult") -> str:
    """`` (5 of 7 evaluations)`` where the late window lacks some, else nothing."""
    have, slots = len(late_window(run)), late_window_slots(run)
    return "" if have == slots else f" ({have} of {slots} evaluations)"


def power_lines(results: list["RunResult"], baselines: tuple[str, ...]) -> list[str]:
    """Per variant X and baseline Y, on the final return and the late window: X - Y, the pooled SD and the seeds
    per variant a two-sided test at ALPHA would need for POWER against a true difference of that size."""
    groups = finished_by_variant(results)
    scores = {key: {"final return": [r.final_return for r in runs],
                    "late-window mean": [float(np.mean(late_window(r))) for r in runs]} for key, runs in groups.items()}
    rows = []
    for (env_id, x), (_, y) in ((a, b) for a in scores for b in scores if a[0] == b[0] and b[1] in baselines):
        if x == y or (x in baselines and baselines.index(x) < baselines.index(y)):
            continue  # the two baselines once: the later one against the earlier
        for statistic, values in scores[(env_id, x)].items():
            need = stats.seeds_for_power(values, scores[(env_id, y)][statistic])
            if need is not None:
                rows.append(f"| {env_id} | {x} | {y} | {statistic} | {need.difference:+.1f} | {need.pooled_sd:.1f} | "
                            f"{need.seeds_text()} |")
    if not rows:
        return []
    return ["", f"Seeds per variant a difference of the observed size would need, at {stats.POWER:.0%} power in a "
                f"two-sided test at alpha {stats.ALPHA} (normal approximation, n = 2 (z_{1 - stats.ALPHA / 2} + "
                f"z_{stats.POWER})^2 sd^2 / (X - Y)^2 per variant, sd the two variants' pooled sample SD over their "
                "seeds; at a few seeds a t-test needs somewhat more):", "",
            "| env | X | Y | statistic | X - Y | pooled SD | seeds per variant |", "|---|---|---|---|---|---|---|",
            *rows]


def reading_lines(results: list["RunResult"], baselines: tuple[str, ...], with_stats: bool) -> list[str]:
    """Everything this module adds to results.md, in order."""
    return [*missing_lines(results), *off_grid_lines(results), *late_window_lines(results, with_stats),
            *power_lines(results, baselines)]
