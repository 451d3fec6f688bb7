"""How well an SPF predictor knows the real future, not only its own TD target.

The SPF loss compares the prediction with a bootstrapped target, so a low loss can hide a
predictor that never approaches the discounted DTFT of the states that actually follow (the
cosine is blind to scale). Here the truth is the *empirical* discounted DTFT of recorded
episodes, computed by the same recursion backwards over each episode:

    F_t = s_{t+1} + Gamma F_{t+1},   F_{T-1} = s_T

It is exact for a terminated episode and truncated elsewhere, so only rows whose remaining
horizon leaves at most `tail` of the discount mass out are compared. Rows are split as the loss
splits them (the `edge` lowest and highest rows, the middle ones) and compared with the row
cosine along the state axis (Re and Im separately, as the loss does) and the norm ratio.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .fourier import gamma_matrix


@dataclass
class Episode:
    """One recorded episode, time-ordered: obs, act, next_obs [T, ...] and whether it terminated."""

    obs: np.ndarray
    act: np.ndarray
    next_obs: np.ndarray
    terminated: bool


@dataclass
class FutureFit:
    """Row cosines (mean over rows and samples) and ||prediction|| / ||truth|| of one comparison."""

    cos_edge: float
    cos_mid: float
    cos_row0: float
    cos_all: float
    magnitude_ratio: float
    rows: int

    def metrics(self, prefix: str = "future_") -> dict[str, float]:
        return {f"{prefix}cos_edge": self.cos_edge, f"{prefix}cos_mid": self.cos_mid,
                f"{prefix}cos_row0": self.cos_row0, f"{prefix}cos": self.cos_all,
                f"{prefix}mag_ratio": self.magnitude_ratio}


FUTURE_TAIL = 0.05  # a truncated episode's row is compared when at most this share of its discount mass is missing


def horizon_for(gamma: float, tail: float) -> int:
    """Steps after which the discount mass left out is at most `tail` (gamma^h <= tail)."""
    return int(math.ceil(math.log(tail) / math.log(gamma)))


def empirical_dtft(next_obs: np.ndarray, gamma: float, L: int) -> tuple[np.ndarray, np.ndarray]:
    """(Re, Im) [T, K, D] of sum_n gamma^n exp(-j w_k n) s_{t+n+1} over the rest of the episode."""
    g = (lambda re, im: re + 1j * im)(*gamma_matrix(gamma, L))[:, None]  # [K, 1]
    T, D = next_obs.shape
    out = np.zeros((T, g.shape[0], D), np.complex128)
    acc = np.zeros((g.shape[0], D), np.complex128)
    for t in range(T - 1, -1, -1):
        acc = next_obs[t][None, :] + g * acc
        out[t] = acc
    return out.real, out.imag


def comparable_rows(length: int, terminated: bool, gamma: float, tail: float) -> np.ndarray:
    """Indices t whose truncated sum misses at most `tail` of the discount mass."""
    if terminated:
        return np.arange(length)
    return np.arange(max(0, length - horizon_for(gamma, tail) + 1))


def _row_cosine(pred: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cosine per (sample, row) along the last axis, and which rows have a defined truth (norm > 0)."""
    tn = np.linalg.norm(true, axis=-1)
    pn = np.linalg.norm(pred, axis=-1)
    cos = (pred * true).sum(-1) / np.maximum(tn * pn, 1e-12)
    return cos, tn > 1e-9 * max(float(tn.max(initial=0.0)), 1e-12)


def compare_spectra(pred_re: np.ndarray, pred_im: np.ndarray, true_re: np.ndarray, true_im: np.ndarray,
                    edge: int) -> FutureFit:
    """Compare predicted and true spectra [N, K, D] (Im rows 0 and K-1 of a real signal are 0: skipped)."""
    K = true_re.shape[1]
    cos_parts, valid_parts = zip(*(_row_cosine(p, t) for p, t in ((pred_re, true_re), (pred_im, true_im))))
    cos, valid = np.stack(cos_parts, 1), np.stack(valid_parts, 1)  # [N, 2, K]
    rows = np.arange(K)
    is_edge = (rows < edge) | (rows >= K - edge)

    def mean_over(mask_rows: np.ndarray) -> float:
        m = valid & mask_rows[None, None, :]
        return float(cos[m].mean()) if m.any() else float("nan")

    pred_norm = np.sqrt((pred_re ** 2 + pred_im ** 2).sum(axis=(1, 2)))
    true_norm = np.sqrt((true_re ** 2 + true_im ** 2).sum(axis=(1, 2)))
    ratio = float(np.mean(pred_norm / np.maximum(true_norm, 1e-12)))
    return FutureFit(cos_edge=mean_over(is_edge), cos_mid=mean_over(~is_edge), cos_row0=mean_over(rows == 0),
                     cos_all=mean_over(np.ones(K, bool)), magnitude_ratio=ratio, rows=int(len(true_re)))


