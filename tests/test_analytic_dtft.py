"""SPF's whole training path against a closed form: a damped oscillator s_{t+1} = A s_t.

The real replay ring, TD target (`fourier_td_target`), batch-statistics target networks with
EMA, and Adam train the predictor on episodes of the system; the prediction at held-out states
is compared with F(s) = (I - gamma e^{-j w_k} A)^{-1} A s and the recovered states s_{t+k}.

Every learned number is asserted on each of seeds 0, 1, 2 (the same data for both distances: a seed fills the
replay ring). Measured 2026-12-24 on a 2-core AMD EPYC (AVX2), one thread each, with
`PYTHONPATH=. python -m pytest tests/test_analytic_dtft.py` and the same runs at other lengths:
  mse, no projection, 3,000 updates:  relative error 0.147 / 0.132 / 0.131, magnitude ratio 1.077 / 1.073 /
                           1.052, row cosine > 0.986, recovered s_{t+1..t+5} within 0.25 of the state's std
                           (2,000 updates: relative error 0.15-0.17; 6,000: 0.055 / 0.059, seeds 0, 1)
  cosine + projection (the paper's default), 1,000 updates: the loss falls from -2.3..-2.4 to -3.9..-4.3,
                           yet relative error 2.49-2.53 (3,000 updates, seeds 0-5: 2.72-3.42), magnitude
                           ratio 2.4-2.5, row cosine 0.15-0.17: 17x the mse run's error on the same data.
The cosine is blind to scale, so its TD fixed point is not unique: the loss is satisfied by a
prediction whose size drifts, and the target built from it points elsewhere than the truth.
Broken targets (6,000 updates, seed 0; each fails `test_mse_td_training_converges_to_closed_form`):
  zero bootstrap (Y = s_{t+1}):  relative error 0.88, magnitude ratio 0.44
  imaginary part sign flipped:   relative error 1.24, middle-row cosine 0.00
  gamma 0.81 instead of 0.9:     relative error 0.32, magnitude ratio 0.79
"""
import numpy as np
import pytest
import torch

from spf_core.analytic import LinearSystem, closed_form_dtft, train_spf_on_system
from spf_core.fourier import recover_states
from spf_core.prediction_quality import compare_spectra

# slow; both fixtures' runs are made once, in one worker (pytest -n)
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("analytic-dtft")]

GAMMA, L, EDGE = 0.9, 64, 8
SEEDS = (0, 1, 2)


def train_on_oscillator(distance: str, projection: bool, updates: int, seed: int = 0):
    """Train an SPF aux task on the system's episodes; return ((first, last) mean losses, prediction, truth,
    test states, system)."""
    torch.set_num_threads(1)  # tiny networks: a second thread only adds contention
    system = LinearSystem()
    aux, first, last = train_spf_on_system(system, distance, projection, updates, seed, GAMMA, L, EDGE)
    loss = (first, last)
    states = system.initial_states(256, np.random.default_rng(99))
    aux.eval()
    with torch.no_grad():
        re, im = aux.predict(torch.tensor(states, dtype=torch.float32), torch.zeros(len(states), system.act_dim))
    expected = closed_form_dtft(system.A, states, GAMMA, L)
    return loss, (re.double().numpy(), im.double().numpy()), expected, states, system


def relative_error(pred, true) -> float:
    (pre, pim), (tre, tim) = pred, true
    err = ((pre - tre) ** 2 + (pim - tim) ** 2).sum((1, 2))
    return float(np.sqrt(err / (tre ** 2 + tim ** 2).sum((1, 2))).mean())


def test_closed_form_is_the_dtft_of_the_rolled_out_sequence():
    system = LinearSystem()
    s0 = np.array([[1.3, -0.4]])
    seq = system.episode(s0[0], 400)[1:]  # s_1 .. s_400: gamma^400 is negligible
    n = np.arange(len(seq))
    k = np.arange(L // 2 + 1)
    direct = (np.exp(-2j * np.pi * np.outer(k, n) / L) * GAMMA ** n) @ seq
    re, im = closed_form_dtft(system.A, s0, GAMMA, L)
    np.testing.assert_allclose(re[0] + 1j * im[0], direct, atol=1e-10)


@pytest.fixture(scope="module")
def mse_fits():
    return {seed: train_on_oscillator("mse", projection=False, updates=3000, seed=seed) for seed in SEEDS}


@pytest.fixture(scope="module")
def cosine_fits():
    return {seed: train_on_oscillator("cosine", projection=True, updates=1000, seed=seed) for seed in SEEDS}


@pytest.mark.parametrize("seed", SEEDS)
def test_mse_td_training_converges_to_closed_form(mse_fits, seed):
    _, pred, true, states, system = mse_fits[seed]
    fit = compare_spectra(*pred, *true, EDGE)
    assert relative_error(pred, true) < 0.25
    assert 0.9 < fit.magnitude_ratio < 1.15
    assert fit.cos_all > 0.97
    std = np.concatenate([system.episode(s, 100) for s in states[:20]]).std()
    for i in range(16):
        recovered = recover_states(pred[0][i], pred[1][i], GAMMA, L)[:5]  # element k-1 / gamma^(k-1)
        actual = system.episode(states[i], 5)[1:]
        assert np.abs(recovered - actual).mean(1).max() < 0.5 * std, i


@pytest.mark.parametrize("seed", SEEDS)
def test_paper_cosine_satisfies_its_loss_yet_fits_far_worse_than_mse_on_the_same_data(cosine_fits, mse_fits, seed):
    """The documented degeneracy, as a comparison: the cosine loss falls a long way from its own start while
    its prediction stays further from the truth than the untrained scale, and more than 5x further than the
    mse run's on the same episodes (17x measured; a broken target that spoils the mse fit closes the gap).
    A predictor that learns nothing (lr 1e-12, seed 0, 3,000 updates) drops by 0.02."""
    (first, last), pred, true, _, _ = cosine_fits[seed]
    _, mse_pred, _, _, _ = mse_fits[seed]
    assert last < first - 0.5
    assert relative_error(pred, true) > 1.0
    assert relative_error(pred, true) > 5 * relative_error(mse_pred, true)
