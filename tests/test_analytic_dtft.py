"""SPF's whole training path against a closed form: a damped oscillator s_{t+1} = A s_t.

The real replay ring, TD target (`fourier_td_target`), batch-statistics target networks with
EMA, and Adam train the predictor on episodes of the system; the prediction at held-out states
is compared with F(s) = (I - gamma e^{-j w_k} A)^{-1} A s and the recovered states s_{t+k}.

Measured on a 2-core CPU (seeds 0 and 1, 6,000 updates, gamma 0.9, L 64, small preset, BatchNorm):
  mse, no projection:      relative error 0.055 / 0.059, magnitude ratio 1.009 / 1.013, row cosine
                           > 0.99, recovered s_{t+1..t+5} within 0.12 of the state's std
  mse with projection:     relative error 0.092, magnitude ratio 1.029
  cosine, no projection:   relative error 3.7, magnitude ratio 3.8
  cosine + projection (the paper's default): the loss falls from -2.4 to -3.8 / -3.96 (-6 would be
                           every cosine 1), yet relative error 2.2-5.9, magnitude ratio 3-6, middle-row
                           cosine -0.03 / 0.04 (3,000 and 6,000 updates, seeds 0 and 1).
The cosine is blind to scale, so its TD fixed point is not unique: the loss is satisfied by a
prediction whose size drifts, and the target built from it points elsewhere than the truth.
Broken targets, same mse test (each fails `test_mse_td_training_converges_to_closed_form`):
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

pytestmark = pytest.mark.slow

GAMMA, L, EDGE = 0.9, 64, 8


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
    return loss, (re.double().numpy(), im.double().numpy()), closed_form_dtft(system.A, states, GAMMA, L), states, system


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


def test_mse_td_training_converges_to_closed_form():
    _, pred, true, states, system = train_on_oscillator("mse", projection=False, updates=6000)
    fit = compare_spectra(*pred, *true, EDGE)
    assert relative_error(pred, true) < 0.10
    assert 0.95 < fit.magnitude_ratio < 1.05
    assert fit.cos_all > 0.98
    std = np.concatenate([system.episode(s, 100) for s in states[:20]]).std()
    for i in range(16):
        recovered = recover_states(pred[0][i], pred[1][i], GAMMA, L)[:5]  # element k-1 / gamma^(k-1)
        actual = system.episode(states[i], 5)[1:]
        assert np.abs(recovered - actual).mean(1).max() < 0.2 * std, i


def test_paper_cosine_satisfies_its_loss_without_learning_the_closed_form():
    """The documented degeneracy, as a property: the cosine loss falls a long way from its own start
    while the prediction stays further from the truth than the untrained scale (relative error > 1;
    the mse run of the test above reaches < 0.1 on the same data).

    Measured on a 2-core AMD EPYC (AVX2), seeds 0-5, 3,000 updates: mean loss of the first 20 updates
    -2.30 .. -2.73, of the last 100 -3.59 .. -4.08 (a drop of 1.16 .. 1.73); relative error 2.72 .. 3.42.
    Asserted: a drop of at least 0.5 and an error above 1.0, each with a margin of 2x or more to the
    worst seed. A predictor that learns nothing (lr 1e-12, seed 0) drops by 0.02."""
    (first, last), pred, true, _, _ = train_on_oscillator("cosine", projection=True, updates=3000)
    assert last < first - 0.5
    assert relative_error(pred, true) > 1.0
