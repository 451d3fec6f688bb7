"""Learning: seeded runs on cheap tasks must beat a random policy by a wide margin.

Thresholds are set below what these exact seeds reach on a 2-core CPU (measured: SAC-raw
Pendulum -84 at 5k steps, SAC-SPF(small) Pendulum -86 at 5k, PPO-raw InvertedPendulum 1000 at
32k); a uniform-random policy scores about -1200 on Pendulum and about 5-10 on InvertedPendulum.
"""
import pytest

from spf_core.config import make_config
from spf_core.loop import run_local

pytestmark = pytest.mark.slow


def final_return(env, algo, aux, steps, warmup, **over):
    cfg = make_config(env, algo, aux, "small", overrides={
        "train": {"total_steps": steps, "warmup_steps": warmup, "eval_interval": steps, "eval_episodes": 5,
                  "seed": 0, "torch_threads": 1}, **over})  # the thread count the thresholds were measured at
    result = run_local(cfg)
    return result.evals[-1].mean_return


def test_sac_raw_learns_pendulum():
    assert final_return("Pendulum-v1", "sac", "raw", 5000, 1000) > -300


def test_sac_spf_small_learns_pendulum():
    assert final_return("Pendulum-v1", "sac", "spf", 5000, 1000) > -300


def test_ppo_raw_learns_inverted_pendulum():
    assert final_return("InvertedPendulum-v5", "ppo", "raw", 36_000, 2000) > 500
