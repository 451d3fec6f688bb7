"""Learning: seeded runs on cheap tasks, and what only a working SPF does on real env data.

Thresholds are set below what these exact seeds reach on a 2-core CPU. The Pendulum runs are
sanity checks of the RL loop (measured: SAC-raw -84 at 5k steps, SAC-SPF(small) -86, PPO-raw
InvertedPendulum 1000 at 36k; a uniform-random policy scores about -1200 and 5-10): SAC-raw
passes the SPF threshold too, so they cannot tell a working SPF from a no-op one. That is the job
of the fixed-dataset tests below.

Fixed dataset (Hopper-v5, 100 uniform-random episodes, all terminated, so the empirical
discounted DTFT of the 20 held-out episodes is exact; small preset, 1,000 aux updates; seed 0):

  variant                          cos edge  cos mid  cos row0  |pred|/|true|  loss first -> last
  untrained predictor (no-op)        0.015   -0.010    0.154      0.040
  mse, working target                0.357    0.350    0.697      0.303          7.62 -> -1.05
  mse, zero bootstrap (Y = s')       0.261    0.183    0.719      0.215
  cosine (paper), working target     0.333    0.012    0.691      0.189         -1.04 -> -5.28
  cosine, zero bootstrap             0.301    0.022    0.730      0.183         -0.77 -> -3.93
  cosine, imaginary sign flipped     0.257    0.028    0.688      0.189         -1.02 -> -5.31

With the cosine, a target that bootstraps nothing scores almost what the working one does (the
cosine is blind to scale, so a prediction along s_{t+1} already satisfies it); the mse distance
separates them, most clearly on the middle rows.
"""
import numpy as np
import pytest
import torch

from spf_core.config import make_config
from spf_core.fixed_dataset import collect, train_fixed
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


@pytest.fixture(scope="module")
def hopper_episodes():
    return collect("Hopper-v5", 100, seed=0), collect("Hopper-v5", 20, seed=1000)


def fixed_dataset_fit(episodes, distance: str, precision: str = "fp32") -> dict:
    torch.set_num_threads(1)  # small networks: a second thread only adds contention (and changes the numbers)
    train, test = episodes
    return train_fixed("Hopper-v5", "small", distance, 1000, train, test, seed=0, precision=precision)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])  # bf16 must not change what is learned (issue 10)
def test_spf_with_mse_learns_the_future_that_the_data_shows(hopper_episodes, precision):
    fit = fixed_dataset_fit(hopper_episodes, "mse", precision)
    assert fit["last_loss"] < fit["first_loss"] - 5.0
    assert fit["future_cos_mid"] > 0.28  # zero bootstrap 0.18, untrained -0.01
    assert fit["future_cos_edge"] > 0.32  # zero bootstrap 0.26, untrained 0.015
    assert fit["future_mag_ratio"] > 0.25  # zero bootstrap 0.215, untrained 0.04


def test_spf_paper_cosine_learns_the_low_rows_only(hopper_episodes):
    fit = fixed_dataset_fit(hopper_episodes, "cosine")
    assert fit["last_loss"] < 3.5 * fit["first_loss"]  # -1.04 -> -5.28
    assert fit["future_cos_edge"] > 0.32  # flipped imaginary sign 0.257, untrained 0.015
    assert fit["future_cos_row0"] > 0.5  # untrained 0.15
    assert abs(fit["future_cos_mid"]) < 0.1  # the projected middle rows learn nothing of the future
