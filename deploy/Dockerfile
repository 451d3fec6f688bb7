# One image for every spf service: `docker run spf:latest learner|actor|recorder|router|up|local ...`.
#
#   docker build -f deploy/Dockerfile -t spf:latest .                      # CPU torch (default)
#   docker build -f deploy/Dockerfile -t spf:cuda \
#       --build-arg TORCH_INDEX_URL=https://pypi.org/simple .              # CUDA torch (GPU learner)
#
# TORCH_INDEX_URL is the package index torch==2.13.0 (pinned in pyproject.toml) is installed
# from, before anything else, so that `pip install .` finds it already satisfied:
#   - https://download.pytorch.org/whl/cpu (default): the CPU wheel, about 200 MB; what actors,
#     the recorder and a CPU learner need.
#   - https://pypi.org/simple: PyPI's Linux x86_64 wheel, built with CUDA (several GB with its
#     nvidia-* dependencies); or a specific CUDA build from https://download.pytorch.org/whl/cuXYZ.
# deploy/docker-compose.gpu.yml builds the learner this way. The host needs an NVIDIA driver
# and the NVIDIA Container Toolkit; the image needs no CUDA toolkit of its own.
FROM python:3.11-slim

ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_VERSION=2.13.0

# MuJoCo steps headless without any GL library; MUJOCO_GL=disable skips loading a GL backend
# at all (rendering videos would need MUJOCO_GL=egl plus libegl1 from apt).
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MUJOCO_GL=disable

WORKDIR /opt/spf

# 1. torch from the chosen index: the largest layer, rebuilt only when the build arg changes.
RUN pip install --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"

# 2. The other dependencies, from pyproject.toml alone (empty packages stand in for the code),
#    so that editing the code does not reinstall them.
COPY pyproject.toml README.md ./
RUN mkdir -p spf_core services \
    && touch spf_core/__init__.py services/__init__.py \
    && pip install . \
    && pip uninstall -y spf \
    && rm -rf spf_core services build ./*.egg-info

# 3. The code itself.
COPY spf_core ./spf_core
COPY services ./services
RUN pip install --no-deps . \
    && rm -rf build ./*.egg-info \
    && python -c "import torch, mujoco, zenoh, spf_core, services.cli; print('torch', torch.__version__, 'cuda', torch.version.cuda)"

# Checkpoints and MCAP logs go under /runs: mount a host folder there (docker-compose mounts
# ./runs). Environment variables and flags override these defaults as usual.
ENV SPF_LEARNER__CHECKPOINT_DIR=/runs/checkpoints \
    SPF_RECORDER__LOG_DIR=/runs/logs
# World-writable (sticky) so that a service run as any user (compose: SPF_UID/SPF_GID) can use
# it as its working directory when nothing is mounted there.
RUN mkdir -p /runs && chmod 1777 /runs
WORKDIR /runs

# Clients only connect out; a router listens on tcp/7447.
EXPOSE 7447/tcp

ENTRYPOINT ["spf"]
CMD ["--help"]
