"""The training schedule as specifications (pure: no bus, no agent)."""
from __future__ import annotations

from dataclasses import dataclass

import pytest

from spf_core.families import family
from spf_core.schedule import Aux, Pretrain, RlUpdates, Rollout, TrainingSchedule

pytestmark = pytest.mark.quick  # sub-second unit tests: bash scripts/test.sh -m quick


@dataclass
class Rows:
    """A collected batch as the schedule sees one."""

    seq: int
    n: int
    policy_version: int
    logp: object = True


def schedule(algo="sac", total=1000, warmup=100, pretrain=0, utd=1.0, rollout=100, aux=10, lag=1, free=False):
    return TrainingSchedule(on_policy=family(algo).on_policy, total_steps=total, warmup=warmup,
                            pretrain_updates=pretrain, utd=utd, rollout_steps=rollout, aux_interval=aux,
                            max_policy_lag=lag, free_running=free)


def test_nothing_is_due_during_warmup_then_pretraining_runs_in_slices():
    s = schedule(pretrain=25)
    assert s.due(env_steps=99, rl_updates=0, buffered=99, max_updates=10) == []
    assert [s.due(100, 0, 100, 10) for _ in range(3)] == [[Pretrain(10)], [Pretrain(10)], [Pretrain(5)]]
    assert s.pretrained and s.epoch_start == 100
    assert s.due(100, 0, 100, 10) == []  # warm-up steps owe no SAC updates


def test_without_warmup_data_pretraining_is_skipped():
    s = schedule(warmup=0, pretrain=25)
    assert s.due(0, 0, 0, 10) == [] and s.pretrained


def test_sac_updates_keep_the_update_to_data_ratio_after_warmup():
    s = schedule()
    s.due(100, 0, 100, 10)
    assert s.due(env_steps=164, rl_updates=0, buffered=164, max_updates=1000) == [RlUpdates(64)]
    assert s.due(env_steps=164, rl_updates=60, buffered=164, max_updates=1000) == [RlUpdates(4)]
    assert s.due(env_steps=164, rl_updates=0, buffered=164, max_updates=16) == [RlUpdates(16)]  # at most a slice
    assert schedule(utd=0.5).rl_updates_due(300, 50, 300) == 50
    free = schedule(free=True)
    assert free.rl_updates_due(env_steps=0, rl_updates=10, buffered=5) == 1
    assert free.rl_updates_due(env_steps=0, rl_updates=10, buffered=0) == 0


def test_ppo_keeps_fresh_batches_and_counts_stale_or_unknown_ones():
    s = schedule("ppo")
    s.published(version=3, rl_updates=5)
    s.collected(Rows(0, 20, 3), rl_updates=5)  # lag 0
    s.collected(Rows(1, 20, 3), rl_updates=6)  # lag 1: still fresh
    s.collected(Rows(2, 20, 3), rl_updates=7)  # lag 2: stale
    s.collected(Rows(3, 20, 9), rl_updates=7)  # never published by this learner: stale
    s.collected(Rows(4, 20, 3, logp=None), rl_updates=5)  # no behaviour log-probs: stale
    assert [m.seq for m in s.rollout] == [0, 1] and s.stale == 3
    assert s.aux_debt == 100  # every collected step owes aux updates, stale ones included
    assert s.policy_lag(3, rl_updates=8) == 3


def test_the_version_table_forgets_versions_too_old_to_train_on():
    """A run publishes weights thousands of times: the table keeps only versions a batch may still use."""
    s = schedule("ppo", lag=2)
    for version in range(1, 5001):
        s.published(version, rl_updates=version)
    assert sorted(s.version_updates) == [4998, 4999, 5000]
    s.collected(Rows(0, 20, 4998), rl_updates=5000)  # lag 2: fresh
    s.collected(Rows(1, 20, 4997), rl_updates=5000)  # lag 3, forgotten: stale as before
    assert [m.seq for m in s.rollout] == [0] and s.stale == 1


def test_ppo_aux_updates_are_due_per_full_block_from_the_current_rollout_and_the_rest_carries_over():
    s = schedule("ppo", warmup=0, aux=16)
    s.due(0, 0, 0, 10)
    s.published(0, 0)
    s.collected(Rows(0, 40, 0), 0)
    assert s.due(40, 0, 40, 10) == [Aux(16, 40), Aux(16, 40)] and s.aux_debt == 8
    assert s.due(40, 0, 40, 10) == []


def test_ppo_rollout_completes_when_full_or_when_the_epochs_credit_is_all_in():
    s = schedule("ppo", total=50, warmup=0, rollout=50, aux=1000, lag=0)
    s.due(0, 0, 0, 10)
    s.published(1, 0)
    first = Rows(0, 30, 1)
    s.collected(first, 0)
    assert s.due(env_steps=30, rl_updates=0, buffered=30, max_updates=10, outstanding=20) == []
    assert s.due(env_steps=50, rl_updates=0, buffered=50, max_updates=10, outstanding=20) == []  # credit still out
    assert s.due(env_steps=50, rl_updates=0, buffered=50, max_updates=10, outstanding=0) == [Rollout([first])]
    assert s.epoch_start == 50 and s.rollout == []
    assert s.due(50, 1, 50, 10) == []  # nothing this epoch: no empty update


