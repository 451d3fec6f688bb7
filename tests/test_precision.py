"""train.precision, train.compile and train.torch_threads: bf16 changes speed, not what is learned."""
import logging
import os

import numpy as np
import pytest
import torch

from spf_core.agent import make_agent
from spf_core.checkpoint import state_hash
from spf_core.config import make_config
from spf_core.fourier import discounted_dtft, fourier_td_target
from spf_core.runtime import Runtime, _Compiled, apply_threads, resolve_threads
from tests.test_core_updates import filled_buffer
from tests.test_fourier import random_walk


def small(precision="fp32", compile=False, kind="spf", layers=None, **train):
    """The small preset on Hopper; `layers` shrinks the encoder (a compile's cost grows with its kernels)."""
    encoder = {} if layers is None else {"encoder": {"layers": layers}}
    return make_config("Hopper-v5", "sac", kind, "small",
                       overrides={"train": {"precision": precision, "compile": compile, **train}, **encoder})


@pytest.fixture(scope="module")
def hopper_buffer():
    return filled_buffer("Hopper-v5", 600)


@pytest.mark.parametrize("L", [128, 31])
def test_td_target_fixed_point_holds_in_fp32_under_bf16_autocast(L):
    """The recursion runs in fp32 inside a bf16 update: F_t = s_{t+1} + Gamma F_{t+1} to fp32 accuracy."""
    gamma, T, D = 0.99, 4000, 5
    states = random_walk(T + 10, D, seed=3)
    t = 2
    F_t = discounted_dtft(states[t + 1:], gamma, L)
    F_next = discounted_dtft(states[t + 2:], gamma, L)
    f32 = lambda x: torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32)[None]  # noqa: E731
    with Runtime(small("bf16").train, torch.device("cpu")).autocast():
        y_re, y_im = fourier_td_target(f32(states[t + 1]), f32(F_next.real), f32(F_next.imag), gamma, L,
                                       torch.ones(1))
    assert y_re.dtype == y_im.dtype == torch.float32
    scale = np.abs(F_t).max()
    np.testing.assert_allclose(y_re[0].numpy(), F_t.real, atol=1e-6 * scale)
    np.testing.assert_allclose(y_im[0].numpy(), F_t.imag, atol=1e-6 * scale)


def test_bf16_aux_update_computes_target_and_loss_in_fp32(hopper_buffer):
    agent = make_agent(small("bf16"), 11, 3)
    batch = agent.sample(hopper_buffer, 64)
    with agent.runtime.autocast():
        y_re, y_im = agent.aux.td_target(batch, agent.next_action)
        pred_re, _ = agent.aux.predict(batch.obs, batch.act)
        loss, _ = agent.aux.loss(batch, agent.next_action)
        hidden = agent.aux.encoder.phi_s[0].linear(batch.obs)
    assert hidden.dtype == torch.bfloat16  # the networks do run in bf16
    assert y_re.dtype == y_im.dtype == pred_re.dtype == loss.dtype == torch.float32


def test_bf16_keeps_fp32_master_weights_and_optimiser_state(hopper_buffer):
    agent = make_agent(small("bf16"), 11, 3)
    for _ in range(3):
        metrics = agent.rl_step(hopper_buffer)
    assert all(np.isfinite(v) for v in metrics.values()), metrics
    assert all(p.dtype == torch.float32 for p in agent.parameters())
    for opt in agent.optimizers().values():
        for state in opt.state.values():
            assert all(v.dtype == torch.float32 for k, v in state.items() if k != "step")


def test_bf16_losses_track_fp32_on_the_same_batches(hopper_buffer):
    """Same seed, same batches: bf16 and fp32 losses of the first updates agree to bf16 accuracy."""
    losses = {}
    for precision in ("fp32", "bf16"):
        agent = make_agent(small(precision), 11, 3)
        losses[precision] = [agent.rl_step(hopper_buffer) for _ in range(3)]
    for m32, m16 in zip(losses["fp32"], losses["bf16"]):
        for key in ("aux_loss", "critic_loss", "actor_loss"):
            assert m16[key] == pytest.approx(m32[key], rel=0.05, abs=0.02), (key, m32[key], m16[key])


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_same_seed_same_precision_gives_identical_weights(precision, hopper_buffer):
    """What `spf reproduce` rests on: an update sequence is deterministic on the CPU at either precision."""
    hashes = set()
    for _ in range(2):
        agent = make_agent(small(precision), 11, 3)
        agent.pretrain(hopper_buffer, 2)
        for _ in range(3):
            agent.rl_step(hopper_buffer)
        hashes.add(state_hash(agent))
    assert len(hashes) == 1


