#!/usr/bin/env bash
# The paper's Hopper-0.2M comparison (docs/results.md): SAC with raw states, OFENet, SPF (cosine) and
# SPF with the mse distance, 3 seeds each, 200k env steps, the cpu preset, 2 runs at a time.
#
#   bash scripts/hopper_sweep.sh            start it, or resume it (finished runs are skipped, the others
#                                           continue from their checkpoints), in the background
#   bash scripts/hopper_sweep.sh status     where each run stands
#
# It runs from a pinned copy of the code: a clone of PIN in the user's data folder with a .venv of its
# own, so work on main goes on beside it; the sweep refuses to resume with other code. A clone rather
# than a `git worktree`: a worktree's .git points into this checkout's .git, and a re-cloned checkout
# would leave it pointing nowhere (git, and so the sweep's code check, would then fail).
# Every child runs at nice 19. Its output goes to <sweep folder>/sweep.log.
set -euo pipefail
PIN="${SPF_HOPPER_PIN:-e0a9c0bd070e6e6bf797b01f3d47c118833c7318}"  # the code every run of the sweep runs (docs/results.md)
DATA="${XDG_DATA_HOME:-$HOME/.local/share}/spf"
CODE="$DATA/code/hopper-0.2m-${PIN:0:12}"
NAME=hopper-0.2m
REPO="$(cd "$(dirname "$0")/.." && pwd)"
if [ ! -d "$CODE" ]; then
    mkdir -p "$CODE"
    git -C "$CODE" init -q
    git -C "$CODE" fetch -q "$REPO" "$PIN"
    git -C "$CODE" checkout -q --detach "$PIN"
fi
if [ ! -x "$CODE/.venv/bin/spf" ]; then
    (cd "$CODE" && bash scripts/setup.sh)
fi
cd "$CODE"
if [ "${1:-}" = status ]; then
    exec .venv/bin/spf sweep status "$NAME"
fi
mkdir -p "$DATA/sweeps/$NAME"
nohup nice -n 19 .venv/bin/spf sweep --name "$NAME" --env Hopper-v5 --algo sac --aux raw,ofe,spf,spf+mse \
    --seeds 0-2 --steps 200000 --preset cpu --actors 2 --parallel 2 --nice 19 --set train.eval_episodes=10 \
    >> "$DATA/sweeps/$NAME/sweep.log" 2>&1 &
echo "spf sweep $NAME running in the background (pid $!) from $CODE; log $DATA/sweeps/$NAME/sweep.log"
