"""Replay ring (SAC and every auxiliary task) and rollout advantages (PPO).

`ReplayBuffer` stores each transition once, as float32 columns, plus a link to the next
transition of the same episode. The link lets StaN read N-step future windows without storing
futures, even when several actors' transitions interleave in the ring (the distributed learner).
HalfCheetah (D=17, A=6): 181 bytes a transition, 1e6 transitions in about 181 MB.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class Batch:
    """A minibatch on the learner's device. `future_obs` [B, N, D] holds s_{t+1..t+N}, masked."""

    obs: torch.Tensor
    act: torch.Tensor
    rew: torch.Tensor
    next_obs: torch.Tensor
    not_done: torch.Tensor
    future_obs: torch.Tensor | None = None
    future_mask: torch.Tensor | None = None


class ReplayBuffer:
    """Fixed-capacity ring of transitions, fed by batches from one or more streams (actors)."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.act = np.zeros((capacity, act_dim), np.float32)
        self.rew = np.zeros(capacity, np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.terminated = np.zeros(capacity, np.bool_)
        self.next_slot = np.full(capacity, -1, np.int32)
        self.episode_key = np.full(capacity, -1, np.int64)
        self.episode_step = np.zeros(capacity, np.int32)
        self.ptr = 0
        self.size = 0
        self._tail: dict[int, tuple[int, int, int, bool]] = {}  # stream -> (slot, episode key, step, ended)

    def __len__(self) -> int:
        return self.size

    def add(self, obs: np.ndarray, act: np.ndarray, rew: np.ndarray, next_obs: np.ndarray,
            terminated: np.ndarray, truncated: np.ndarray, episode: np.ndarray, stream: int = 0) -> None:
        """Append n consecutive transitions of one stream; `episode` [n] is the stream's episode index."""
        n = len(rew)
        if n == 0:
            return
        if n > self.capacity:
            raise ValueError(f"batch of {n} transitions exceeds replay capacity {self.capacity}")
        slots = (self.ptr + np.arange(n)) % self.capacity
        keys = (np.int64(stream) << np.int64(40)) | np.asarray(episode, np.int64)
        ended = np.asarray(terminated, bool) | np.asarray(truncated, bool)
        steps = self._episode_steps(keys, stream)
        self.obs[slots] = obs
        self.act[slots] = act
        self.rew[slots] = rew
        self.next_obs[slots] = next_obs
        self.terminated[slots] = terminated
        self.episode_key[slots] = keys
        self.episode_step[slots] = steps
        self.next_slot[slots] = -1
        self._link(slots, keys, ended, stream)
        self._tail[stream] = (int(slots[-1]), int(keys[-1]), int(steps[-1]), bool(ended[-1]))
        self.ptr = int((self.ptr + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)

    def _episode_steps(self, keys: np.ndarray, stream: int) -> np.ndarray:
        """Position of each row in its episode, continuing the stream's previous batch."""
        steps = np.zeros(len(keys), np.int32)
        tail = self._tail.get(stream)
        prev_key, prev_step, prev_ended = (tail[1], tail[2], tail[3]) if tail else (-1, -1, True)
        for i, key in enumerate(keys):
            steps[i] = prev_step + 1 if (key == prev_key and not prev_ended) else 0
            prev_key, prev_step, prev_ended = key, steps[i], False
        return steps

    def _link(self, slots: np.ndarray, keys: np.ndarray, ended: np.ndarray, stream: int) -> None:
        same = (keys[1:] == keys[:-1]) & ~ended[:-1]
        self.next_slot[slots[:-1][same]] = slots[1:][same]
        tail = self._tail.get(stream)
        if tail and tail[1] == keys[0] and not tail[3]:
            self.next_slot[tail[0]] = slots[0]

    def sample_indices(self, batch_size: int, rng: np.random.Generator, recent: int | None = None) -> np.ndarray:
        """Uniform slots of the whole ring, or of its `recent` most recently written transitions."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        if recent is None or recent >= self.size:
            return rng.integers(0, self.size, size=batch_size)
        back = rng.integers(1, max(recent, 1) + 1, size=batch_size)
        return (self.ptr - back) % self.capacity

    def future_windows(self, idx: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        """s_{t+1..t+n} [B, n, D] and a validity mask [B, n]: windows stop at episode ends and overwrites."""
        out = np.zeros((len(idx), n, self.obs.shape[1]), np.float32)
        mask = np.zeros((len(idx), n), np.float32)
        cur = idx.copy()
        valid = np.ones(len(idx), bool)
        key, step = self.episode_key[idx], self.episode_step[idx]
        for j in range(n):
            if j > 0:
                cur = np.where(valid, self.next_slot[cur], 0)
                valid &= cur >= 0
                cur = np.maximum(cur, 0)
                valid &= (self.episode_key[cur] == key) & (self.episode_step[cur] == step + j)
            out[:, j] = np.where(valid[:, None], self.next_obs[cur], 0.0)
            mask[:, j] = valid
        return out, mask

    def sample(self, batch_size: int, rng: np.random.Generator, device: torch.device | str = "cpu",
               n_future: int = 0) -> Batch:
        idx = self.sample_indices(batch_size, rng)
        return self.gather(idx, device, n_future)

    def gather(self, idx: np.ndarray, device: torch.device | str = "cpu", n_future: int = 0) -> Batch:
        def t(x: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(x).to(device, non_blocking=True)

        batch = Batch(obs=t(self.obs[idx]), act=t(self.act[idx]), rew=t(self.rew[idx]),
                      next_obs=t(self.next_obs[idx]), not_done=t(1.0 - self.terminated[idx].astype(np.float32)))
        if n_future > 0:
            fut, mask = self.future_windows(idx, n_future)
            batch.future_obs, batch.future_mask = t(fut), t(mask)
        return batch

    def state_dict(self) -> dict:
        arrays = {name: torch.from_numpy(getattr(self, name)[: self.size].copy()) for name in _COLUMNS}
        tail = {str(k): list(v) for k, v in self._tail.items()}
        return {"arrays": arrays, "ptr": self.ptr, "size": self.size, "capacity": self.capacity, "tail": tail}

    def load_state_dict(self, state: dict) -> None:
        if state["capacity"] != self.capacity:
            raise ValueError(f"replay checkpoint has capacity {state['capacity']}, buffer has {self.capacity}")
        self.size, self.ptr = int(state["size"]), int(state["ptr"])
        for name in _COLUMNS:
            getattr(self, name)[: self.size] = state["arrays"][name].numpy()
        self._tail = {int(k): (int(v[0]), int(v[1]), int(v[2]), bool(v[3])) for k, v in state["tail"].items()}


_COLUMNS = ("obs", "act", "rew", "next_obs", "terminated", "next_slot", "episode_key", "episode_step")


def compute_gae(rew: torch.Tensor, value: torch.Tensor, next_value: torch.Tensor, terminated: torch.Tensor,
                cut: torch.Tensor, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns for a time-ordered segment.

    `next_value` is V(s_{t+1}) for every row, so a truncated episode (or a segment end) still
    bootstraps; `terminated` zeroes the bootstrap; `cut` (episode end or segment end) stops the
    lambda-recursion from leaking across episodes.
    """
    not_term = 1.0 - terminated.float()
    not_cut = 1.0 - cut.float()
    delta = rew + gamma * not_term * next_value - value
    adv = reverse_discounted_sum(delta, gamma * lam * not_cut)
    return adv, adv + value


def reverse_discounted_sum(x: torch.Tensor, decay: torch.Tensor) -> torch.Tensor:
    """y[t] = x[t] + decay[t] * y[t+1] (y past the end 0), in x's dtype.

    The recursion runs over numpy scalars of that dtype: the same roundings as torch ops on each row
    (so the same bits), at well under a microsecond a row where a torch op per row costs several.
    """
    xs, ds = x.detach().cpu().numpy(), decay.detach().to(x.dtype).cpu().numpy()
    out = np.empty_like(xs)
    running = xs.dtype.type(0)
    for t in range(len(xs) - 1, -1, -1):
        running = xs[t] + ds[t] * running
        out[t] = running
    return torch.from_numpy(out).to(x.device)