def test_torch_threads_zero_means_every_core_of_this_process():
    assert resolve_threads(3) == 3
    assert resolve_threads(0) == len(os.sched_getaffinity(0))
    before = torch.get_num_threads()
    try:
        assert apply_threads(small(torch_threads=0).train) == len(os.sched_getaffinity(0)) == torch.get_num_threads()
    finally:
        torch.set_num_threads(before)


def test_without_a_cxx_compiler_compile_warns_and_runs_eagerly(monkeypatch, caplog):
    """Inductor with a C++ compiler that does not exist: a warning names the cause, results are eager ones."""
    import spf_core.runtime as runtime

    monkeypatch.setattr(torch._inductor.config.cpp, "cxx", ("spf-no-such-c++-compiler",))
    monkeypatch.setattr(runtime, "_probe", {})
    scale = float(np.random.default_rng().uniform(2, 3))  # a graph no cache holds

    def fn(x):
        return torch.sin(x) * scale + 1

    x = torch.linspace(0, 1, 7)
    with caplog.at_level(logging.WARNING, logger="spf.runtime"):
        assert not runtime.compile_available(torch.device("cpu"))
        wrapped = _Compiled(fn, "test update")
        assert torch.equal(wrapped(x), fn(x))
        assert torch.equal(wrapped(x), fn(x))
    messages = [r.getMessage() for r in caplog.records]
    assert any("torch.compile is unavailable" in m for m in messages), messages
    assert any("runs eagerly from now on" in m for m in messages), messages
    assert wrapped.compiled is None


@pytest.mark.parametrize("module", ["spf_core", "services.cli"])
def test_openmp_threads_sleep_when_idle_unless_the_environment_says_otherwise(module):
    """Spinning OpenMP threads made a 2-thread learner beside a busy process 30x slower (README): importing
    spf_core or the `spf` command before torch sets OMP_WAIT_POLICY=PASSIVE, and leaves a user's own choice."""
    import subprocess
    import sys

    code = f"import os, {module}, torch; print(os.environ.get('OMP_WAIT_POLICY'))"
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "PASSIVE"
    out = subprocess.run([sys.executable, "-c", code], env={**env, "OMP_WAIT_POLICY": "ACTIVE"},
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "ACTIVE"


def test_bf16_hardware_is_read_from_the_cpu_flags_not_from_onednn():
    """oneDNN calls bf16 supported on any AVX512 CPU, where it only emulates it (5x slower matmuls here)."""
    from spf_core.runtime import cpu_flags_have_bf16_matmul

    avx512 = "processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512bw avx512_vnni\n"
    assert not cpu_flags_have_bf16_matmul(avx512)
    assert cpu_flags_have_bf16_matmul(avx512.replace("avx512_vnni", "avx512_vnni avx512_bf16"))
    assert cpu_flags_have_bf16_matmul(avx512 + "flags\t\t: amx_bf16 amx_tile\n")
    assert not cpu_flags_have_bf16_matmul("no flags here\n")


def test_each_compiled_loss_is_one_graph_without_breaks(hopper_buffer):
    """What `train.compile` compiles (the aux loss, SAC's critic and actor losses) traces as one graph each:
    a graph break (a float() of a tensor inside a loss) splits it, compiling twice and syncing mid-update."""
    agent = make_agent(small("bf16"), 11, 3)
    batch = agent.sample(hopper_buffer, 64, agent.n_future)
    with agent.runtime.autocast():
        z_s = agent.aux.encoder.state(batch.obs)
        for fn, args in ((agent.aux.loss, (batch, agent.next_action)),
                         (agent.rl.critic_loss, (batch, agent.aux.encoder)),
                         (agent.rl.actor_loss, (z_s, agent.aux.encoder))):
            explained = torch._dynamo.explain(fn)(*args)
            assert (explained.graph_count, explained.graph_break_count) == (1, 0), explained.break_reasons
