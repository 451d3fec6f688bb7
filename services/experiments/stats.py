"""The sweep report's statistics, with rliable (Agarwal et al. 2021, the field's standard for few runs).

Per variant: the mean and the interquartile mean (IQM) of the runs' final returns with 95%
stratified-bootstrap confidence intervals; between variants: the probability of improvement
P(X > Y) (Mann-Whitney over runs) with its interval. One task per sweep, so each score matrix is
[runs, 1]. With 3 seeds the intervals are wide: they say how little 3 seeds can tell apart.

rliable comes with the ``stats`` extra (``pip install -e ".[stats]"``); without it the report
leaves these columns out and says how to get them. The seeds a difference would need (``seeds_for_power``)
come without it.
"""
from __future__ import annotations

import contextlib
import math
import warnings
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

# rliable's default is 50,000: 2,000 keep a report under a few seconds, CIs to ~0.01 of their width
BOOTSTRAP_REPS = 2000
CONFIDENCE = 0.95
SEED = 0  # the bootstrap's random state: the same recordings give the same report
MIN_RUNS_FOR_P = 2  # P(X > Y) of one run against one has a bootstrap interval of no width ([1, 1]): not given


@dataclass
class Interval:
    point: float
    low: float
    high: float

    def __str__(self) -> str:
        return f"{self.point:.1f} [{self.low:.1f}, {self.high:.1f}]"


@dataclass
class VariantStats:
    mean: Interval
    iqm: Interval


def available() -> bool:
    try:
        import rliable  # noqa: F401
    except ImportError:
        return False
    return True


def _library():
    from rliable import library, metrics

    return library, metrics


@contextlib.contextmanager
def _seeded():
    """rliable draws its resamples from numpy's global generator: seed it for the report, then put it back.

    rliable hands its RandomState to arch's bootstrap under the keyword arch deprecates (a FutureWarning per
    call in every report); the draws are the same, so that one warning is silenced here."""
    saved = np.random.get_state()
    np.random.seed(SEED)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
            yield np.random.RandomState(SEED)
    finally:
        np.random.set_state(saved)


def variant_stats(finals: dict[str, list[float]]) -> dict[str, VariantStats]:
    """Mean and IQM of each variant's final returns, each with its 95% stratified-bootstrap CI."""
    library, metrics = _library()
    scores = {v: np.asarray(x, dtype=np.float64).reshape(-1, 1) for v, x in finals.items()}
    aggregate = lambda x: np.array([metrics.aggregate_mean(x), metrics.aggregate_iqm(x)])  # noqa: E731
    with _seeded() as rng:
        points, intervals = library.get_interval_estimates(scores, aggregate, reps=BOOTSTRAP_REPS,
                                                           confidence_interval_size=CONFIDENCE, random_state=rng)
    return {v: VariantStats(Interval(points[v][0], intervals[v][0][0], intervals[v][1][0]),
                            Interval(points[v][1], intervals[v][0][1], intervals[v][1][1])) for v in scores}


def probability_of_improvement(finals: dict[str, list[float]], baselines: list[str]) -> dict[tuple[str, str], Interval]:
    """P(X > Y) with its 95% CI for every variant X over each baseline Y present (X != Y), both with at least
    MIN_RUNS_FOR_P runs (with one, resampling cannot vary the runs: the interval would claim a certainty)."""
    library, metrics = _library()
    enough = {v for v, x in finals.items() if len(x) >= MIN_RUNS_FOR_P}
    pairs = {f"{x}|{y}": (np.asarray(finals[x], np.float64).reshape(-1, 1),
                          np.asarray(finals[y], np.float64).reshape(-1, 1))
             for y in baselines if y in enough for x in sorted(enough) if x != y}
    if not pairs:
        return {}
    with _seeded() as rng:
        points, intervals = library.get_interval_estimates(pairs, metrics.probability_of_improvement,
                                                           reps=BOOTSTRAP_REPS, confidence_interval_size=CONFIDENCE,
                                                           random_state=rng)
    return {tuple(k.split("|")): Interval(float(points[k]), *(float(x) for x in np.ravel(intervals[k])))
            for k in pairs}


POWER, ALPHA = 0.8, 0.05  # the seeds a difference would need: at this power, in a two-sided test at this level


@dataclass
class SeedsNeeded:
    difference: float  # mean(x) - mean(y)
    pooled_sd: float  # the two samples' pooled sample standard deviation
    seeds: float  # per variant, at least 2 (math.inf: no difference to find)

    def seeds_text(self) -> str:
        return "-" if math.isinf(self.seeds) else f"{self.seeds:,.0f}"


def seeds_for_power(x: list[float], y: list[float], power: float = POWER, alpha: float = ALPHA) -> SeedsNeeded | None:
    """Seeds per variant a two-sided test at ``alpha`` needs to find, with probability ``power``, a true
    difference of the observed size mean(x) - mean(y) given the observed spread: the normal approximation
    n = 2 (z_{1-alpha/2} + z_{power})^2 sd^2 / delta^2, rounded up, sd the pooled sample SD (ddof 1). None with
    fewer than 2 runs of either (no spread to pool)."""
    if len(x) < 2 or len(y) < 2:
        return None
    a, b = np.asarray(x, np.float64), np.asarray(y, np.float64)
    delta = float(a.mean() - b.mean())
    sd = math.sqrt(((len(a) - 1) * a.var(ddof=1) + (len(b) - 1) * b.var(ddof=1)) / (len(a) + len(b) - 2))
    z = NormalDist().inv_cdf(1 - alpha / 2) + NormalDist().inv_cdf(power)
    seeds = math.inf if delta == 0 else max(2, math.ceil(2 * z ** 2 * sd ** 2 / delta ** 2))
    return SeedsNeeded(delta, sd, seeds)
