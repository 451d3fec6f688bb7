"""The yardstick of SPF's predictions: the empirical discounted DTFT of recorded episodes."""
import pytest
import numpy as np

from spf_core.fourier import discounted_dtft
from spf_core.prediction_quality import (RecentEpisodes, comparable_rows, compare_spectra, empirical_dtft,
                                         horizon_for)


def test_empirical_dtft_row_t_is_the_dtft_of_the_states_after_t():
    rng = np.random.default_rng(0)
    next_obs = rng.normal(size=(40, 3))
    re, im = empirical_dtft(next_obs, 0.9, 16)
    for t in (0, 7, 39):
        direct = discounted_dtft(next_obs[t:], 0.9, 16)
        np.testing.assert_allclose(re[t] + 1j * im[t], direct, atol=1e-12)


def test_only_rows_with_enough_future_are_compared_unless_the_episode_terminated():
    h = horizon_for(0.99, 0.05)
    assert 0.99 ** h <= 0.05 < 0.99 ** (h - 1)
    assert len(comparable_rows(1000, False, 0.99, 0.05)) == 1000 - h + 1
    assert len(comparable_rows(50, False, 0.99, 0.05)) == 0
    assert len(comparable_rows(50, True, 0.99, 0.05)) == 50


def test_compare_spectra_scores_truth_one_and_a_scaled_copy_by_its_scale():
    rng = np.random.default_rng(1)
    re, im = empirical_dtft(rng.normal(size=(30, 4)), 0.9, 16)
    exact = compare_spectra(re, im, re, im, edge=2)
    assert np.allclose([exact.cos_edge, exact.cos_mid, exact.cos_row0, exact.cos_all], 1.0)
    assert np.isclose(exact.magnitude_ratio, 1.0)
    half = compare_spectra(0.5 * re, 0.5 * im, re, im, edge=2)
    assert np.isclose(half.cos_all, 1.0) and np.isclose(half.magnitude_ratio, 0.5)
    flipped = compare_spectra(re, -im, re, im, edge=2)
    # Re rows still agree (+1), Im rows point the other way (-1): the middle rows average to about 0.
    assert abs(flipped.cos_mid) < 0.05 and np.isclose(flipped.cos_row0, 1.0)  # Im row 0 of a real signal is 0


def test_recent_episodes_assembles_interleaved_streams_and_keeps_the_last():
    eps = RecentEpisodes(keep=2)
    def rows(n, start, ep, end=None):
        obs = np.arange(start, start + n, dtype=np.float32)[:, None]
        term, trunc = np.zeros(n, bool), np.zeros(n, bool)
        if end == "term":
            term[-1] = True
        elif end == "trunc":
            trunc[-1] = True
        return obs, obs, obs + 1, term, trunc, np.full(n, ep)
    eps.add("a", *rows(3, 0, 0))
    eps.add("b", *rows(2, 100, 0, "term"))
    eps.add("a", *rows(2, 3, 0, "trunc"))
    assert [len(e.obs) for e in eps.completed] == [2, 5]
    assert eps.completed[0].terminated and not eps.completed[1].terminated
    np.testing.assert_array_equal(eps.completed[1].obs[:, 0], np.arange(5))
    eps.add("b", *rows(4, 200, 1, "term"))
    assert [len(e.obs) for e in eps.completed] == [5, 4]


pytestmark = pytest.mark.quick  # sub-second unit tests: bash scripts/test.sh -m quick
