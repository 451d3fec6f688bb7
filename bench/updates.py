"""Learner update throughput at batch 256, paper preset, HalfCheetah dims; ratios side by side.

Prints, all measured in this one run on this machine:
  * updates/s of one full per-env-step update (aux + SAC) for raw, ofe and spf;
  * spf's time per update over its matmul roofline: FLOPs of one update (torch's FlopCounterMode)
    divided by the sgemm rate of a large square matmul measured in the same process;
  * where spf's time goes: its aux and SAC halves, and one Linear of the predictor head alone (the
    floor any update of these shapes can reach here), each as time over its own roofline;
  * SAC-raw against a CleanRL-style reference SAC (two separate Q MLPs, the usual loop) at the
    same sizes: the ratio > 1 means ours is faster.
  * bytes per transition of the replay ring (1e6 HalfCheetah transitions).

    python bench/updates.py [--device auto] [--threads 1] [--seconds 3]
"""
from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from spf_core.agent import Agent, resolve_device
from spf_core.buffers import ReplayBuffer
from spf_core.config import make_config

OBS, ACT, BATCH = 17, 6, 256


def filled_buffer(n: int = 20_000) -> ReplayBuffer:
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(n, OBS, ACT)
    obs = rng.normal(size=(n + 1, OBS)).astype(np.float32)
    buf.add(obs[:-1], rng.uniform(-1, 1, (n, ACT)).astype(np.float32), rng.normal(size=n).astype(np.float32),
            obs[1:], np.zeros(n, bool), np.zeros(n, bool), np.arange(n) // 1000)
    return buf


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def rate(fn, device: torch.device, seconds: float) -> float:
    """Calls per second of fn, after a warm-up."""
    for _ in range(3):
        fn()
    sync(device)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    sync(device)
    return n / (time.perf_counter() - t0)


def sgemm_flops(device: torch.device, seconds: float) -> float:
    size = 2048 if device.type == "cpu" else 8192
    a, b = torch.randn(size, size, device=device), torch.randn(size, size, device=device)
    return rate(lambda: a @ b, device, seconds) * 2 * size ** 3


def count_flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


class ReferenceSAC:
    """A CleanRL-style SAC at the same sizes: separate Q nets, three optimisers, the common loop."""

    def __init__(self, device: torch.device, hidden: int = 256):
        def q() -> nn.Module:
            return nn.Sequential(nn.Linear(OBS + ACT, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 1)).to(device)

        self.q1, self.q2 = q(), q()
        self.q1_t, self.q2_t = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.actor = nn.Sequential(nn.Linear(OBS, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                   nn.Linear(hidden, 2 * ACT)).to(device)
        self.log_alpha = torch.zeros(1, requires_grad=True, device=device)
        self.q_opt = torch.optim.Adam(list(self.q1.parameters()) + list(self.q2.parameters()), lr=3e-4)
        self.pi_opt = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.a_opt = torch.optim.Adam([self.log_alpha], lr=3e-4)

    def pi(self, obs):
        mean, log_std = self.actor(obs).chunk(2, -1)
        log_std = -5 + 3.5 * (torch.tanh(log_std) + 1)
        normal = torch.distributions.Normal(mean, log_std.exp())
        u = normal.rsample()
        a = torch.tanh(u)
        logp = (normal.log_prob(u) - torch.log(1 - a.pow(2) + 1e-6)).sum(-1, keepdim=True)
        return a, logp

    def update(self, b) -> None:
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            a2, logp2 = self.pi(b.next_obs)
            x2 = torch.cat([b.next_obs, a2], -1)
            q_t = torch.min(self.q1_t(x2), self.q2_t(x2)) - alpha * logp2
            y = b.rew[:, None] + 0.99 * b.not_done[:, None] * q_t
        x = torch.cat([b.obs, b.act], -1)
        q_loss = F.mse_loss(self.q1(x), y) + F.mse_loss(self.q2(x), y)
        self.q_opt.zero_grad()
        q_loss.backward()
        self.q_opt.step()
        a, logp = self.pi(b.obs)
        xa = torch.cat([b.obs, a], -1)
        pi_loss = (alpha * logp - torch.min(self.q1(xa), self.q2(xa))).mean()
        self.pi_opt.zero_grad()
        pi_loss.backward()
        self.pi_opt.step()
        a_loss = (-self.log_alpha.exp() * (logp.detach() - ACT)).mean()
        self.a_opt.zero_grad()
        a_loss.backward()
        self.a_opt.step()
        with torch.no_grad():
            for net, tgt in ((self.q1, self.q1_t), (self.q2, self.q2_t)):
                for p, tp in zip(net.parameters(), tgt.parameters()):
                    tp.data.mul_(0.995).add_(0.005 * p.data)


def roofline_ratio(fn, device: torch.device, peak: float, seconds: float) -> tuple[float, float]:
    """(ms per call, time / matmul roofline) of fn."""
    per_call = 1 / rate(fn, device, seconds)
    return per_call * 1e3, per_call / (count_flops(fn) / peak)


def spf_parts(agent: Agent, buffer: ReplayBuffer, device: torch.device, peak: float, seconds: float) -> None:
    """Where spf's time goes: its aux and SAC halves, and the floor set by one big Linear at batch 256."""
    aux_batch, rl_batch = agent.sample(buffer, BATCH), agent.sample(buffer, BATCH)
    head = agent.aux.predictor.heads  # the largest layer of the update (predictor_units -> 2*K*D)
    hidden = torch.randn(BATCH, head.in_features, device=device)
    parts = {"aux update (SPF loss)": lambda: agent.aux.update(aux_batch, agent.next_action),
             "SAC update (frozen encoder)": lambda: agent.rl.update(rl_batch, agent.aux.encoder),
             f"one Linear {head.in_features}->{head.out_features} fwd+bwd": lambda: head(hidden).sum().backward()}
    for name, fn in parts.items():
        ms, ratio = roofline_ratio(fn, device, peak, seconds)
        print(f"  spf part: {name:34s} {ms:7.2f} ms  time/roofline = {ratio:5.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the learner's default is 1)")
    parser.add_argument("--seconds", type=float, default=3.0, help="measuring time per variant")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    buffer = filled_buffer()
    print(f"device={device} threads={args.threads} batch={BATCH} HalfCheetah dims obs={OBS} act={ACT}")

    peak = sgemm_flops(device, args.seconds)
    print(f"sgemm: {peak / 1e9:.1f} GFLOP/s")
    rates: dict[str, float] = {}
    for aux in ("raw", "ofe", "spf"):
        cfg = make_config("HalfCheetah-v5", "sac", aux, "paper")
        agent = Agent(cfg, OBS, ACT, device=device)
        step = lambda: agent.sac_step(buffer)  # noqa: E731
        rates[aux] = rate(step, device, args.seconds)
        flops = count_flops(step)
        roofline = flops / peak
        print(f"sac-{aux:4s} paper preset: {rates[aux]:8.1f} updates/s  {flops / 1e9:6.2f} GFLOP/update  "
              f"time/roofline = {1 / rates[aux] / roofline:5.2f}x")

    spf_parts(agent, buffer, device, peak, args.seconds)

    ref = ReferenceSAC(device)
    ref_rate = rate(lambda: ref.update(buffer.sample(BATCH, np.random.default_rng(), device)), device, args.seconds)
    print(f"reference CleanRL-style SAC-raw: {ref_rate:8.1f} updates/s; ours/reference = {rates['raw'] / ref_rate:5.2f}x")
    big = ReplayBuffer(1_000_000, OBS, ACT)
    nbytes = sum(v.nbytes for v in vars(big).values() if isinstance(v, np.ndarray))
    print(f"replay: {nbytes / 1e6:.0f} MB for 1e6 HalfCheetah transitions ({nbytes / 1e6:.0f} bytes/transition)")


if __name__ == "__main__":
    main()
