"""The Fourier math of SPF against direct sums."""
import numpy as np
import pytest
import torch

from spf_core.fourier import discounted_dtft, fourier_td_target, gamma_matrix, num_rows, recover_states


def random_walk(T: int, D: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(size=(T, D)), axis=0) * 0.1 + np.sin(np.arange(T) / 7.0)[:, None]


def test_discounted_dtft_matches_direct_sum():
    seq = random_walk(50, 3)
    gamma, L = 0.9, 16
    got = discounted_dtft(seq, gamma, L)
    assert got.shape == (num_rows(L), 3)
    for k in range(num_rows(L)):
        want = sum(gamma ** n * np.exp(-2j * np.pi * k * n / L) * seq[n] for n in range(50))
        np.testing.assert_allclose(got[k], want, rtol=1e-10, atol=1e-10)


def test_torch_and_numpy_agree():
    seq = random_walk(40, 4)
    np.testing.assert_allclose(discounted_dtft(torch.from_numpy(seq), 0.95, 32).numpy(),
                               discounted_dtft(seq, 0.95, 32), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("L", [128, 31])
def test_td_target_fixed_point_is_discounted_dtft(L):
    """F_t = s_{t+1} + Gamma F_{t+1} on a long deterministic sequence.

    Truncating the infinite sum after T terms leaves an error of at most gamma^T * max|s| / (1 - gamma);
    with gamma = 0.99, T = 4000 that is < 1e-12, so 1e-8 is a safe tolerance.
    """
    gamma, T, D = 0.99, 4000, 5
    states = random_walk(T + 10, D, seed=3)
    t = 2
    F_t = discounted_dtft(states[t + 1:], gamma, L)
    F_next = discounted_dtft(states[t + 2:], gamma, L)
    y_re, y_im = fourier_td_target(states[t + 1][None], F_next.real[None], F_next.imag[None], gamma, L, np.ones(1))
    np.testing.assert_allclose(y_re[0], F_t.real, atol=1e-8)
    np.testing.assert_allclose(y_im[0], F_t.imag, atol=1e-8)


def test_td_target_terminal_keeps_only_next_state():
    s = np.arange(6.0).reshape(2, 3)
    re = np.ones((2, num_rows(8), 3))
    y_re, y_im = fourier_td_target(s, re, re, 0.99, 8, np.array([0.0, 1.0]))
    np.testing.assert_allclose(y_re[0], np.broadcast_to(s[0], (num_rows(8), 3)))
    np.testing.assert_allclose(y_im[0], 0.0)
    assert not np.allclose(y_im[1], 0.0)


def test_td_target_torch_matches_numpy():
    rng = np.random.default_rng(1)
    s, re, im = rng.normal(size=(4, 3)), rng.normal(size=(4, 9, 3)), rng.normal(size=(4, 9, 3))
    nd = np.array([1.0, 0.0, 1.0, 1.0])
    want = fourier_td_target(s, re, im, 0.9, 16, nd)
    got = fourier_td_target(*(torch.from_numpy(x) for x in (s, re, im)), 0.9, 16, torch.from_numpy(nd))
    for g, w in zip(got, want):
        np.testing.assert_allclose(g.numpy(), w, atol=1e-12)


def test_gamma_matrix_is_gamma_times_unit_phasor():
    g_re, g_im = gamma_matrix(0.5, 8)
    np.testing.assert_allclose(g_re + 1j * g_im, 0.5 * np.exp(-2j * np.pi * np.arange(5) / 8))


@pytest.mark.parametrize("L,T", [(32, 32), (33, 20), (128, 100)])
def test_recover_states_inverts_discounted_dtft(L, T):
    seq = random_walk(T, 3, seed=L)
    F = discounted_dtft(seq, 0.97, L)
    rec = recover_states(F.real, F.imag, 0.97, L)
    assert rec.shape == (L, 3)
    np.testing.assert_allclose(rec[:T], seq, atol=1e-8)
    rec_t = recover_states(torch.from_numpy(F.real), torch.from_numpy(F.imag), 0.97, L)
    np.testing.assert_allclose(rec_t.numpy(), rec, atol=1e-9)



def test_float32_inputs_keep_float32_kinds_and_values():
    """A model's fp32 predictions: the torch paths compute in 64 bits and hand back the input's precision."""
    seq = random_walk(20, 3)
    F = discounted_dtft(torch.from_numpy(seq).float(), 0.9, 16)
    assert F.dtype == torch.complex64
    np.testing.assert_allclose(F.numpy(), discounted_dtft(seq, 0.9, 16), rtol=1e-5, atol=1e-5)
    want = recover_states(F.numpy().real, F.numpy().imag, 0.9, 16)
    rec = recover_states(F.real.contiguous(), F.imag.contiguous(), 0.9, 16)
    assert rec.dtype == torch.float32
    np.testing.assert_allclose(rec.numpy(), want, rtol=1e-5, atol=1e-5)


def test_td_target_takes_the_predictions_dtype_whatever_the_mask_is():
    rng = np.random.default_rng(2)
    s, re = torch.from_numpy(rng.normal(size=(2, 3))).float(), torch.from_numpy(rng.normal(size=(2, 5, 3))).float()
    for not_done in (np.array([1.0, 0.0]), torch.tensor([True, False])):
        y_re, y_im = fourier_td_target(s, re, re, 0.9, 8, not_done)
        assert y_re.dtype == y_im.dtype == torch.float32
        assert torch.equal(y_re[1], s[1].expand(5, 3))  # a terminated row is its next state alone


def test_every_torch_path_stays_on_its_inputs_device():
    """On the meta device (shapes without data) a constant built on the CPU instead of the inputs' device
    raises, as it would beside CUDA tensors: this checks the device plumbing on a CPU-only build."""
    meta = {"device": "meta"}
    B, L, D = 3, 8, 2
    K = num_rows(L)
    assert discounted_dtft(torch.zeros(L, D, **meta), 0.9, L).device.type == "meta"
    for not_done in (torch.ones(B, **meta), np.ones(B)):  # a mask from elsewhere joins the predictions' device
        y_re, y_im = fourier_td_target(torch.zeros(B, D, **meta), torch.zeros(B, K, D, **meta),
                                       torch.zeros(B, K, D, **meta), 0.9, L, not_done)
        assert y_re.device.type == y_im.device.type == "meta"
    assert recover_states(torch.zeros(K, D, **meta), torch.zeros(K, D, **meta), 0.9, L).device.type == "meta"

pytestmark = pytest.mark.quick  # sub-second unit tests: bash scripts/test.sh -m quick
