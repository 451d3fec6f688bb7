"""Learning: seeded runs on cheap tasks, and what only a working SPF does on real env data.

The Pendulum runs are sanity checks of the RL loop: SAC-raw passes the SPF threshold too, so they
cannot tell a working SPF from a no-op one. That is the job of the fixed-dataset tests below. One test
per family: SAC on SPF (every line of SAC, and an encoder trained by the aux task under it), TD3 on raw
states (the raw path, off-policy), PPO on raw states; SAC on raw states was a fourth test until
2026-12-25 (measured below, about 40 s of the suite) and left for the suite's 12-minute budget: its
code is SAC-SPF's with the identity encoder, which tests/test_rl_structure.py and the SAC mutants hold.
Each RL test asserts that the median final return of seeds 0, 1, 2 is above its threshold: one late
seed (about one in five at these budgets) cannot fail it, and another CPU's float kernels, which take
every seed elsewhere, would have to make two of three late. The median needs all three seeds in one
test (not one parametrized case per seed, which would spread the load over the workers but has to pass
on every seed); two seeds on one side of the threshold decide it, so seed 2 runs only when seeds 0 and 1
fall on either side. Each threshold sits below the worst of 5 seeds with a margin, and above the best
of the broken variant's 3. Measured 2026-12-25 on a 2-core AMD EPYC (AVX2), one torch thread,
`final_return` below on seeds 0-4 with an evaluation every 1,000 (SAC) or 2,000 (PPO) steps:

  SAC-raw Pendulum:           3k: -790 .. -1017 (none has learned); 4k: -130, -153, -182, -211, -1082;
                              5k: -125, -122, -150, -150, -585 (no test now: see above)
  SAC-SPF(small) Pendulum:    3k: -212, -1037, -1168, -1110, -904; 4k: -158, -223, -500, -787, -529;
                              5k: -313, -210, -369, -234, -466 (the small preset's two encoder layers)
  SAC-SPF(small, 1 encoder    5k: -132, -162, -173, -208, -397 (2026-12-25): median at 5k > -700; broken (actor
  layer) Pendulum:            lr 1e-12), seeds 0-2: -1004, -1098, -1302; about 50 s a run uncontended against
                              84 s with two layers, so the test runs one layer (the same code paths)
  PPO-raw InvertedPendulum:   24k: 661, 275, 133, 326, 255; 28k: 645, 477, 448, 207, 122;
                              30k: 603, 1000, 1000, 396, 219; 32k: 647, 1000, 1000, 1000, 1000 (1000 is
                              the maximum; every seed from 34k): median at 32k > 250
  TD3-raw Pendulum:           6k: -137, -158, -240, -216, -221: median at 6k > -600 (broken, actor lr
                              1e-12: seeds 0, 1 -1339, -1112; about 20 s a run uncontended)
  broken (actor lr 1e-12 for SAC, lr 1e-12 for PPO), seeds 0-2 at the tests' budgets:
                              SAC-raw -1271, -1121, -1409; SAC-SPF (2 layers) -1071, -1209, -1208; PPO 81, 6, 8
  a uniform-random policy:    about -1200 on Pendulum, 5-10 on InvertedPendulum

Shorter budgets leave no margin: at 4k one SAC-raw seed in five scores what a broken actor does and a
SAC-SPF seed -787; at 24k, 28k and 30k one or two PPO seeds in five are still at 120-260.
One uncontended run took about 35 s (SAC-raw 5k), 84 s (SAC-SPF 5k, two encoder layers; one layer: 50 s) and
39 s (PPO 32k; seed 0 on 2026-12-25: 44 s, then 33 s with the same return once the rollout kept a running row
count instead of summing its rows every step):
where seeds 0 and 1 agree each test costs 2 runs, and a third where they disagree.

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
                                loss drop 7.9 .. 8.5 (bf16, seeds 0-2: the same to 0.001; the bf16 test compares
                                the two at 200 updates)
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


SEEDS = (0, 1, 2)


def final_return(env, algo, aux, steps, warmup, seed=0, **over):
    cfg = make_config(env, algo, aux, "small", overrides={
        "train": {"total_steps": steps, "warmup_steps": warmup, "eval_interval": steps, "eval_episodes": 5,
                  "seed": seed, "torch_threads": 1}, **over})  # the thread count the thresholds were measured at
    result = run_local(cfg)
    return result.evals[-1].mean_return


def median_return_above(threshold, env, algo, aux, steps, warmup, **over) -> tuple[bool, dict[int, float]]:
    """Whether the median final return of seeds 0, 1, 2 is above `threshold`, and the returns it ran. Two
    seeds on one side of the threshold decide the median, so seed 2 runs only when seeds 0 and 1 disagree."""
    returns = {seed: final_return(env, algo, aux, steps, warmup, seed=seed, **over) for seed in SEEDS[:2]}
    if (returns[0] > threshold) != (returns[1] > threshold):
        returns[2] = final_return(env, algo, aux, steps, warmup, seed=2, **over)
    return sum(r > threshold for r in returns.values()) >= 2, returns


def test_sac_spf_small_learns_pendulum():
    above, returns = median_return_above(-700, "Pendulum-v1", "sac", "spf", 5000, 1000, encoder={"layers": 1})
    assert above, returns


def test_td3_raw_learns_pendulum():
    above, returns = median_return_above(-600, "Pendulum-v1", "td3", "raw", 6000, 1000)
    assert above, returns


def test_ppo_raw_learns_inverted_pendulum():
    above, returns = median_return_above(250, "InvertedPendulum-v5", "ppo", "raw", 32_000, 2000)
    assert above, returns


@pytest.fixture(scope="module")
def hopper_episodes():
    return collect("Hopper-v5", 100, seed=0), collect("Hopper-v5", 20, seed=1000)


def fixed_dataset_fit(episodes, distance: str, seed: int, precision: str = "fp32", updates: int = 500) -> dict:
    torch.set_num_threads(1)  # small networks: a second thread only adds contention (and changes the numbers)
    train, test = episodes
    return train_fixed("Hopper-v5", "small", distance, updates, train, test, seed=seed, precision=precision)


@pytest.mark.parametrize("seed", SEEDS)
def test_spf_with_mse_learns_the_future_that_the_data_shows(hopper_episodes, seed):
    fit = fixed_dataset_fit(hopper_episodes, "mse", seed)
    assert fit["last_loss"] < fit["first_loss"] - 5.0
    assert fit["future_cos_mid"] > 0.22  # worst seed 0.251; zero bootstrap 0.186, untrained -0.01
    assert fit["future_cos_edge"] > 0.25  # worst seed 0.304; untrained 0.015
    assert fit["future_mag_ratio"] > 0.26  # worst seed 0.286; zero bootstrap 0.237, untrained 0.04


def test_bf16_learns_what_fp32_learns_on_the_same_data(hopper_episodes):
    """bf16 must not change what is learned (issue 10): its fixed-dataset fit follows fp32's on the same seed, data
    and updates, statistic by statistic. Measured 2026-12-25 (seed 0, 200 updates): every statistic within 0.0005
    of fp32's (at 500 updates, seeds 0-2: within 0.001). Emulated bf16 costs 3.5x fp32 on a CPU without bf16
    matmuls, so the comparison runs 200 updates; the learned thresholds above are fp32's, on 3 seeds."""
    fp32, bf16 = (fixed_dataset_fit(hopper_episodes, "mse", 0, p, updates=200) for p in ("fp32", "bf16"))
    assert bf16["last_loss"] < bf16["first_loss"] - 5.0
    for name in ("future_cos_edge", "future_cos_mid", "future_cos_row0", "future_mag_ratio", "last_loss"):
        assert abs(bf16[name] - fp32[name]) < 0.005, (name, bf16[name], fp32[name])


@pytest.mark.parametrize("seed", SEEDS)
def test_spf_paper_cosine_learns_the_low_rows_only(hopper_episodes, seed):
    fit = fixed_dataset_fit(hopper_episodes, "cosine", seed)
    assert fit["last_loss"] < 3.5 * fit["first_loss"]  # worst seed 4.5x
    assert fit["future_cos_edge"] > 0.25  # worst seed 0.293; untrained 0.015
    assert fit["future_cos_row0"] > 0.5  # worst seed 0.677; untrained 0.15
    assert abs(fit["future_cos_mid"]) < 0.1  # the projected middle rows learn nothing of the future