def episode_truth(episodes: list[Episode], gamma: float, L: int, tail: float = FUTURE_TAIL,
                  max_rows: int | None = None, rng: np.random.Generator | None = None):
    """(obs, act, true_re, true_im) of the comparable rows of `episodes`, subsampled to `max_rows`."""
    obs, act, re, im = [], [], [], []
    for ep in episodes:
        t = comparable_rows(len(ep.next_obs), ep.terminated, gamma, tail)
        if len(t) == 0:
            continue
        ep_re, ep_im = empirical_dtft(np.asarray(ep.next_obs, np.float64), gamma, L)
        obs.append(ep.obs[t]), act.append(ep.act[t]), re.append(ep_re[t]), im.append(ep_im[t])
    if not obs:
        return None
    obs, act, re, im = (np.concatenate(x) for x in (obs, act, re, im))
    if max_rows is not None and len(obs) > max_rows:
        pick = np.sort((rng or np.random.default_rng(0)).choice(len(obs), max_rows, replace=False))
        obs, act, re, im = obs[pick], act[pick], re[pick], im[pick]
    return obs, act, re, im


@torch.no_grad()
def predictor_fit(aux, episodes: list[Episode], edge: int, normalize=None, tail: float = FUTURE_TAIL,
                  max_rows: int = 1024) -> FutureFit | None:
    """Fit of a Fourier aux task's online prediction (eval mode) to the episodes' empirical DTFT.

    `normalize` maps raw observations to what the predictor sees (PPO's observation
    normaliser); the truth is then the DTFT of the normalised states, as the loss's target is.
    """
    truth = episode_truth(episodes, aux.cfg.gamma, aux.cfg.L, tail, max_rows)
    if truth is None:
        return None
    obs, act, true_re, true_im = truth
    device = next(aux.parameters()).device
    was_training = aux.training
    aux.eval()
    try:
        o = torch.as_tensor(obs, dtype=torch.float32, device=device)
        a = torch.as_tensor(act, dtype=torch.float32, device=device).clamp(-1.0, 1.0)
        if normalize is not None:
            o = normalize(o)
            true_re, true_im = _normalized_truth(episodes, aux, normalize, tail, max_rows)
        pred_re, pred_im = aux.predict(o, a)
    finally:
        aux.train(was_training)
    return compare_spectra(pred_re.double().cpu().numpy(), pred_im.double().cpu().numpy(), true_re, true_im, edge)


def _normalized_truth(episodes: list[Episode], aux, normalize, tail: float, max_rows: int):
    normed = [Episode(ep.obs, ep.act, normalize(torch.as_tensor(ep.next_obs, dtype=torch.float32,
                                                                   device=next(aux.parameters()).device)).cpu().numpy(),
                      ep.terminated) for ep in episodes]
    _, _, re, im = episode_truth(normed, aux.cfg.gamma, aux.cfg.L, tail, max_rows)
    return re, im


class RecentEpisodes:
    """The last `keep` completed episodes of each stream, assembled from batches of transitions.

    A learner sees episodes only as interleaved batches from several actors; this keeps the rows
    of each stream's episode in progress and hands over completed ones, for `predictor_fit`.
    """

    def __init__(self, keep: int = 4):
        self.keep = keep
        self.completed: list[Episode] = []
        self._open: dict[str, tuple[int, list[np.ndarray], list[np.ndarray], list[np.ndarray]]] = {}

    def add(self, stream: str, obs: np.ndarray, act: np.ndarray, next_obs: np.ndarray, terminated: np.ndarray,
            truncated: np.ndarray, episode: np.ndarray) -> None:
        ends = np.flatnonzero(np.asarray(terminated, bool) | np.asarray(truncated, bool))
        start = 0
        for stop in [*(ends + 1).tolist(), len(obs)]:
            if stop > start:
                self._extend(stream, int(episode[start]), obs[start:stop], act[start:stop], next_obs[start:stop])
                if stop - 1 in ends:
                    self._close(stream, bool(terminated[stop - 1]))
            start = stop

    def _extend(self, stream: str, episode: int, obs, act, next_obs) -> None:
        current = self._open.get(stream)
        if current is None or current[0] != episode:  # a new episode (or a lost end): start over
            current = (episode, [], [], [])
            self._open[stream] = current
        current[1].append(obs), current[2].append(act), current[3].append(next_obs)

    def _close(self, stream: str, terminated: bool) -> None:
        _, obs, act, next_obs = self._open.pop(stream)
        self.completed.append(Episode(np.concatenate(obs), np.concatenate(act), np.concatenate(next_obs), terminated))
        del self.completed[:-self.keep]
