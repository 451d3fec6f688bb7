"""Does the SPF predictor learn the real future? The fixed-dataset experiment.

Episodes of a fixed behaviour policy (uniform random) on a MuJoCo task go into the replay ring;
an SPF aux task is trained on them alone for N updates, with a_{t+1} drawn from that same
behaviour policy (so the TD target estimates the future the data shows); the prediction on
held-out episodes is compared with their empirical discounted DTFT (row cosine, magnitude
ratio; `spf_core.prediction_quality`).

    python scripts/future_fit.py --env HalfCheetah-v5 --preset small --updates 5000 --distance cosine mse
"""
from __future__ import annotations

import argparse
import json
import time

import torch

from spf_core.fixed_dataset import collect, train_fixed


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="HalfCheetah-v5")
    p.add_argument("--preset", default="small")
    p.add_argument("--updates", type=int, default=5000)
    p.add_argument("--episodes", type=int, default=20, help="training episodes (4 more are held out)")
    p.add_argument("--distance", nargs="+", default=["cosine", "mse"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", help="write the results here")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    train, test = collect(args.env, args.episodes, args.seed), collect(args.env, 4, args.seed + 1000)
    results = []
    for distance in args.distance:
        t0 = time.time()
        r = train_fixed(args.env, args.preset, distance, args.updates, train, test, args.seed)
        r.pop("aux"), r.pop("cfg")
        r["seconds"] = round(time.time() - t0, 1)
        results.append(r)
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items() if k != "curve"}),
              flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"env": args.env, "preset": args.preset, "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
