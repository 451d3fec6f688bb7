"""Replay ring: one copy per transition, StaN windows across interleaved actors, GAE."""
import pytest
import numpy as np
import torch

from spf_core.buffers import ReplayBuffer, compute_gae


def add_stream(buf, stream, start, n, episode, end_last=False, D=2):
    obs = np.arange(start, start + n, dtype=np.float32)[:, None].repeat(D, 1)
    term = np.zeros(n, bool)
    term[-1] = end_last
    buf.add(obs, np.zeros((n, 1), np.float32), np.ones(n, np.float32), obs + 1, term, np.zeros(n, bool),
            np.full(n, episode), stream=stream)


def test_future_windows_follow_each_stream_across_interleaving():
    buf = ReplayBuffer(100, 2, 1)
    add_stream(buf, 0, 0, 3, episode=0)        # actor 0: states 0,1,2
    add_stream(buf, 1, 100, 3, episode=0)      # actor 1 interleaves
    add_stream(buf, 0, 3, 3, episode=0, end_last=True)  # actor 0 continues: 3,4,5 then terminates
    fut, mask = buf.future_windows(np.array([1]), 4)  # transition 1 -> 2 of actor 0
    np.testing.assert_array_equal(fut[0, :, 0], [2, 3, 4, 5])
    np.testing.assert_array_equal(mask[0], [1, 1, 1, 1])
    fut, mask = buf.future_windows(np.array([7]), 3)  # actor 0's transition 4 -> 5: then the episode ends
    np.testing.assert_array_equal(mask[0], [1, 1, 0])
    fut, mask = buf.future_windows(np.array([5]), 2)  # actor 1's last: its future is not yet known
    np.testing.assert_array_equal(mask[0], [1, 0])


def test_overwritten_successor_is_not_followed():
    buf = ReplayBuffer(4, 2, 1)
    add_stream(buf, 0, 0, 3, episode=0)
    add_stream(buf, 1, 50, 2, episode=0)  # overwrites slot 0 (actor 0's first) after wrapping
    fut, mask = buf.future_windows(np.array([2]), 2)  # actor 0's state 2: its successor is not stored yet
    np.testing.assert_array_equal(mask[0], [1, 0])
    assert len(buf) == 4


def test_halfcheetah_million_transitions_fit_in_200_mb():
    buf = ReplayBuffer(1_000_000, 17, 6)
    nbytes = sum(getattr(buf, name).nbytes for name in vars(buf) if isinstance(getattr(buf, name), np.ndarray))
    assert nbytes < 200 * 2**20, nbytes


def test_gae_matches_hand_computation_with_truncation_bootstrap():
    rew = torch.tensor([1.0, 1.0, 1.0])
    v = torch.tensor([0.5, 0.5, 0.5])
    v_next = torch.tensor([0.5, 2.0, 0.5])
    term = torch.tensor([False, False, True])
    cut = torch.tensor([False, True, True])  # row 1 is a truncation: bootstrap V(s') = 2, stop recursion
    adv, ret = compute_gae(rew, v, v_next, term, cut, gamma=0.9, lam=0.5)
    d0, d1, d2 = 1 + 0.9 * 0.5 - 0.5, 1 + 0.9 * 2.0 - 0.5, 1 - 0.5
    torch.testing.assert_close(adv, torch.tensor([d0 + 0.45 * d1, d1, d2]))
    torch.testing.assert_close(ret, adv + v)



def test_gae_gives_the_bits_of_a_torch_op_per_row():
    """The recursion moved from one torch op per row to numpy scalars (PPO's rollout: 4,000 rows); the
    float32 roundings are the same, so rollouts recorded before give the same advantages."""
    g = torch.Generator().manual_seed(0)
    rew, v, v_next = (torch.randn(500, generator=g) for _ in range(3))
    term, cut = torch.rand(500, generator=g) < 0.01, torch.rand(500, generator=g) < 0.03
    cut |= term
    adv, _ = compute_gae(rew, v, v_next, term, cut, gamma=0.99, lam=0.95)
    delta = rew + 0.99 * (1.0 - term.float()) * v_next - v
    not_cut, expected, running = 1.0 - cut.float(), torch.zeros(500), torch.zeros(())
    for t in range(499, -1, -1):
        running = delta[t] + 0.99 * 0.95 * not_cut[t] * running
        expected[t] = running
    assert torch.equal(adv, expected)

pytestmark = pytest.mark.quick  # sub-second unit tests: bash scripts/test.sh -m quick
