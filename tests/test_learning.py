"""Learning: seeded runs on cheap tasks, and what only a working SPF does on real env data.

The Pendulum runs are sanity checks of the RL loop: SAC-raw passes the SPF threshold too, so they
cannot tell a working SPF from a no-op one. That is the job of the fixed-dataset tests below.
Each threshold sits below the worst of 5 seeds measured on a 2-core AMD EPYC (AVX2, 2026-12-18)
with a margin, and above what a broken variant reaches; another CPU's float kernels take a seed
elsewhere, so a threshold must hold for any seed, not for the one that was measured:

  SAC-raw Pendulum, 5k steps:   seeds 0-4: -125, -122, -150, -150, -597 (one seed in five has not
                                learned yet at 5k): asserted on the better of seeds 0 and 1 > -400
                                (both would have to miss; a broken actor misses with every seed)
  SAC-SPF(small) Pendulum, 5k:  seeds 0-4: -314, -210, -350, -234, -467: seed 0 > -700
  broken (actor lr 1e-12):      SAC-SPF seed 0 -1071; SAC-raw seeds 0, 1: -1271, -1121; a uniform-random
                                policy scores about -1200
  PPO-raw InvertedPendulum 36k: seeds 0-2: 1000, 1000, 1000 (the maximum): seed 0 > 500;
                                a uniform-random policy scores 5-10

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

Seed spread of the fixed-dataset statistics (2-core AMD EPYC, AVX2, 2026-12-18; seeds 0-4 of the
predictor's init and minibatches, same episodes):

  mse:    cos mid 0.337 .. 0.356, cos edge 0.352 .. 0.373, |pred|/|true| 0.299 .. 0.308,
          loss drop 8.1 .. 8.6
  cosine: cos edge 0.320 .. 0.344, cos row0 0.691 .. 0.769, |cos mid| <= 0.012,
          last / first loss 4.4 .. 5.3

The tests below run 500 updates on each of seeds 0, 1, 2 (3 fits for the time of 1.5 at 1,000). Measured
2026-12-24, 2-core AMD EPYC (AVX2), one thread, `spf_core.fixed_dataset.train_fixed` at 500 updates:

  mse, seeds 0-4:               cos mid 0.251 .. 0.292, cos edge 0.304 .. 0.329, |pred|/|true| 0.286 .. 0.302,
                                loss drop 7.9 .. 8.5 (bf16, seeds 0-2: the same to 0.001)
  mse, zero bootstrap, 0-2:     cos mid 0.181 .. 0.186, cos edge 0.254 .. 0.273, |pred|/|true| 0.202 .. 0.237
  cosine, seeds 0-4:            cos edge 0.293 .. 0.320, cos row0 0.677 .. 0.759, |cos mid| <= 0.013,
                                last / first loss 4.5 .. 5.4
  flipped imaginary sign, 0-2:  mse and cosine within 0.02 of the working target at 500 updates (it separates
                                only later, 0.257 cos edge at 1,000): tests/test_spf_structure.py catches it exactly

Each threshold sits below the worst seed, and above the broken variant where one is named beside it.
"""
import pytest
import torch

from spf_core.config import make_config
from spf_core.fixed_dataset import collect, train_fixed
from spf_core.loop import run_local

pytestmark = pytest.mark.slow


def final_return(env, algo, aux, steps, warmup, seed=0, **over):
    cfg = make_config(env, algo, aux, "small", overrides={
        "train": {"total_steps": steps, "warmup_steps": warmup, "eval_interval": steps, "eval_episodes": 5,
                  "seed": seed, "torch_threads": 1}, **over})  # the thread count the thresholds were measured at
    result = run_local(cfg)
    return result.evals[-1].mean_return


def test_sac_raw_learns_pendulum():
    returns = [final_return("Pendulum-v1", "sac", "raw", 5000, 1000, seed=seed) for seed in (0, 1)]
    assert max(returns) > -400, returns


def test_sac_spf_small_learns_pendulum():
    assert final_return("Pendulum-v1", "sac", "spf", 5000, 1000) > -700


def test_ppo_raw_learns_inverted_pendulum():
    assert final_return("InvertedPendulum-v5", "ppo", "raw", 36_000, 2000) > 500


@pytest.fixture(scope="module")
def hopper_episodes():
    return collect("Hopper-v5", 100, seed=0), collect("Hopper-v5", 20, seed=1000)


SEEDS = (0, 1, 2)


def fixed_dataset_fit(episodes, distance: str, seed: int, precision: str = "fp32") -> dict:
    torch.set_num_threads(1)  # small networks: a second thread only adds contention (and changes the numbers)
    train, test = episodes
    return train_fixed("Hopper-v5", "small", distance, 500, train, test, seed=seed, precision=precision)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("precision", ["fp32", "bf16"])  # bf16 must not change what is learned (issue 10)
def test_spf_with_mse_learns_the_future_that_the_data_shows(hopper_episodes, precision, seed):
    fit = fixed_dataset_fit(hopper_episodes, "mse", seed, precision)
    assert fit["last_loss"] < fit["first_loss"] - 5.0
    assert fit["future_cos_mid"] > 0.22  # worst seed 0.251; zero bootstrap 0.186, untrained -0.01
    assert fit["future_cos_edge"] > 0.25  # worst seed 0.304; untrained 0.015
    assert fit["future_mag_ratio"] > 0.26  # worst seed 0.286; zero bootstrap 0.237, untrained 0.04


@pytest.mark.parametrize("seed", SEEDS)
def test_spf_paper_cosine_learns_the_low_rows_only(hopper_episodes, seed):
    fit = fixed_dataset_fit(hopper_episodes, "cosine", seed)
    assert fit["last_loss"] < 3.5 * fit["first_loss"]  # worst seed 4.5x
    assert fit["future_cos_edge"] > 0.25  # worst seed 0.293; untrained 0.015
    assert fit["future_cos_row0"] > 0.5  # worst seed 0.677; untrained 0.15
    assert abs(fit["future_cos_mid"]) < 0.1  # the projected middle rows learn nothing of the future
