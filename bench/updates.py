"""Learner update throughput at batch 256, paper preset, HalfCheetah dims; every setting side by side.

Prints, all measured in this one run on this machine:
  * the fp32 and bf16 matmul rates (a large square matmul: the roofline of each precision);
  * updates/s of one full per-env-step update (aux + SAC) for raw, ofe and spf in four settings:
    fp32 eager (the default), bf16 eager, fp32 compiled, bf16 compiled (`train.precision`,
    `train.compile`), each as a ratio to fp32 eager and as time per update over its roofline
    (FLOPs of one update, torch's FlopCounterMode, over the matmul rate of its precision);
  * the same for every `--threads` count (one child process per count: compiled code is specialised
    to the thread count), then a summary: each setting on every thread count, the targets, and the
    estimated wall time of a 1M-step SAC-SPF paper run at the best setting;
  * where spf's time goes at fp32 eager and bf16 compiled: its aux and SAC halves and one Linear of
    the predictor head alone (the floor any update of these shapes can reach here);
  * SAC-raw against a CleanRL-style reference SAC (two separate Q MLPs, the usual loop) at the same
    sizes: the ratio > 1 means ours is faster; bytes per transition of the replay ring.

Settings are measured in interleaved slices (round robin) and each keeps its best slice, so load from
other processes on a shared machine hits every setting alike. Compilation happens before measuring
(its time is printed).

    python bench/updates.py [--device auto] [--threads 1,2] [--seconds 4] [--aux raw,ofe,spf]
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as every spf process runs (services/cli/__init__.py)

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch import nn  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spf_core.agent import Agent, make_agent, resolve_device  # noqa: E402
from spf_core.buffers import ReplayBuffer  # noqa: E402
from spf_core.config import make_config  # noqa: E402
from spf_core.cores import available_cores  # noqa: E402

OBS, ACT, BATCH = 17, 6, 256
SETTINGS = {"fp32 eager": ("fp32", False), "bf16 eager": ("bf16", False),
            "fp32 compiled": ("fp32", True), "bf16 compiled": ("bf16", True)}
BASELINE = "fp32 eager"
PAPER_STEPS, PAPER_WARMUP, PAPER_PRETRAIN = 1_000_000, 10_000, 10_000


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


def rate(fn, device: torch.device, seconds: float, warmup: int = 3) -> float:
    """Calls per second of fn, after a warm-up."""
    for _ in range(warmup):
        fn()
    sync(device)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or n == 0:
        fn()
        n += 1
    sync(device)
    return n / (time.perf_counter() - t0)


def interleaved_rates(fns: dict[str, object], device: torch.device, seconds: float, slices: int) -> dict[str, float]:
    """Best-slice calls/s of each fn, measured round robin in `slices` slices of seconds/slices each."""
    best = dict.fromkeys(fns, 0.0)
    for _ in range(slices):
        for name, fn in fns.items():
            best[name] = max(best[name], rate(fn, device, seconds / slices, warmup=1))
    return best


def matmul_flops(device: torch.device, seconds: float, slices: int) -> dict[str, float]:
    """FLOP/s of a large square matmul in fp32 and in bf16 (best interleaved slice of each)."""
    size = 2048 if device.type == "cpu" else 8192
    mats = {name: [torch.randn(size, size, device=device, dtype=dtype) for _ in range(2)]
            for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16))}
    fns = {name: (lambda a, b: lambda: a @ b)(*ab) for name, ab in mats.items()}
    return {name: r * 2 * size ** 3 for name, r in interleaved_rates(fns, device, seconds, slices).items()}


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


def agent_for(aux: str, setting: str, device: torch.device) -> Agent:
    precision, compiled = SETTINGS[setting]
    cfg = make_config("HalfCheetah-v5", "sac", aux, "paper",
                      overrides={"train": {"precision": precision, "compile": compiled}})
    return make_agent(cfg, OBS, ACT, device=device)


def spf_parts(agents: dict[str, Agent], buffer: ReplayBuffer, device: torch.device, peaks: dict[str, float],
              seconds: float) -> list[dict]:
    """Where spf's time goes, per setting: its aux and SAC halves, and one Linear of the predictor head.

    FLOPs are counted once, eagerly, on the first setting's agent (every setting does the same math).
    """
    rows, flops = [], {}
    for setting, agent in agents.items():
        aux_batch, rl_batch = agent.sample(buffer, BATCH), agent.sample(buffer, BATCH)
        head = agent.aux.predictor.heads  # the largest layer of the update (predictor_units -> 2*K*D)
        hidden = torch.randn(BATCH, head.in_features, device=device)

        def aux_update():
            with agent.runtime.autocast():
                agent.aux.update(aux_batch, agent.next_action)

        def sac_update():
            with agent.runtime.autocast():
                agent.rl.update(rl_batch, agent.aux.encoder)

        def linear():
            with agent.runtime.autocast():
                head(hidden).float().sum().backward()

        parts = {"aux update (SPF loss)": aux_update, "SAC update (frozen encoder)": sac_update,
                 f"one Linear {head.in_features}->{head.out_features} fwd+bwd": linear}
        peak = peaks[SETTINGS[setting][0]]
        for name, fn in parts.items():
            if name not in flops:
                flops[name] = count_flops(fn)
            per_call = 1 / rate(fn, device, seconds)
            rows.append({"setting": setting, "part": name, "ms": per_call * 1e3,
                         "roofline": per_call / (flops[name] / peak)})
    return rows


def measure(device: torch.device, threads: int, auxes: list[str], seconds: float, slices: int) -> dict:
    """Everything for one thread count (run in its own process)."""
    torch.set_num_threads(threads)
    buffer = filled_buffer()
    peaks = matmul_flops(device, 4.0, 2 * slices)
    result: dict = {"threads": threads, "device": str(device), "peaks": peaks, "rows": [], "compile_s": {}}
    spf_agents: dict[str, Agent] = {}
    for aux in auxes:
        agents = {s: agent_for(aux, s, device) for s in SETTINGS}
        flops = count_flops(lambda: agents[BASELINE].rl_step(buffer))
        steps = {}
        for setting, agent in agents.items():
            t0 = time.perf_counter()
            for _ in range(3):  # compiles (compiled settings) and warms up
                agent.rl_step(buffer)
            sync(device)
            result["compile_s"][f"{aux} {setting}"] = time.perf_counter() - t0
            steps[setting] = (lambda a: lambda: a.rl_step(buffer))(agent)
        rates = interleaved_rates(steps, device, seconds * len(steps), slices)
        for setting, r in rates.items():
            peak = peaks[SETTINGS[setting][0]]
            result["rows"].append({"aux": aux, "setting": setting, "rate": r, "gflop": flops / 1e9,
                                   "roofline": (1 / r) / (flops / peak), "vs_fp32_eager": r / rates[BASELINE]})
        if aux == "spf":
            spf_agents = {s: agents[s] for s in (BASELINE, "bf16 compiled")}
    if spf_agents:
        result["parts"] = spf_parts(spf_agents, buffer, device, peaks, seconds / 2)
    ref = ReferenceSAC(device)
    raw = agent_for("raw", BASELINE, device)
    ref_rates = interleaved_rates(
        {"ours": lambda: raw.rl_step(buffer),
         "reference": lambda: ref.update(buffer.sample(BATCH, np.random.default_rng(), device))},
        device, 2 * seconds, slices)
    result["reference"] = ref_rates
    return result


def print_one(res: dict) -> None:
    p = res["peaks"]
    print(f"\n== device={res['device']} threads={res['threads']} batch={BATCH} HalfCheetah dims obs={OBS} act={ACT}")
    print(f"matmul roofline: fp32 {p['fp32'] / 1e9:.0f} GFLOP/s, bf16 {p['bf16'] / 1e9:.0f} GFLOP/s "
          f"({p['bf16'] / p['fp32']:.1f}x)")
    print(f"{'variant':10s} {'setting':14s} {'updates/s':>10s} {'vs fp32 eager':>14s} {'GFLOP/upd':>10s} "
          f"{'time/roofline':>14s} {'warm-up+compile':>16s}")
    for r in res["rows"]:
        print(f"sac-{r['aux']:6s} {r['setting']:14s} {r['rate']:10.1f} {r['vs_fp32_eager']:13.2f}x {r['gflop']:10.2f} "
              f"{r['roofline']:13.2f}x {res['compile_s'][r['aux'] + ' ' + r['setting']]:15.1f}s")
    for r in res.get("parts", []):
        print(f"  spf part, {r['setting']:13s}: {r['part']:34s} {r['ms']:7.2f} ms  "
              f"time/roofline = {r['roofline']:5.2f}x")
    ref = res["reference"]
    print(f"reference CleanRL-style SAC-raw: {ref['reference']:8.1f} updates/s; ours (fp32 eager) {ref['ours']:8.1f}: "
          f"ours/reference = {ref['ours'] / ref['reference']:5.2f}x")


def print_summary(results: list[dict]) -> None:
    threads = [r["threads"] for r in results]
    rate = {(res["threads"], r["aux"], r["setting"]): r["rate"] for res in results for r in res["rows"]}
    auxes = list(dict.fromkeys(r["aux"] for r in results[0]["rows"]))
    print("\n== summary: updates/s (x fp32 eager on 1 thread)")
    columns = " ".join(f"{f'{t} thread' + ('s' if t > 1 else ''):>18s}" for t in threads)
    print(f"{'variant':10s} {'setting':14s} " + columns)
    for aux in auxes:
        base = rate[(threads[0], aux, BASELINE)]
        for setting in SETTINGS:
            cells = " ".join(f"{rate[(t, aux, setting)]:9.1f} ({rate[(t, aux, setting)] / base:4.2f}x)"
                             for t in threads)
            print(f"sac-{aux:6s} {setting:14s} {cells}")
    if "spf" not in auxes:
        return
    t1 = threads[0]
    best1 = max(SETTINGS, key=lambda s: rate[(t1, "spf", s)])
    base = rate[(t1, "spf", BASELINE)]
    print(f"target: spf on {t1} thread >= 3x fp32 eager: best {best1} {rate[(t1, 'spf', best1)] / base:.2f}x")
    for t in threads[1:]:
        best_t = max(SETTINGS, key=lambda s: rate[(t, "spf", s)])
        print(f"target: spf on {t} threads >= 1.6x its {t1}-thread best: {best_t} "
              f"{rate[(t, 'spf', best_t)] / rate[(t1, 'spf', best1)]:.2f}x")
    if "raw" in auxes:
        best_raw = max(SETTINGS, key=lambda s: rate[(t1, "raw", s)])
        print(f"target: sac-raw at least as fast as fp32 eager: best {best_raw} "
              f"{rate[(t1, 'raw', best_raw)] / rate[(t1, 'raw', BASELINE)]:.2f}x")
    (bt, bs) = max(((t, s) for t in threads for s in SETTINGS), key=lambda k: rate[(k[0], "spf", k[1])])
    r = rate[(bt, "spf", bs)]
    hours = (PAPER_STEPS - PAPER_WARMUP + PAPER_PRETRAIN) / r / 3600
    print(f"estimated 1M-step SAC-SPF paper run (990k SAC steps + 10k pre-training updates), learner-bound, at the "
          f"best setting ({bs}, {bt} thread{'s' if bt > 1 else ''}, {r:.1f} updates/s): {hours:.1f} h "
          f"(fp32 eager, {t1} thread: {(PAPER_STEPS - PAPER_WARMUP + PAPER_PRETRAIN) / base / 3600:.1f} h)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--threads", default=None,
                        help="comma-separated torch thread counts (default: 1 and the cores available, e.g. 1,2)")
    parser.add_argument("--seconds", type=float, default=4.0, help="measuring time per setting and variant")
    parser.add_argument("--slices", type=int, default=4, help="interleaved slices per setting (best one kept)")
    parser.add_argument("--aux", default="raw,ofe,spf", help="comma-separated variants")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    device = resolve_device(args.device)
    auxes = args.aux.split(",")
    if args.child:  # one thread count, results as JSON on the last line
        print(json.dumps(measure(device, int(args.threads), auxes, args.seconds, args.slices)))
        return
    threads = [int(t) for t in args.threads.split(",")] if args.threads else sorted({1, available_cores()})
    results = []
    for t in threads:
        cmd = [sys.executable, __file__, "--child", "--device", args.device, "--threads", str(t),
               "--seconds", str(args.seconds), "--slices", str(args.slices), "--aux", args.aux]
        proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONWARNINGS": "ignore"})
        if proc.returncode != 0:
            sys.exit(f"bench child for {t} threads failed:\n{proc.stderr[-3000:]}")
        results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print_one(results[-1])
        sys.stdout.flush()
    print_summary(results)
    big = ReplayBuffer(1_000_000, OBS, ACT)
    nbytes = sum(v.nbytes for v in vars(big).values() if isinstance(v, np.ndarray))
    print(f"replay: {nbytes / 1e6:.0f} MB for 1e6 HalfCheetah transitions ({nbytes / 1e6:.0f} bytes/transition)")


if __name__ == "__main__":
    main()
