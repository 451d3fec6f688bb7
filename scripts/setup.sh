#!/usr/bin/env bash
# Create or reuse .venv at the repo root and install spf into it (editable, with test extras).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
# torch first and pinned: on CPU machines this must resolve to the CPU build, never CUDA.
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".[dev]"
