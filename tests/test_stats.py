"""The sweep report's statistics against what they are defined to be (rliable underneath)."""
import numpy as np
import pytest
from scipy import stats as scipy_stats

from services.experiments import stats

pytestmark = pytest.mark.filterwarnings("error::FutureWarning")  # a report prints its tables, not rliable's warnings


def test_mean_and_iqm_with_bootstrap_intervals_that_contain_them():
    rng = np.random.default_rng(0)
    finals = {"A": rng.normal(1000, 200, 8).tolist(), "B": [5.0, 5.0, 5.0]}
    out = stats.variant_stats(finals)
    a = out["A"]
    assert a.mean.point == pytest.approx(np.mean(finals["A"]))
    assert a.iqm.point == pytest.approx(scipy_stats.trim_mean(finals["A"], 0.25))
    assert a.mean.low < a.mean.point < a.mean.high and a.iqm.low < a.iqm.point < a.iqm.high
    assert out["B"].mean.low == out["B"].mean.high == 5.0  # no spread, no interval
    assert stats.variant_stats(finals)["A"].mean.low == a.mean.low  # seeded: the same report twice


def test_probability_of_improvement_counts_pairs_of_runs():
    finals = {"SAC-SPF": [3.0, 4.0, 5.0], "SAC-RAW": [1.0, 2.0, 4.5], "SAC-OFE": [10.0, 11.0, 12.0]}
    p = stats.probability_of_improvement(finals, ["SAC-RAW", "SAC-OFE"])
    # SPF > RAW in 7 of the 9 pairs (3>1, 3>2, 4>1, 4>2, 5>1, 5>2, 5>4.5); SPF > OFE in none
    assert p[("SAC-SPF", "SAC-RAW")].point == pytest.approx(7 / 9)
    assert p[("SAC-SPF", "SAC-OFE")].point == 0.0
    assert ("SAC-RAW", "SAC-RAW") not in p and p[("SAC-OFE", "SAC-RAW")].point == 1.0
    assert p[("SAC-SPF", "SAC-RAW")].low < 7 / 9 < p[("SAC-SPF", "SAC-RAW")].high


def test_one_run_of_a_variant_gives_no_probability_of_improvement_rather_than_a_certain_one():
    finals = {"SAC-SPF": [3.0], "SAC-RAW": [1.0], "SAC-OFE": [0.5, 2.0]}
    p = stats.probability_of_improvement(finals, ["SAC-RAW", "SAC-OFE"])
    assert p == {}  # one run against one: 1.00 [1.00, 1.00] would read as certainty


def test_with_three_seeds_the_mean_interval_is_the_min_max_and_the_iqm_the_mean():
    """What the report's few-seeds sentence says (FEW_SEEDS): at 3 seeds, at 4 no longer."""
    from services.experiments.sweep_report import FEW_SEEDS

    three, four = [1374.0, 1646.0, 1490.0], [1374.0, 1646.0, 1490.0, 1553.0]
    out = stats.variant_stats({"three": three, "four": four})
    assert (out["three"].mean.low, out["three"].mean.high) == (min(three), max(three)) and FEW_SEEDS == len(three)
    assert out["three"].iqm.point == pytest.approx(np.mean(three))
    assert min(four) < out["four"].mean.low and out["four"].mean.high < max(four)
    assert out["four"].iqm.point != pytest.approx(np.mean(four))


def test_seeds_for_power_is_the_normal_approximation_from_the_pooled_spread():
    """n = 2 (z_0.975 + z_0.8)^2 sd^2 / delta^2 per group, rounded up, sd pooled with ddof 1 (the report's formula),
    against scipy's quantiles; no difference needs no finite number, one run has no spread to pool."""
    x, y = [10.0, 12.0, 14.0, 20.0], [9.0, 10.0, 11.0]
    sd = np.sqrt((3 * np.var(x, ddof=1) + 2 * np.var(y, ddof=1)) / 5)
    z = scipy_stats.norm.ppf(0.975) + scipy_stats.norm.ppf(0.8)
    need = stats.seeds_for_power(x, y)
    assert need.difference == pytest.approx(4.0) and need.pooled_sd == pytest.approx(sd)
    assert need.seeds == int(np.ceil(2 * z ** 2 * sd ** 2 / 4.0 ** 2)) == 12 and need.seeds_text() == "12"
    assert stats.seeds_for_power(y, x).seeds == 12  # the sign of the difference does not matter
    z_90 = scipy_stats.norm.ppf(0.975) + scipy_stats.norm.ppf(0.9)
    assert stats.seeds_for_power(x, y, power=0.9).seeds == int(np.ceil(2 * z_90 ** 2 * sd ** 2 / 16))
    assert stats.seeds_for_power([1.0, 3.0], [3.0, 1.0]).seeds_text() == "-"
    assert stats.seeds_for_power([1.0], [2.0, 3.0]) is None
