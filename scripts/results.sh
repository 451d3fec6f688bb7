#!/usr/bin/env bash
# The committed comparison of docs/results.md: SAC-raw, SAC-OFE and SAC-SPF (small preset) on
# HalfCheetah-v5, 2 seeds each, every run through the distributed system (`spf up`, 2 actors),
# then the figures. STEPS defaults to 40000 env steps per run (about 45 min on 2 CPU cores in all).
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS="${STEPS:-40000}"
OUT="${OUT:-runs/results}"
bash scripts/setup.sh
for seed in 0 1; do
  for aux in raw ofe spf; do
    .venv/bin/spf up --env HalfCheetah-v5 --algo sac --aux "$aux" --preset small --actors 2 --steps "$STEPS" \
      --seed "$seed" --run-id "cheetah-$aux-s$seed" --run-dir "$OUT" --set train.eval_interval=4000
  done
done
.venv/bin/spf plot curves "$OUT"/cheetah-*/cheetah-*.mcap -o docs/figures/curves.png
.venv/bin/spf plot recovered --checkpoint "$OUT"/cheetah-spf-s0/checkpoints/cheetah-spf-s0/latest.pt -o docs/figures/recovered.png
.venv/bin/spf plot dtft --checkpoint "$OUT"/cheetah-spf-s0/checkpoints/cheetah-spf-s0/latest.pt -o docs/figures/dtft.png
for f in "$OUT"/cheetah-*/cheetah-*.mcap; do .venv/bin/spf eval "$f" --version latest --episodes 10; done
