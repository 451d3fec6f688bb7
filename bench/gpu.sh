#!/usr/bin/env bash
# The learner-update table on a CUDA GPU: bench/updates.py --device cuda for fp32/bf16 x eager/compiled
# (raw, ofe, spf at the paper preset), plus the card and the torch build it ran on.
# Needs a CUDA build of torch in $PYTHON's environment (e.g. the deploy/ GPU image); the project itself
# never needs a GPU.  Usage: PYTHON=python bash bench/gpu.sh [--seconds 4]
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python}
"$PYTHON" - <<'PY'
import torch
assert torch.cuda.is_available(), "no CUDA device (or a CPU-only torch build)"
p = torch.cuda.get_device_properties(0)
print(f"card: {p.name}, {p.total_memory / 2**30:.0f} GiB, torch {torch.__version__}, CUDA {torch.version.cuda}, "
      f"bf16 {'yes' if torch.cuda.is_bf16_supported() else 'no'}")
PY
# One CPU thread drives the GPU; the TF32 matmul of fp32 stays off (fp32 means fp32).
exec "$PYTHON" bench/updates.py --device cuda --threads 1 "$@"
