"""Episodes are stepped by the global env step at which they ended (pure: no bus, no recording)."""
import numpy as np
import pytest

from services.experiments.scalars import EpisodeClock, Row
from services.protocol import messages

pytestmark = pytest.mark.quick
RUN = "clock"


def batch(actor: str, seq: int, first_step: int, n: int) -> messages.TransitionBatch:
    z = np.zeros((n, 1), np.float32)
    return messages.TransitionBatch(messages.Header(RUN, actor, seq, 0.0), policy_version=0, first_step=first_step,
                                obs=z, act=z, rew=z[:, 0], next_obs=z, terminated=np.zeros(n, bool),
                                truncated=np.zeros(n, bool), episode=np.zeros(n, np.int64))


def episode(actor: str, local_end: int, fallback: int = 0) -> Row:
    return Row(RUN, f"episodes/{actor}", fallback, 0.0, {"return": 1.0, "actor_env_steps": float(local_end)})


def test_an_episode_waits_for_the_batch_holding_its_end_and_gets_the_global_count_there():
    clock = EpisodeClock()
    assert clock.batch(RUN, batch("a", 0, 0, 10)) == []   # global 10
    assert clock.batch(RUN, batch("b", 0, 0, 10)) == []   # global 20
    assert clock.episode(episode("a", 14)) == []           # a's steps 11..20 are not in yet
    assert [r.step for r in clock.batch(RUN, batch("a", 1, 10, 10))] == [24]  # global 30 at a's 20: 14 -> 24
    assert [r.step for r in clock.episode(episode("b", 7))] == [17]          # already in: 20 - (10 - 7)
    assert clock.batch(RUN, batch("a", 1, 10, 10)) == [] and clock.received[RUN] == 30  # a repeat counts once


def test_a_restarted_actor_counting_from_zero_again_is_stepped_by_its_new_batches():
    clock = EpisodeClock()
    clock.batch(RUN, batch("a", 0, 0, 10))
    clock.episode(episode("a", 5))
    clock.batch(RUN, batch("a", 1, 0, 10))  # the restarted actor's first batch (seqs go on, local steps do not)
    assert [r.step for r in clock.episode(episode("a", 5))] == [15]


def test_an_episode_whose_batch_never_came_keeps_its_fallback_step():
    clock = EpisodeClock()
    clock.episode(episode("a", 50, fallback=40))
    assert [r.step for r in clock.batch(RUN, batch("a", 3, 60, 10))] == [40]  # the batch holding 50 was lost
    clock.episode(episode("a", 90, fallback=70))
    assert [r.step for r in clock.rest()] == [70]
