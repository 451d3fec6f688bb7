"""The Fourier side of SPF: the discounted DTFT, its TD-style target, and the inverse used for recovery.

Conventions (SPF_PAPER.md): w_k = 2*pi*k/L, k = 0..K-1 with K = L//2 + 1 (real signals have a
conjugate-symmetric spectrum, so the upper half is implied). The predicted quantity at (s_t, a_t)
is F_t[k] = sum_n gamma^n exp(-j w_k n) s_{t+n+1}; it satisfies F_t = s_{t+1} + Gamma F_{t+1} with
Gamma = gamma * diag(exp(-j w_k)), which is what lets SPF learn it without storing futures.

Functions accept numpy arrays or torch tensors and return the same kind.
"""
from __future__ import annotations

import math

import numpy as np
import torch

Array = np.ndarray | torch.Tensor


def num_rows(L: int) -> int:
    """K, the number of predicted frequency rows for L sample points."""
    return L // 2 + 1


def frequencies(L: int) -> np.ndarray:
    """w_k = 2*pi*k/L for k = 0..K-1."""
    return 2.0 * math.pi * np.arange(num_rows(L)) / L


def gamma_matrix(gamma: float, L: int) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal of Gamma as (Gamma_re, Gamma_im), each [K]: gamma*cos(w_k) and -gamma*sin(w_k)."""
    w = frequencies(L)
    return gamma * np.cos(w), -gamma * np.sin(w)


def discounted_dtft(seq: Array, gamma: float, L: int) -> Array:
    """Complex [K, D]: row k = sum_n gamma^n exp(-2j*pi*k*n/L) seq[n], for a finite real seq [T, D]."""
    if isinstance(seq, torch.Tensor):
        T = seq.shape[0]
        n = torch.arange(T, dtype=torch.float64, device=seq.device)
        k = torch.arange(num_rows(L), dtype=torch.float64, device=seq.device)
        phase = torch.exp(-2j * math.pi * torch.outer(k, n) / L) * (gamma ** n)
        out_dtype = torch.complex64 if seq.dtype == torch.float32 else torch.complex128
        return (phase @ seq.to(torch.complex128)).to(out_dtype)
    seq = np.asarray(seq)
    n = np.arange(seq.shape[0])
    k = np.arange(num_rows(L))
    phase = np.exp(-2j * np.pi * np.outer(k, n) / L) * (gamma ** n)
    return phase @ seq


def fourier_td_target(next_state: Array, next_re: Array, next_im: Array, gamma: float, L: int,
                      not_done: Array) -> tuple[Array, Array]:
    """The SPF target (Y_re, Y_im), each [B, K, D].

    next_state [B, D] is s_{t+1}; next_re/next_im [B, K, D] are the target network's prediction at
    (s_{t+1}, a_{t+1}); not_done [B] is 1 - terminated (a time-limit truncation still bootstraps).
        Y_re = s_{t+1} + m (G_re F_re - G_im F_im),   Y_im = m (G_im F_re + G_re F_im)
    """
    g_re, g_im = gamma_matrix(gamma, L)
    if isinstance(next_re, torch.Tensor):
        g_re = torch.as_tensor(g_re, dtype=next_re.dtype, device=next_re.device)
        g_im = torch.as_tensor(g_im, dtype=next_re.dtype, device=next_re.device)
        m = torch.as_tensor(not_done, dtype=next_re.dtype, device=next_re.device).reshape(-1, 1, 1)
    else:
        m = np.asarray(not_done, dtype=np.float64).reshape(-1, 1, 1)
    g_re = g_re.reshape(1, -1, 1)
    g_im = g_im.reshape(1, -1, 1)
    y_re = next_state[:, None, :] + m * (g_re * next_re - g_im * next_im)
    y_im = m * (g_im * next_re + g_re * next_im)
    return y_re, y_im


def recover_states(pred_re: Array, pred_im: Array, gamma: float, L: int) -> Array:
    """Real [L, D] whose row n estimates s_{t+n+1}, from a predicted [K, D] spectrum at (s_t, a_t).

    The inverse DTFT over the full conjugate-symmetric spectrum (irfft) gives gamma^n s_{t+n+1}
    (plus aliasing of terms n + L, 2L, ..., damped by gamma^L); dividing by gamma^n undoes the discount.
    """
    if isinstance(pred_re, torch.Tensor):
        spectrum = torch.complex(pred_re.to(torch.float64), pred_im.to(torch.float64))
        seq = torch.fft.irfft(spectrum, n=L, dim=0)
        undiscount = gamma ** -torch.arange(L, dtype=torch.float64, device=seq.device)
        return (seq * undiscount[:, None]).to(pred_re.dtype)
    spectrum = np.asarray(pred_re) + 1j * np.asarray(pred_im)
    seq = np.fft.irfft(spectrum, n=L, axis=0)
    return seq * (gamma ** -np.arange(L, dtype=np.float64))[:, None]
