# One spf run on one Docker host: a Zenoh router, the learner, N actors and the recorder.
#
#   docker compose up -d --build --scale actor=4      # start (builds spf:latest, CPU torch)
#   docker compose logs -f learner                    # progress
#   docker compose wait learner recorder              # returns when the run is over
#   docker compose down
#
# GPU learner: add `-f deploy/docker-compose.gpu.yml`. Actors on other machines: docs/deploy.md.
# Every spf service is configured by SPF_* environment variables (see services/settings.py);
# the ${VAR:-default} values below can be set in the shell or in a .env file beside this one.
# The commands are the CLI's own subcommands, so tests/test_compose_topology.py runs this very
# topology as local processes.
name: spf

# Shared by learner, actors and recorder: the run, the bus, and the recipe. Learner and actors
# must build their networks from the same recipe.
x-spf-env: &spf-env
  SPF_RUN_ID: "${SPF_RUN_ID:-cheetah-sac-spf}"
  SPF_BUS__MODE: "client"
  SPF_BUS__CONNECT: '["tcp/router:7447"]'
  SPF_AGENT__ENV: "${SPF_AGENT__ENV:-HalfCheetah-v5}"
  SPF_AGENT__ALGO: "${SPF_AGENT__ALGO:-sac}"
  SPF_AGENT__AUX: "${SPF_AGENT__AUX:-spf}"
  SPF_AGENT__PRESET: "${SPF_AGENT__PRESET:-small}"
  SPF_AGENT__STEPS: "${SPF_AGENT__STEPS:-20000}"
  SPF_AGENT__SEED: "${SPF_AGENT__SEED:-0}"
  SPF_AGENT__ABLATIONS: "${SPF_AGENT__ABLATIONS:-[]}"
  # A JSON object, passed through from the shell when set (no default: compose's ${VAR:-{}}
  # would append a stray "}" to a value that is set).
  SPF_AGENT__OVERRIDES:

x-spf-service: &spf-service
  image: spf:latest
  build:
    context: .
    dockerfile: deploy/Dockerfile
    args:
      TORCH_INDEX_URL: "${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}"
  init: true
  # The user the services run as; SPF_UID=$(id -u) SPF_GID=$(id -g) makes ./runs yours
  # (create ./runs yourself first: a folder Docker creates for a mount belongs to root).
  user: "${SPF_UID:-0}:${SPF_GID:-0}"
  depends_on:
    - router

services:
  router:
    # Same Zenoh version as the eclipse-zenoh Python wheel pinned in pyproject.toml.
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/zenoh-router.json5"]
    volumes:
      - ./deploy/zenoh-router.json5:/etc/zenoh/zenoh-router.json5:ro
    ports:
      # The one port remote actors need (open it in the firewall of this host).
      - "${SPF_ROUTER_PORT:-7447}:7447"
    environment:
      RUST_LOG: "${RUST_LOG:-info}"
    init: true
    restart: unless-stopped

  learner:
    <<: *spf-service
    command: ["learner"]
    # After the recorder has opened its file (and so subscribed): a learner that starts first
    # publishes trace ops nobody records, and `spf reproduce` refuses the recording.
    depends_on:
      router:
        condition: service_started
      recorder:
        condition: service_healthy
    volumes:
      - "${SPF_RUNS_DIR:-./runs}:/runs"
    environment:
      <<: *spf-env
      SPF_AGENT__DEVICE: "${SPF_AGENT__DEVICE:-auto}"
      SPF_LEARNER__CHECKPOINT_DIR: "/runs/checkpoints"
      SPF_LEARNER__RESUME: "${SPF_LEARNER__RESUME:-false}"

  actor:
    # Scaled with --scale actor=N: no container_name, no published ports. Each replica's actor
    # id defaults to its container's host name, so replicas never collide.
    <<: *spf-service
    command: ["actor"]
    environment:
      <<: *spf-env
      # Envs each replica steps together (one batched policy forward per step); each env streams as <id>-<k>.
      SPF_ACTOR__ENVS: "${SPF_ACTOR__ENVS:-1}"
    restart: on-failure

  recorder:
    <<: *spf-service
    command: ["recorder"]
    # Healthy once its MCAP file exists: the recorder subscribes right after creating it.
    healthcheck:
      test: ["CMD-SHELL", "ls \"$${SPF_RECORDER__LOG_DIR}/$${SPF_RUN_ID}\"-*.mcap >/dev/null 2>&1"]
      interval: 1s
      timeout: 5s
      retries: 120
    volumes:
      - "${SPF_RUNS_DIR:-./runs}:/runs"
    environment:
      <<: *spf-env
      SPF_RECORDER__LOG_DIR: "/runs/logs"
