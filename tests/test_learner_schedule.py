"""The learner's training schedule as specifications (pure: no bus, no agent)."""
from __future__ import annotations

import pytest
import numpy as np

from services.learner.schedule import PpoSchedule, SacSchedule
from services.protocol import wire


def rollout_batch(seq: int, n: int, version: int, logp: bool = True) -> wire.TransitionBatch:
    return wire.TransitionBatch(
        wire.Header("sched", "a", seq, 0.0), policy_version=version, first_step=0,
        obs=np.zeros((n, 2), np.float32), act=np.zeros((n, 1), np.float32), rew=np.zeros(n, np.float32),
        next_obs=np.zeros((n, 2), np.float32), terminated=np.zeros(n, bool), truncated=np.zeros(n, bool),
        episode=np.zeros(n, np.int64), logp=np.zeros(n, np.float32) if logp else None)


def test_sac_updates_keep_the_update_to_data_ratio_after_warmup():
    paced = SacSchedule(warmup=100, utd=1.0, free_running=False)
    assert paced.updates_due(env_steps=100, rl_updates=0, buffered=100) == 0
    assert paced.updates_due(env_steps=164, rl_updates=0, buffered=164) == 64
    assert paced.updates_due(env_steps=164, rl_updates=60, buffered=164) == 4
    assert SacSchedule(warmup=100, utd=0.5, free_running=False).updates_due(300, 50, 300) == 50
    free = SacSchedule(warmup=100, utd=1.0, free_running=True)
    assert free.updates_due(env_steps=0, rl_updates=10, buffered=5) == 1
    assert free.updates_due(env_steps=0, rl_updates=10, buffered=0) == 0


def test_ppo_keeps_fresh_batches_and_counts_stale_or_unknown_ones():
    ppo = PpoSchedule(rollout_steps=100, aux_interval=10, max_policy_lag=1)
    ppo.published(version=3, rl_updates=5)
    ppo.add(rollout_batch(0, 20, version=3), rl_updates=5)  # lag 0
    ppo.add(rollout_batch(1, 20, version=3), rl_updates=6)  # lag 1: still fresh
    ppo.add(rollout_batch(2, 20, version=3), rl_updates=7)  # lag 2: stale
    ppo.add(rollout_batch(3, 20, version=9), rl_updates=7)  # never published by this learner: stale
    ppo.add(rollout_batch(4, 20, version=3, logp=False), rl_updates=5)  # no behaviour log-probs: stale
    assert [m.header.seq for m in ppo.rollout] == [0, 1] and ppo.stale == 3
    assert ppo.aux_debt == 100  # every ingested step owes aux updates, stale ones included


def test_ppo_aux_updates_are_due_per_full_block_and_the_rest_carries_over():
    ppo = PpoSchedule(rollout_steps=100, aux_interval=16, max_policy_lag=1)
    ppo.aux_debt = 40
    assert ppo.aux_blocks_due() == 2 and ppo.aux_debt == 8
    assert ppo.aux_blocks_due() == 0 and ppo.aux_debt == 8


def test_ppo_rollout_completes_when_full_or_when_the_epochs_credit_is_all_in():
    ppo = PpoSchedule(rollout_steps=50, aux_interval=10, max_policy_lag=0)
    ppo.published(1, 0)
    ppo.add(rollout_batch(0, 30, version=1), rl_updates=0)
    assert not ppo.rollout_complete(env_steps=30, limit=50, outstanding=20, epoch_start=0)
    assert not ppo.rollout_complete(env_steps=50, limit=50, outstanding=20, epoch_start=0)  # credit still out
    assert ppo.rollout_complete(env_steps=50, limit=50, outstanding=0, epoch_start=0)  # all in, short rollout
    assert not ppo.rollout_complete(env_steps=0, limit=0, outstanding=0, epoch_start=0)  # nothing this epoch
    ppo.add(rollout_batch(1, 20, version=1), rl_updates=0)
    assert ppo.rollout_complete(env_steps=50, limit=60, outstanding=10, epoch_start=0)  # full
    assert [m.n for m in ppo.take_rollout()] == [30, 20] and ppo.rollout == []
    assert ppo.policy_lag(1, rl_updates=3) == 3


pytestmark = pytest.mark.quick  # sub-second unit tests: bash scripts/test.sh -m quick
