#!/usr/bin/env bash
# The paper's Hopper-0.2M comparison (docs/results.md): SAC with raw states, OFENet, SPF (cosine) and
# SPF with the mse distance, 3 seeds each, 200k env steps, the cpu preset, 2 runs at a time.
#
#   bash scripts/hopper_sweep.sh            start it, or resume it (finished runs are skipped, the others
#                                           continue from their checkpoints), in the background
#   bash scripts/hopper_sweep.sh status     where each run stands
#   bash scripts/hopper_sweep.sh collect    the finished runs' curves and rows into docs/results/hopper/
#                                           (this checkout's spf reports; commit what it wrote)
#   bash scripts/hopper_sweep.sh pause      stop both sweeps cleanly (every learner checkpoints), e.g. for
#                                           the test suite to run alone; the plain command resumes them
#
# Five of the twelve runs finished in a first sweep folder that was later lost with the machine it was on
# (their curves, all that the report needs of them, are in docs/results/hopper/curves/). The seven others
# run here as two sweeps side by side, one run at a time each (2 runs at a time in all), each on its own
# router: hopper-0.2m-seed1 (OFE, SPF, SPF+mse of seed 1) and hopper-0.2m-seed2 (all four of seed 2).
#
# It runs from a pinned copy of the code: a clone of PIN in the user's data folder with a .venv of its
# own, so work on main goes on beside it; the sweep refuses to resume with other code. A clone rather
# than a `git worktree`: a worktree's .git points into this checkout's .git, and a re-cloned checkout
# would leave it pointing nowhere (git, and so the sweep's code check, would then fail).
# Every child runs at nice 19. Each sweep's output goes to <its folder>/sweep.log.
set -euo pipefail
PIN="${SPF_HOPPER_PIN:-e0a9c0bd070e6e6bf797b01f3d47c118833c7318}"  # the code every run of the sweep runs (docs/results.md)
DATA="${XDG_DATA_HOME:-$HOME/.local/share}/spf"
CODE="$DATA/code/hopper-0.2m-${PIN:0:12}"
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
NAMES=(hopper-0.2m-seed1 hopper-0.2m-seed2)
if [ "${1:-}" = collect ]; then
    OUT="$(mktemp -d)"
    trap 'rm -rf "$OUT"' EXIT
    "$REPO/.venv/bin/spf" sweep report "$REPO/docs/results/hopper" "${NAMES[@]/#/$DATA/sweeps/}" -o "$OUT" >/dev/null
    "$REPO/.venv/bin/python" - "$OUT" "$REPO/docs/results/hopper" <<'EOF'
import csv, shutil, sys
from pathlib import Path

report, results = map(Path, sys.argv[1:])
with open(report / "runs.csv", newline="") as f:
    reader = csv.DictReader(f)
    columns, finished = reader.fieldnames, sorted((r for r in reader if r["finished"] == "yes"), key=lambda r: r["run"])
with open(results / "runs.csv", "w", newline="") as f:
    writer = csv.DictWriter(f, columns)
    writer.writeheader()
    writer.writerows(finished)
for row in finished:
    shutil.copy(report / "curves" / f"{row['run']}.csv", results / "curves")
print(f"{len(finished)} finished runs in {results}/runs.csv and {results}/curves/:",
      ", ".join(f"{r['run']} {float(r['final_return']):.0f}" for r in finished))
EOF
    exit 0
fi
cd "$CODE"
declare -A AUXES=([hopper-0.2m-seed1]=ofe,spf,spf+mse [hopper-0.2m-seed2]=raw,ofe,spf,spf+mse)
if [ "${1:-}" = pause ]; then
    pkill -INT -f "bin/spf sweep --name hopper-0.2m-seed" || true
    for _ in $(seq 120); do
        pgrep -f "$CODE/.venv/bin/python" >/dev/null || { echo "paused: resume with bash $0"; exit 0; }
        sleep 1
    done
    echo "still running after 120 s: $(pgrep -f "$CODE/.venv/bin/python" | tr '\n' ' ')" >&2
    exit 1
fi
# The pinned code's credits can deadlock a run whose actors starve long enough for their liveliness tokens
# to lapse (fixed on main in 8d8f4a7). Without autogroup, nice-19 processes starve under any other load.
if [ "$(cat /proc/sys/kernel/sched_autogroup_enabled 2>/dev/null || echo 1)" = 0 ]; then
    echo "warning: kernel.sched_autogroup_enabled is 0: under other load the nice-19 runs starve and the pinned" \
         "code's runs can stall for good; sysctl kernel.sched_autogroup_enabled=1 (or pause the sweep)" >&2
fi
if [ "${1:-}" = status ]; then
    for name in "${NAMES[@]}"; do
        .venv/bin/spf sweep status "$name"
    done
    exit 0
fi
for name in "${NAMES[@]}"; do
    if pgrep -f "spf sweep --name $name " >/dev/null; then
        echo "spf sweep $name is already running"
        continue
    fi
    mkdir -p "$DATA/sweeps/$name"
    nohup nice -n 19 .venv/bin/spf sweep --name "$name" --env Hopper-v5 --algo sac --aux "${AUXES[$name]}" \
        --seeds "${name##*seed}" --steps 200000 --preset cpu --actors 2 --parallel 1 --nice 19 \
        --set train.eval_episodes=10 >> "$DATA/sweeps/$name/sweep.log" 2>&1 &
    echo "spf sweep $name running in the background (pid $!) from $CODE; log $DATA/sweeps/$name/sweep.log"
done
