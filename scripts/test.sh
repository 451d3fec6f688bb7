#!/usr/bin/env bash
# Set up .venv (create or reuse) and run the whole test suite. Under CI the video packages are installed
# too, so the video tests run instead of skipping.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -n "${CI:-}" ]; then
    bash scripts/setup.sh --video
else
    bash scripts/setup.sh
fi
exec .venv/bin/python -m pytest -q -n 2 --dist loadgroup --durations=25 "$@"  # two workers: docs/testing.md
