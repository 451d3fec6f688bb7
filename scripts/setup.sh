#!/usr/bin/env bash
# Create or reuse .venv at the repo root and install spf into it (editable, with test extras).
#   --video   also the Debian packages MuJoCo's offscreen renderer needs for `spf video`
#             (MUJOCO_GL=egl: Mesa's EGL with its software rasteriser; nothing else is installed otherwise).
set -euo pipefail
cd "$(dirname "$0")/.."
VIDEO=0
for arg in "$@"; do
    case "$arg" in
        --video) VIDEO=1 ;;
        *) echo "setup.sh: unknown option $arg (known: --video)" >&2; exit 2 ;;
    esac
done
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
# torch first and pinned. PyPI's Linux wheel of torch 2.13.0 is the CUDA build (with nvidia-* wheels, GBs);
# for the CPU build on a fresh machine: TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu bash scripts/setup.sh
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q "torch==2.13.0" ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"}
.venv/bin/python -m pip install -q -e ".[dev]"
if [ "$VIDEO" = 1 ]; then
    VIDEO_PACKAGES="libegl1 libegl-mesa0 libgl1-mesa-dri"
    if ! command -v dpkg-query >/dev/null; then
        echo "setup.sh --video: not a Debian system; install EGL + Mesa (or OSMesa and set MUJOCO_GL=osmesa) yourself" >&2
        exit 1
    fi
    missing=""
    for p in $VIDEO_PACKAGES; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "ok installed" || missing="$missing $p"
    done
    if [ -n "$missing" ]; then
        SUDO=""
        [ "$(id -u)" = 0 ] || SUDO="sudo"
        echo "setup.sh --video: installing Debian packages$missing"
        $SUDO apt-get update -qq
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $missing
    fi
fi
