#!/usr/bin/env bash
# Set up .venv (create or reuse) and run the whole distributed topology on a small budget:
# a Zenoh router on loopback, the learner, 2 actors and the MCAP recorder (SAC + SPF, HalfCheetah).
# Extra arguments go to `spf up` (e.g. --steps 20000 --aux raw).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/spf up --env HalfCheetah-v5 --algo sac --aux spf --preset small --actors 2 --steps 6000 "$@"
