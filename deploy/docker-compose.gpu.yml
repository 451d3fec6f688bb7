# Override: the learner on an NVIDIA GPU, with a CUDA build of torch. Actors and the recorder
# keep the CPU image (they only run small policy forwards).
#
#   docker compose -f docker-compose.yml -f deploy/docker-compose.gpu.yml up -d --build --scale actor=8
#
# Needs the NVIDIA driver and the NVIDIA Container Toolkit on the host. The learner image is
# tagged spf:cuda and built from PyPI's torch==2.13.0 Linux wheel, which is a CUDA build; set
# TORCH_CUDA_INDEX_URL (e.g. https://download.pytorch.org/whl/cu128) to pick a specific CUDA
# version matching the host's driver.
services:
  learner:
    image: spf:cuda
    build:
      args:
        TORCH_INDEX_URL: "${TORCH_CUDA_INDEX_URL:-https://pypi.org/simple}"
    environment:
      SPF_AGENT__DEVICE: "cuda"
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
