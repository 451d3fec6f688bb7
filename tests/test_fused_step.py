"""train.compile_scope = "step": SAC's whole update (aux + SAC, optimiser steps included) as one compiled function."""
import math
import os
import subprocess
import sys

import pytest
import torch
from torch import nn

from spf_core.agent import make_agent
from spf_core.config import make_config
from spf_core.fused_step import WholeStep, adam_state, masked_adam
from tests.test_core_updates import filled_buffer


def tiny(aux: str = "spf", **train):
    """The small preset on Hopper with one encoder layer (a compile's cost grows with its kernels)."""
    return make_config("Hopper-v5", "sac", aux, "small", overrides={"encoder": {"layers": 1}, "train": train})


@pytest.fixture(scope="module")
def hopper_buffer():
    return filled_buffer("Hopper-v5", 600)


def test_whole_update_traces_as_one_graph_without_breaks(hopper_buffer):
    """The aux update, SAC's three steps, their Adam steps and the Polyak average: one graph. A break (a float()
    of a loss, `requires_grad_`, `Optimizer.zero_grad`, a Python branch on a tensor) splits it."""
    agent = make_agent(tiny(), 11, 3)
    for opt in agent.optimizers().values():
        adam_state(opt)
    batches = agent.sample(hopper_buffer, 64), agent.sample(hopper_buffer, 64)
    with torch._dynamo.config.patch(trace_autograd_ops=True):
        explained = torch._dynamo.explain(WholeStep(agent).update)(*batches)
    assert (explained.graph_count, explained.graph_break_count) == (1, 0), explained.break_reasons


def rounding_noise(name: str) -> bool:
    """The encoder's and aux heads' biases and BatchNorm running means. Most of those biases feed a BatchNorm,
    directly or through a Linear layer, which removes them: their gradient is zero up to rounding, and Adam
    turns rounding into steps of about its learning rate (as do the running means of the layers they feed)."""
    return name.startswith(("aux.", "policy.phi_s.")) and name.endswith(("bias", "running_mean"))


def assert_same_update(agent, other: dict, start: dict, steps: int) -> None:
    """`agent` (eager) and the whole-step agent's state `other`: the same tensors moved, counters equal, every
    float within rounding (1e-4), those of `rounding_noise` within two Adam steps of the aux learning rate per
    update."""
    eager = agent.state_dict()
    lr_steps = 2 * agent.cfg.aux.lr * steps
    for name, value in eager.items():
        assert torch.equal(value, start[name]) == torch.equal(other[name], start[name]), name
        if value.is_floating_point():
            torch.testing.assert_close(other[name], value, rtol=0, atol=lr_steps if rounding_noise(name) else 1e-4)
        else:
            assert torch.equal(other[name], value), name


def test_masked_adam_is_adams_step_and_skips_a_non_finite_loss():
    torch.manual_seed(0)
    w = nn.Parameter(torch.randn(5, 3))
    reference, opt = nn.Parameter(w.detach().clone()), torch.optim.Adam([w], lr=0.01)
    ref_opt = torch.optim.Adam([reference], lr=0.01)
    for _ in range(3):
        x = torch.randn(3)
        (reference @ x).square().sum().backward()
        ref_opt.step(), ref_opt.zero_grad()
        loss = (w @ x).square().sum()
        assert masked_adam(opt, adam_state(opt), torch.autograd.grad(loss, [w]), loss) == loss
    torch.testing.assert_close(w, reference)
    before = {k: v.clone() for k, v in opt.state[w].items()}, w.detach().clone()
    loss = (w * math.nan).sum()
    assert math.isnan(masked_adam(opt, adam_state(opt), torch.autograd.grad(loss, [w]), loss))
    assert torch.equal(w, before[1]) and all(torch.equal(opt.state[w][k], v) for k, v in before[0].items())


def test_whole_update_run_eagerly_is_the_eager_update(hopper_buffer):
    """The whole-step function without compiling (its fallback) against `rl_step`'s eager path: what it does,
    in which order, with which modes and parameters, is the eager update's (3 updates after 2 of pre-training)."""
    agents = [make_agent(tiny(), 11, 3), make_agent(tiny(), 11, 3)]
    agents[1].whole_step = WholeStep(agents[1])
    agents[1].whole_step.compiled = None
    start = {k: v.clone() for k, v in agents[0].state_dict().items()}
    for agent in agents:
        agent.pretrain(hopper_buffer, 2)
    for _ in range(3):
        eager, whole = (agent.rl_step(hopper_buffer) for agent in agents)
        assert whole == pytest.approx(eager, rel=1e-4, abs=1e-6)
    assert_same_update(agents[0], agents[1].state_dict(), start, 5)


RUN = """
import sys, torch
from spf_core.agent import make_agent
from spf_core.checkpoint import state_hash
from tests.test_core_updates import filled_buffer
from tests.test_fused_step import tiny
torch.set_num_threads(1)
buf = filled_buffer("Hopper-v5", 600)
hashes = []
for _ in range(2):  # the second agent compiles its own step, from inductor's cache as a reproduce process would
    agent = make_agent(tiny("ofe", compile=True, compile_scope="step"), 11, 3)
    assert agent.runtime.compiling and agent.whole_step is not None
    agent.pretrain(buf, 2)
    metrics = [agent.rl_step(buf) for _ in range(3)]
    assert agent.whole_step.compiled is not None
    hashes.append(state_hash(agent))
torch.save({"metrics": metrics, "state": agent.state_dict(), "hashes": hashes}, sys.argv[1])
"""


@pytest.mark.slow
@pytest.mark.timeout(1800)  # a process compiles the whole update (minutes on 2 busy cores)
def test_compiled_whole_update_matches_eager(hopper_buffer, tmp_path):
    """Three compiled whole updates (after two eager pre-training updates, whose Adam state they continue) in a
    process of their own against eager ones here: the same metrics and weights up to rounding, the same tensors
    moved, the same counters; and a second agent, compiling its step again from inductor's cache as a
    `spf reproduce` process would, gets the same bits. The suite's one compile (bf16 under it is
    `bench/learner_step.py`'s and docs/benchmarks.md's, not a test's), on OFENet's aux task: the same whole step
    (an aux loss training the encoder, SAC's three losses, every Adam step, the Polyak average) in fewer kernels
    than SPF's, whose cold compile took 69 s against OFE's 43 s (2026-12-25, 2-core AMD EPYC, a fresh
    TORCHINDUCTOR_CACHE_DIR). SPF's whole update is held to one graph and to the eager update by the tests above."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    r = subprocess.run([sys.executable, "-c", RUN, str(tmp_path / "0.pt")], check=False, capture_output=True,
                       text=True, timeout=1500, cwd=root)
    assert r.returncode == 0, r.stderr[-3000:]
    runs = [torch.load(tmp_path / "0.pt")]
    assert runs[0]["hashes"][0] == runs[0]["hashes"][1]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the compiled runs: another thread count rounds otherwise, and near-dead ReLUs flip
    try:
        eager = make_agent(tiny("ofe"), 11, 3)
        start = {k: v.clone() for k, v in eager.state_dict().items()}
        eager.pretrain(hopper_buffer, 2)
        for compiled in runs[0]["metrics"]:
            assert compiled == pytest.approx(eager.rl_step(hopper_buffer), rel=1e-3, abs=1e-5)
    finally:
        torch.set_num_threads(threads)
    assert_same_update(eager, runs[0]["state"], start, 5)
