"""Peak resident memory (VmHWM) of every service of a running topology, paper preset.

Router, recorder, learner (1e6-transition replay) and two actors run for `--seconds`; each
process's peak RSS is read from /proc/<pid>/status. The replay's pages are only resident once
written, so the learner's figure is also projected to a full buffer (measured + unwritten bytes).
Targets (issue 3): an actor under 500 MB; the learner under 2 GB.

    python bench/memory.py [--env HalfCheetah-v5] [--aux spf] [--seconds 40]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from spf_core.buffers import ReplayBuffer
from spf_core.envs import env_dims

from topology import BenchTopology

REPLAY = 1_000_000


def peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--aux", default="spf")
    parser.add_argument("--seconds", type=float, default=40.0)
    args = parser.parse_args()
    train = {"replay_size": REPLAY, "warmup_steps": 2000, "pretrain_updates": 10, "eval_interval": 100_000_000}
    env = {"SPF_AGENT__ENV": args.env, "SPF_AGENT__ALGO": "sac", "SPF_AGENT__AUX": args.aux,
           "SPF_AGENT__PRESET": "paper", "SPF_AGENT__STEPS": "100000000", "SPF_AGENT__DEVICE": "cpu",
           "SPF_AGENT__OVERRIDES": json.dumps({"train": train})}
    peaks: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="spf-bench-") as tmp, BenchTopology(Path(tmp), "bench", env) as topo:
        topo.start("recorder", "recorder")
        topo.start("learner", "learner")
        topo.start("actor-0", "actor", "--id", "0")
        topo.start("actor-1", "actor", "--id", "1")
        t0 = time.monotonic()
        while time.monotonic() - t0 < args.seconds:
            time.sleep(1.0)
            for name, proc in topo.procs.items():
                if proc.poll() is None:
                    peaks[name] = max(peaks.get(name, 0.0), peak_rss_mb(proc.pid))
    obs_dim, act_dim = env_dims(args.env)
    full = ReplayBuffer(REPLAY, obs_dim, act_dim)
    replay_mb = sum(v.nbytes for v in vars(full).values() if hasattr(v, "nbytes")) / 2**20
    print(f"{args.env} sac-{args.aux} paper preset, replay {REPLAY:,} ({replay_mb:.0f} MB when full), "
          f"{args.seconds:.0f} s")
    for name, mb in sorted(peaks.items()):
        print(f"  {name:9s} peak RSS {mb:7.0f} MB")
    print(f"  learner projected with a full replay: <= {peaks['learner'] + replay_mb:.0f} MB")


if __name__ == "__main__":
    main()