def test_a_full_rollout_completes_however_much_credit_is_out():
    s = schedule("ppo", warmup=0, rollout=50, aux=1000, lag=0)
    s.due(0, 0, 0, 10)
    s.published(1, 0)
    batches = [Rows(0, 30, 1), Rows(1, 20, 1)]
    for b in batches:
        s.collected(b, 0)
    assert s.due(env_steps=50, rl_updates=0, buffered=50, max_updates=10, outstanding=10) == [Rollout(batches)]


def test_a_checkpointed_position_restores_the_phase():
    s = schedule(pretrain=25)
    s.due(100, 0, 100, 10)
    again = schedule(pretrain=25)
    again.restore(s.position())
    assert again.due(100, 0, 100, 100) == [Pretrain(15)]


def test_a_restored_position_keeps_the_phase_and_an_older_checkpoint_without_pretrain_done_starts_it_at_zero():
    s = schedule(warmup=100, pretrain=10)
    s.due(120, 0, 120, 100)
    again = schedule(warmup=100, pretrain=10)
    again.restore(s.position())
    assert (again.pretrained, again.epoch_start, again.pretrain_done) == (True, 120, 10)
    older = schedule(pretrain=25)
    older.restore({"pretrained": False, "epoch_start": 0})
    assert older.pretrain_done == 0 and older.due(100, 0, 100, 100) == [Pretrain(25)]


def test_one_due_update_or_pretraining_step_is_still_due():
    s = schedule(pretrain=1)
    assert s.due(100, 0, 100, 10) == [Pretrain(1)]
    assert s.due(101, 0, 101, 10) == [RlUpdates(1)]
    free = schedule(warmup=0, free=True)
    free.due(0, 0, 0, 10)
    assert free.due(0, 0, buffered=5, max_updates=10) == [RlUpdates(1)] and free.due(0, 0, 0, 10) == []


def test_skipped_pretraining_counts_no_updates():
    s = schedule(warmup=0, pretrain=25)
    s.due(0, 0, 0, 10)
    assert s.position() == {"pretrained": True, "pretrain_done": 0, "epoch_start": 0}


def test_aux_updates_sample_the_rows_of_the_current_rollout_only():
    s = schedule("ppo", warmup=100, aux=10)
    s.due(100, 0, 100, 10)  # pre-trained (nothing to do): the first rollout starts at 100
    s.published(0, 0)
    s.collected(Rows(0, 10, 0), 0)
    assert s.due(110, 0, 110, 10) == [Aux(10, 10)]


def test_a_single_process_completes_the_last_shorter_epoch_without_naming_outstanding_credit():
    s = schedule("ppo", total=150, warmup=0, rollout=100, aux=1000, lag=5)
    s.due(0, 0, 0, 10)
    s.published(0, 0)
    s.collected(Rows(0, 100, 0), 0)
    assert len(s.due(100, 0, 100, 10)) == 1
    last = Rows(1, 50, 0)
    s.collected(last, 1)
    assert s.due(150, 1, 150, 10) == [Rollout([last])]


def test_a_runs_schedule_is_read_from_its_config():
    from spf_core.config import make_config

    cfg = make_config("Hopper-v5", "ppo", "spf", "small",
                      overrides={"train": {"total_steps": 500, "warmup_steps": 800}})
    s = TrainingSchedule.for_run(cfg, free_running=True)
    assert (s.on_policy, s.total_steps, s.warmup, s.pretrain_updates) == (True, 500, 500, cfg.train.pretrain_updates)
    assert (s.utd, s.rollout_steps, s.aux_interval, s.max_policy_lag, s.free_running) == (
        cfg.sac.utd, cfg.ppo.rollout_steps, cfg.ppo.aux_interval, cfg.ppo.max_policy_lag, True)
    assert not TrainingSchedule.for_run(cfg).free_running and not s.pretrained


def test_a_run_is_finished_when_the_budget_is_in_and_nothing_is_owed_to_it():
    sac = schedule(total=1000, warmup=100, utd=1.0)
    assert not sac.finished(env_steps=999, rl_updates=899, buffered=999)  # budget not in yet
    assert not sac.finished(1000, 899, 1000)  # one update still owed to the last step
    assert sac.finished(1000, 900, 1000)
    assert schedule(free=True).finished(1000, 0, 1000)  # free-running owes nothing at the end
    ppo = schedule(algo="ppo", total=1000)
    ppo.rollout = [Rows(0, 50, 1)]
    assert not ppo.finished(1000, 3, 1000)  # the last rollout still to train on
    ppo.rollout = []
    assert ppo.finished(1000, 3, 1000)


def test_each_ppo_rollout_fills_to_its_own_size_from_one_row_batches():
    """`spf local` stores one row a step: every rollout, the second as the first, waits for its full size (the
    rollout's row count starts again from zero with it)."""
    s = schedule("ppo", total=1000, warmup=0, rollout=50, aux=1000, lag=1)
    s.due(0, 0, 0, 10)
    s.published(1, 0)
    rollouts, steps = [], 0
    for seq in range(120):
        s.collected(Rows(seq, 1, 1), rl_updates=0)
        steps += 1
        rollouts += [(steps, len(op.batches)) for op in s.due(steps, 0, steps, 10, outstanding=1000)
                     if isinstance(op, Rollout)]
    assert rollouts == [(50, 50), (100, 50)] and len(s.rollout) == 20
