#!/usr/bin/env bash
# deploy/compose-smoke.sh: build deploy/Dockerfile and run docker-compose.yml for real, on a
# Docker engine, on a machine that cannot reach Docker Hub or the PyTorch index.
#
#   sudo bash deploy/compose-smoke.sh            # from anywhere; needs root (dockerd, debootstrap)
#
# What it does, in order (each step says in its log line whether it used the real thing or a stand-in):
#  1. installs what is missing with apt-get (docker.io, debootstrap, docker-compose);
#  2. uses the Docker engine DOCKER_HOST points at if one answers; otherwise starts its own
#     dockerd with its own data root (kept in the cache, so image layers are reused next time),
#     exec root, pid file and socket, no iptables rules, no docker0 bridge and no IP forwarding;
#  3. python:3.11-slim: pulled if the registry answers, else a STAND-IN: Debian bookworm
#     (python3 3.11) from `debootstrap --variant=minbase`, with pip usable system-wide as in the
#     real image (plus the CA certificates in the host's /usr/local/share/ca-certificates: this
#     machine's egress goes through a TLS-intercepting proxy, and pip would fail without them);
#  4. torch: the CPU wheel this machine has (`pip download torch==<pin>`, or SPF_SMOKE_TORCH_WHEEL)
#     plus its dependencies, served as a PEP 503 simple index on 127.0.0.1 and passed to the
#     real deploy/Dockerfile as TORCH_INDEX_URL, built on the host network;
#  5. eclipse/zenoh:<version>: pulled if the registry answers, else a STAND-IN built on spf:latest
#     whose entrypoint takes zenohd's `-c FILE` and runs `spf router --config FILE` (the same
#     Zenoh library version, the same deploy/zenoh-router*.json5);
#  6. Compose v2: `docker compose` if present, else the binary of Debian trixie's docker-compose
#     package (apt-get download, as a CLI plugin in the cache); Compose v1: Debian 12's
#     docker-compose, on a copy of docker-compose.yml without its top-level `name:` line (v1
#     rejects it; `-p spf` names the project). Both runs use v2 by default
#     (SPF_SMOKE_COMPOSE_PLAIN / SPF_SMOKE_COMPOSE_AUTH = v2 or v1; the auth run needs v2, see 8.);
#  7. run "plain": `up -d --scale actor=3`, then `--scale actor=4` while the run goes; waits for
#     the learner to reach SPF_AGENT__STEPS and the actors and recorder to exit; checks from the
#     host (deploy/compose_smoke_check.py) that the MCAP in ./runs holds every actor's transitions
#     with seqs 0..n-1, that the learner's checkpoint counts the same, that the actor ids are the
#     container host names; runs `spf inspect` and `spf reproduce` on it;
#  8. run "auth": the same with deploy/docker-compose.auth.yml (deploy/zenoh-router-auth.json5,
#     credentials made for the run by `spf credentials --actors 4`, passwords from its env file), one
#     service and identity per actor: `up -d` of actor-0..2, then actor-3 while the run goes; the actor
#     ids are their logins' (0..3); the services run as a non-root user (SPF_UID/SPF_GID) into a runs
#     folder that user owns. The override's `extends` names the base file, which Compose v1 rejects
#     (its top-level `name:`), so this run needs Compose v2;
#  9. on exit, success or not: `down` for its compose projects, and stops by pid what it started
#     (the index server, dockerd and with it its containerd); prints the timings and the stand-ins.
#
# Settings (environment): SPF_SMOKE_STEPS (default 3000), SPF_SMOKE_ENV (Pendulum-v1),
# SPF_SMOKE_RUNS ("plain auth"), SPF_SMOKE_AUTH_UID (1000), SPF_SMOKE_CACHE
# (default: spf-compose-smoke in the user cache folder, XDG_CACHE_HOME or ~/.cache: docker data root,
# torch index, kept between runs),
# SPF_SMOKE_PYTHON (python with spf installed, for the host checks; default .venv/bin/python),
# SPF_SMOKE_TORCH_WHEEL, SPF_SMOKE_DEBIAN_MIRROR (default: the bookworm mirror of the host's
# apt sources), SPF_SMOKE_INDEX_PORT, SPF_SMOKE_NO_INSTALL=1,
# SPF_SMOKE_TIMEOUT (seconds for one run to reach its budget, default 900).
set -euo pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
CACHE=${SPF_SMOKE_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/spf-compose-smoke}
STEPS=${SPF_SMOKE_STEPS:-3000}
ENV_ID=${SPF_SMOKE_ENV:-Pendulum-v1}
RUNS=${SPF_SMOKE_RUNS:-plain auth}
AUTH_UID=${SPF_SMOKE_AUTH_UID:-1000}
RUN_TIMEOUT=${SPF_SMOKE_TIMEOUT:-900}
# The Debian mirror this host's apt uses for bookworm (deb822 .sources or one-line .list files).
apt_mirror() {
    local uri
    uri=$(awk '/^URIs:/ {u=$2} /^Suites:/ && / bookworm( |$)/ {print u; exit}' /etc/apt/sources.list.d/*.sources 2>/dev/null || true)
    [ -n "$uri" ] || uri=$(awk '$1 == "deb" {i = 2; while ($i ~ /^\[/ || $(i - 1) ~ /^\[/ && $(i - 1) !~ /\]$/) i++;
                                           if ($(i + 1) == "bookworm") {print $i; exit}}' \
                               /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null || true)
    echo "$uri"
}
MIRROR=${SPF_SMOKE_DEBIAN_MIRROR:-$(apt_mirror)}
INDEX_PORT=${SPF_SMOKE_INDEX_PORT:-38741}
PROJECT=spf
TORCH_VERSION=$(sed -n 's/^ARG TORCH_VERSION=//p' "$REPO/deploy/Dockerfile")
ZENOH_IMAGE=$(sed -n 's/^ *image: *\(eclipse\/zenoh:[^ ]*\).*/\1/p' "$REPO/docker-compose.yml")
STANDIN_LABEL=org.spf.stand-in

STANDINS=()      # what was not the real thing, said at the end
TIMINGS=()       # "phase seconds"
COMPOSE_STARTED=0
DOCKERD_PID=""
INDEX_PID=""
TMP=$(mktemp -d -t spf-smoke.XXXXXX)   # in $TMPDIR

say() { printf '[compose-smoke %s] %s\n' "$(date -u +%T)" "$*"; }
die() { say "FAILED: $*" >&2; exit 1; }
phase_start() { PHASE=$1; PHASE_T0=$(date +%s); say "== $PHASE"; }
phase_end() { TIMINGS+=("$PHASE $(( $(date +%s) - PHASE_T0 ))s"); }

cleanup() {
    local rc=$?
    set +e
    if [ "$COMPOSE_STARTED" = 1 ]; then
        say "cleanup: compose down"
        compose down --remove-orphans -t 10 >/dev/null 2>&1
    fi
    if [ -n "$INDEX_PID" ]; then
        say "cleanup: stopping the torch index server (pid $INDEX_PID)"
        kill "$INDEX_PID" 2>/dev/null; wait "$INDEX_PID" 2>/dev/null
    fi
    if [ -n "$DOCKERD_PID" ]; then
        # Bound the layer cache in the data root: images no tag points at any more.
        docker image prune -f >/dev/null 2>&1
        say "cleanup: stopping dockerd (pid $DOCKERD_PID)"
        kill -TERM "$DOCKERD_PID" 2>/dev/null
        for _ in $(seq 60); do kill -0 "$DOCKERD_PID" 2>/dev/null || break; sleep 0.5; done
        if kill -0 "$DOCKERD_PID" 2>/dev/null; then
            say "cleanup: dockerd still runs after 30 s, SIGKILL"
            kill -KILL "$DOCKERD_PID" 2>/dev/null
        fi
        wait "$DOCKERD_PID" 2>/dev/null
        # dockerd leaves its network-namespace mounts under its exec root.
        grep -o " $TMP/[^ ]*" /proc/mounts | sort -r | while read -r m; do umount -l "$m"; done
    fi
    rm -rf "$TMP"
    say "timings: ${TIMINGS[*]:-none}"
    if [ ${#STANDINS[@]} -gt 0 ]; then
        say "STAND-INS used in this run (everything else was the real thing):"
        for s in "${STANDINS[@]}"; do say "  - $s"; done
    fi
    if [ "$rc" = 0 ]; then say "PASSED"; else say "FAILED (exit $rc)"; fi
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

[ -n "$TORCH_VERSION" ] || die "no ARG TORCH_VERSION in deploy/Dockerfile"
[ -n "$MIRROR" ] || die "no Debian bookworm mirror in this host's apt sources: set SPF_SMOKE_DEBIAN_MIRROR"
[ -n "$ZENOH_IMAGE" ] || die "no eclipse/zenoh image in docker-compose.yml"

# ---------------------------------------------------------------------------------------------
phase_start prerequisites
missing=()
command -v docker >/dev/null || missing+=(docker.io)
command -v dockerd >/dev/null || { docker info >/dev/null 2>&1 || missing+=(docker.io); }
command -v debootstrap >/dev/null || missing+=(debootstrap)
command -v docker-compose >/dev/null || missing+=(docker-compose)   # Compose v1, for the v1 run
if [ ${#missing[@]} -gt 0 ]; then
    [ "${SPF_SMOKE_NO_INSTALL:-0}" = 1 ] && die "missing: ${missing[*]} (and SPF_SMOKE_NO_INSTALL=1)"
    [ "$(id -u)" = 0 ] || die "missing: ${missing[*]}; install them or run as root"
    say "installing with apt-get: ${missing[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi
if [ -n "${SPF_SMOKE_PYTHON:-}" ]; then
    PY=$SPF_SMOKE_PYTHON
elif [ -x "$REPO/.venv/bin/python" ]; then
    PY=$REPO/.venv/bin/python
else
    PY=python3
fi
"$PY" -c "import mcap, msgpack, torch" 2>/dev/null \
    || die "$PY cannot import mcap, msgpack and torch: run scripts/setup.sh or set SPF_SMOKE_PYTHON"
# The host's own spf (for inspect and reproduce): the one installed beside that python, else PATH's.
SPF_BIN=$(dirname "$PY")/spf
[ -x "$SPF_BIN" ] || SPF_BIN=$(command -v spf) || die "no spf command beside $PY or on PATH: run scripts/setup.sh"
SPF_CLI=("$SPF_BIN")
export DOCKER_BUILDKIT=0   # the classic builder: `--network host` and build args as the Dockerfile has them
phase_end

# ---------------------------------------------------------------------------------------------
phase_start "docker engine"
if docker info >/dev/null 2>&1; then
    say "using the Docker engine that answers at ${DOCKER_HOST:-the default socket}"
else
    [ "$(id -u)" = 0 ] || die "no Docker engine answers and starting one needs root"
    mkdir -p "$CACHE/docker"
    export DOCKER_HOST="unix://$TMP/docker.sock"
    say "starting dockerd: data root $CACHE/docker, exec root $TMP/exec, socket $TMP/docker.sock"
    dockerd --data-root "$CACHE/docker" --exec-root "$TMP/exec" --pidfile "$TMP/dockerd.pid" \
        --host "$DOCKER_HOST" --iptables=false --ip-forward=false --bridge=none \
        --default-address-pool "base=${SPF_SMOKE_ADDRESS_POOL:-10.213.0.0/16},size=24" \
        >"$TMP/dockerd.log" 2>&1 &
    DOCKERD_PID=$!
    for _ in $(seq 120); do
        docker info >/dev/null 2>&1 && break
        kill -0 "$DOCKERD_PID" 2>/dev/null || { tail -20 "$TMP/dockerd.log"; die "dockerd exited"; }
        sleep 0.5
    done
    docker info >/dev/null 2>&1 || { tail -20 "$TMP/dockerd.log"; die "dockerd did not answer in 60 s"; }
    say "dockerd pid $DOCKERD_PID: $(docker version --format 'server {{.Server.Version}}') storage $(docker info --format '{{.Driver}}')"
fi
phase_end

# An image is "real" when it exists without our stand-in label or the registry gives it now.
standin_of() { docker image inspect --format "{{ index .Config.Labels \"$STANDIN_LABEL\" }}" "$1" 2>/dev/null || true; }
real_image() {
    local image=$1
    if docker image inspect "$image" >/dev/null 2>&1 && [ -z "$(standin_of "$image")" ]; then
        say "$image: present (the real image)"; return 0
    fi
    if timeout 120 docker pull -q "$image" >/dev/null 2>"$TMP/pull.err"; then
        say "$image: pulled (the real image)"; return 0
    fi
    say "$image: cannot be pulled ($(tail -1 "$TMP/pull.err" | cut -c1-160))"
    return 1
}

# ---------------------------------------------------------------------------------------------
phase_start "base image python:3.11-slim"
if ! real_image python:3.11-slim; then
    what="python:3.11-slim: Debian bookworm minbase (debootstrap) with python3 3.11 and system-wide pip"
    extra_cas=$(compgen -G "/usr/local/share/ca-certificates/*.crt" || true)
    [ -z "$extra_cas" ] || what="$what, plus this host's CA certificates ($(cat $extra_cas | sha256sum | cut -c1-12))"
    if [ "$(standin_of python:3.11-slim)" = "$what" ]; then
        say "python:3.11-slim: the stand-in built earlier (from the cache)"
    else
        say "python:3.11-slim: building the stand-in with debootstrap from $MIRROR"
        rootfs=$TMP/rootfs
        debootstrap --variant=minbase --include=python3,python3-pip,ca-certificates bookworm "$rootfs" "$MIRROR" \
            >"$TMP/debootstrap.log" 2>&1 || { tail -20 "$TMP/debootstrap.log"; die "debootstrap failed"; }
        # As in the real image: `python` and `pip` for root, no PEP 668 "externally managed" refusal.
        rm -f "$rootfs"/usr/lib/python3*/EXTERNALLY-MANAGED
        ln -sf python3 "$rootfs/usr/bin/python"
        # This host's extra CA certificates (a TLS-intercepting proxy would break pip otherwise).
        if [ -n "$extra_cas" ]; then
            cp $extra_cas "$rootfs/usr/local/share/ca-certificates/"
            chroot "$rootfs" update-ca-certificates >/dev/null 2>&1
        fi
        chroot "$rootfs" apt-get clean
        rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/*.bin "$rootfs"/tmp/*
        tar -C "$rootfs" -c . | docker import - spf-stand-in/bookworm-rootfs:latest >/dev/null
        rm -rf "$rootfs"
        mkdir -p "$TMP/python"
        printf '%s\n' "FROM spf-stand-in/bookworm-rootfs:latest" "ENV LANG=C.UTF-8" \
            "LABEL $STANDIN_LABEL=\"$what\"" 'CMD ["python3"]' >"$TMP/python/Dockerfile"
        docker build -q -t python:3.11-slim "$TMP/python" >/dev/null
    fi
    docker run --rm --network none python:3.11-slim python -c "import sys; assert sys.version_info[:2] == (3, 11), sys.version"
    STANDINS+=("$(standin_of python:3.11-slim)")
fi
phase_end

# ---------------------------------------------------------------------------------------------
phase_start "torch index"
index=$CACHE/torch-index-$TORCH_VERSION
if [ ! -f "$index/.complete" ]; then
    rm -rf "$index"; mkdir -p "$index/files"
    src=${SPF_SMOKE_TORCH_WHEEL:-torch==$TORCH_VERSION}
    say "collecting $src and its dependencies with pip download (the host's pip configuration)"
    python3 -m pip download -q --only-binary=:all: -d "$index/files" "$src" 2>"$TMP/pip.err" \
        || { cat "$TMP/pip.err"; die "pip download $src failed"; }
    grep -v " is ignored: " "$TMP/pip.err" >&2 || true
    compgen -G "$index/files/torch-$TORCH_VERSION+cpu-*.whl" >/dev/null \
        || die "pip found no CPU build of torch $TORCH_VERSION ($(ls "$index/files" | grep '^torch-')); set SPF_SMOKE_TORCH_WHEEL"
    python3 - "$index" <<'PY'
import pathlib, re, sys, urllib.parse
root = pathlib.Path(sys.argv[1])
projects = {}
for wheel in sorted((root / "files").glob("*.whl")):
    projects.setdefault(re.sub(r"[-_.]+", "-", wheel.name.split("-")[0]).lower(), []).append(wheel.name)
for name, files in projects.items():
    page = root / "simple" / name / "index.html"
    page.parent.mkdir(parents=True, exist_ok=True)
    links = "".join(f'<a href="../../files/{urllib.parse.quote(f)}">{f}</a><br>\n' for f in files)
    page.write_text(f"<!DOCTYPE html><html><body>\n{links}</body></html>\n")
(root / "simple" / "index.html").write_text(
    "<!DOCTYPE html><html><body>\n" + "".join(f'<a href="{n}/">{n}</a><br>\n' for n in projects) + "</body></html>\n")
PY
    touch "$index/.complete"
fi
if ! python3 -c "import socket,sys; s=socket.socket(); s.bind(('127.0.0.1', int(sys.argv[1])))" "$INDEX_PORT" 2>/dev/null; then
    INDEX_PORT=$(python3 -c "import socket; s=socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])")
    say "port busy: serving on $INDEX_PORT instead (the torch layer's build cache misses)"
fi
python3 -m http.server "$INDEX_PORT" --bind 127.0.0.1 --directory "$index" >"$TMP/index.log" 2>&1 &
INDEX_PID=$!
TORCH_INDEX_URL=http://127.0.0.1:$INDEX_PORT/simple
for _ in $(seq 50); do python3 -c "import urllib.request,sys; urllib.request.urlopen(sys.argv[1] + '/torch/')" \
    "$TORCH_INDEX_URL" 2>/dev/null && break; sleep 0.2; done
say "torch index: $TORCH_INDEX_URL (pid $INDEX_PID): $(ls "$index/files" | grep '^torch-')"
STANDINS+=("torch index: $TORCH_INDEX_URL, a loopback simple index serving this machine's torch $TORCH_VERSION CPU wheel and its dependencies, in place of the Dockerfile's default index (PyTorch's CPU index)")
phase_end

# ---------------------------------------------------------------------------------------------
phase_start "build spf:latest (deploy/Dockerfile)"
docker build --network host --build-arg "TORCH_INDEX_URL=$TORCH_INDEX_URL" \
    -f "$REPO/deploy/Dockerfile" -t spf:latest "$REPO" >"$TMP/build.log" 2>&1 \
    || { tail -40 "$TMP/build.log"; die "docker build of deploy/Dockerfile failed"; }
grep -E "^torch |Successfully built" "$TMP/build.log" | sed 's/^/  /'
say "spf:latest: $(docker image inspect --format '{{.Size}}' spf:latest | awk '{printf "%.0f MB", $1/1e6}')"
phase_end

# ---------------------------------------------------------------------------------------------
phase_start "router image $ZENOH_IMAGE"
if ! real_image "$ZENOH_IMAGE"; then
    what="$ZENOH_IMAGE: spf:latest with an entrypoint that takes zenohd's -c FILE and runs the project's Python router (spf router --config FILE, eclipse-zenoh ${ZENOH_IMAGE#*:})"
    mkdir -p "$TMP/zenoh"
    cat >"$TMP/zenoh/zenohd" <<'SH'
#!/bin/sh
# Stand-in for zenohd in eclipse/zenoh: the same Zenoh version through spf's Python router.
set -e
config=""
listen=""
while [ $# -gt 0 ]; do
    case "$1" in
        -c|--config) config=$2; shift 2 ;;
        --config=*) config=${1#*=}; shift ;;
        -l|--listen) listen="$listen --listen $2"; shift 2 ;;
        *) echo "zenohd stand-in: unsupported argument $1" >&2; exit 2 ;;
    esac
done
exec spf router ${config:+--config "$config"} $listen
SH
    chmod +x "$TMP/zenoh/zenohd"
    printf '%s\n' "FROM spf:latest" "COPY zenohd /usr/local/bin/zenohd" "LABEL $STANDIN_LABEL=\"$what\"" \
        'ENTRYPOINT ["zenohd"]' 'CMD []' >"$TMP/zenoh/Dockerfile"
    docker build -q -t "$ZENOH_IMAGE" "$TMP/zenoh" >/dev/null
    STANDINS+=("$what")
fi
phase_end

# ---------------------------------------------------------------------------------------------
# ---------------------------------------------------------------------------------------------
phase_start "compose"
# Compose v2: `docker compose` if the client has it, else the Go binary of Debian trixie's
# docker-compose package (2.x, needs only libc), fetched with apt-get download into the cache and
# used as a CLI plugin (nothing is installed on the system). Compose v1: Debian 12's docker-compose.
HAVE_V2=0
if docker compose version >/dev/null 2>&1; then
    HAVE_V2=1
else
    plugin=$CACHE/compose-v2/cli-plugins/docker-compose
    if [ ! -x "$plugin" ]; then
        say "fetching Compose v2 from Debian trixie's docker-compose package ($MIRROR)"
        apt_dir=$TMP/apt-trixie
        mkdir -p "$apt_dir/lists/partial" "$apt_dir/cache/archives/partial" "$apt_dir/deb"
        echo "deb [signed-by=/usr/share/keyrings/debian-archive-keyring.gpg] $MIRROR trixie main" >"$apt_dir/sources.list"
        apt_opts=(-o "Dir::Etc::SourceList=$apt_dir/sources.list" -o Dir::Etc::SourceParts=/dev/null
                  -o "Dir::State::Lists=$apt_dir/lists" -o "Dir::Cache=$apt_dir/cache" -o APT::Sandbox::User=root)
        if apt-get -qq "${apt_opts[@]}" update >"$apt_dir/log" 2>&1 \
            && (cd "$apt_dir/deb" && apt-get -qq "${apt_opts[@]}" download docker-compose/trixie >>"$apt_dir/log" 2>&1) \
            && dpkg-deb -x "$apt_dir"/deb/docker-compose_*.deb "$apt_dir/x" \
            && "$apt_dir/x/usr/libexec/docker/cli-plugins/docker-compose" version >/dev/null 2>&1; then
            mkdir -p "$(dirname "$plugin")"
            cp "$apt_dir/x/usr/libexec/docker/cli-plugins/docker-compose" "$plugin"
        else
            tail -5 "$apt_dir/log"; say "no Compose v2: every run uses Compose v1"
        fi
    fi
    if [ -x "$plugin" ]; then
        mkdir -p "$TMP/docker-config"
        cp -r "$(dirname "$plugin")" "$TMP/docker-config/"
        export DOCKER_CONFIG=$TMP/docker-config
        docker compose version >/dev/null 2>&1 && HAVE_V2=1
    fi
fi
[ "$HAVE_V2" = 1 ] && say "Compose v2: $(docker compose version)"
say "Compose v1: $(docker-compose version --short 2>/dev/null || echo none)"
grep -v '^name:' "$REPO/docker-compose.yml" >"$TMP/docker-compose.v1.yml"
# $1 = v2 or v1: which Compose the next run uses.
use_compose() {
    if [ "$1" = v2 ] && [ "$HAVE_V2" = 1 ]; then
        COMPOSE=(docker compose); COMPOSE_FILE_USED=$REPO/docker-compose.yml; COMPOSE_NAME="Compose v2 ($(docker compose version --short)) on docker-compose.yml as it is"
    else
        command -v docker-compose >/dev/null || die "neither Compose v2 nor v1 (docker-compose) is available"
        COMPOSE=(docker-compose); COMPOSE_FILE_USED=$TMP/docker-compose.v1.yml
        COMPOSE_NAME="Compose v1 ($(docker-compose version --short), Debian 12's docker-compose) with -p $PROJECT on a copy of docker-compose.yml without its top-level 'name:' line"
        STANDINS+=("the $run run: $COMPOSE_NAME, in place of Compose v2")
    fi
    say "this run: $COMPOSE_NAME"
}
phase_end

EXTRA_FILES=()
compose() {
    local files=(-f "$COMPOSE_FILE_USED")
    for f in ${EXTRA_FILES[@]+"${EXTRA_FILES[@]}"}; do files+=(-f "$f"); done
    "${COMPOSE[@]}" -p "$PROJECT" --project-directory "$REPO" "${files[@]}" "$@"
}
cids() { compose ps -a -q "$1" 2>/dev/null; }
learner_log() { docker logs "$(cids learner)" 2>&1; }

free_port() { python3 -c "import socket; s=socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])"; }

# One run: $1 = name; EXTRA_FILES and the exported variables set by the caller, and
#   FIRST_UP / MORE_UP: the `compose up -d` arguments that start the run with 3 actors, then add a 4th while it goes;
#   ACTOR_SERVICES: the compose services whose containers are actors;
#   ACTOR_IDS: "hostname" (a scaled replica's id is its container's host name) or "login" (service actor-<id>).
compose_run() {
    local name=$1 t0 cid svc
    export SPF_RUN_ID="smoke-$name-$(date -u +%Y%m%d-%H%M%S)"
    export SPF_AGENT__ENV=$ENV_ID SPF_AGENT__STEPS=$STEPS SPF_AGENT__PRESET=small SPF_AGENT__SEED=0
    export SPF_ROUTER_PORT; SPF_ROUTER_PORT=$(free_port)   # host port of the router (7447 may be taken here)
    local runs=${SPF_RUNS_DIR:-$REPO/runs}
    compose config -q || die "compose config rejects the file"
    t0=$(date +%s)
    COMPOSE_STARTED=1
    compose up -d --no-build "${FIRST_UP[@]}"
    say "[$name] up with 3 actors (${FIRST_UP[*]}); waiting for the learner to see them"
    for _ in $(seq 240); do
        [ "$(learner_log | grep -c 'learner: actor .* up')" -ge 3 ] && break; sleep 0.5
    done
    [ "$(learner_log | grep -c 'learner: actor .* up')" -ge 3 ] || { compose logs --tail 30; die "[$name] the learner did not see 3 actors"; }
    say "[$name] 3 actors up after $(( $(date +%s) - t0 )) s; adding a 4th while the run goes (${MORE_UP[*]})"
    local learner_before; learner_before=$(cids learner)
    compose up -d --no-build "${MORE_UP[@]}"   # as docs/deploy.md has it: nothing is recreated
    [ "$(cids learner)" = "$learner_before" ] || die "[$name] adding an actor recreated the learner"
    for _ in $(seq 240); do
        [ "$(learner_log | grep -c 'learner: actor .* up')" -ge 4 ] && break; sleep 0.5
    done
    say "[$name] learner saw $(learner_log | grep -c 'learner: actor .* up') actors; waiting for the budget ($STEPS steps)"
    timeout "$RUN_TIMEOUT" docker wait "$(cids learner)" >/dev/null || { compose logs --tail 30; die "[$name] learner did not finish in $RUN_TIMEOUT s"; }
    for cid in $(cids recorder) $(for svc in $ACTOR_SERVICES; do cids "$svc"; done); do
        timeout 120 docker wait "$cid" >/dev/null || { compose logs --tail 30; die "[$name] $cid did not exit after the learner's stop"; }
    done
    local elapsed=$(( $(date +%s) - t0 ))
    mkdir -p "$TMP/$name" "$runs/logs"
    compose logs --no-color >"$TMP/$name/compose.log" 2>&1
    cp "$TMP/$name/compose.log" "$runs/logs/$SPF_RUN_ID.compose.log"
    local bad=0 ids=()
    for svc in learner recorder $ACTOR_SERVICES; do
        for cid in $(cids "$svc"); do
            local state
            state=$(docker inspect --format '{{.Name}} host={{.Config.Hostname}} exit={{.State.ExitCode}} restarts={{.RestartCount}}' "$cid")
            say "[$name]   $svc ${state#/}"
            case "$state" in *" exit=0 "*) ;; *) bad=1 ;; esac
            case "$svc:$ACTOR_IDS" in
                learner:*|recorder:*) ;;
                *:hostname) ids+=("$(docker inspect --format '{{.Config.Hostname}}' "$cid")") ;;
                *:login) ids+=("${svc#actor-}") ;;
            esac
        done
    done
    [ "$bad" = 0 ] || { tail -60 "$TMP/$name/compose.log"; die "[$name] a service did not exit 0"; }
    grep -h "step budget reached" "$TMP/$name/compose.log" | sed -e 's/\x1b\[[0-9;]*[A-Za-z]//g' -e 's/^/  /'
    compose down --remove-orphans -t 10 >/dev/null 2>&1; COMPOSE_STARTED=0
    say "[$name] run over in $elapsed s; checking from the host"
    TIMINGS+=("$name-run ${elapsed}s")
    local mcap
    mcap=$(ls "$runs"/logs/"$SPF_RUN_ID"-*.mcap 2>/dev/null | head -1)
    [ -n "$mcap" ] || die "[$name] no MCAP for $SPF_RUN_ID under $runs/logs"
    local ckpt=$runs/checkpoints/$SPF_RUN_ID/latest.pt
    "$PY" "$REPO/deploy/compose_smoke_check.py" --mcap "$mcap" --checkpoint "$ckpt" --run-id "$SPF_RUN_ID" \
        --steps "$STEPS" --actors "${ids[@]}" || die "[$name] host checks failed"
    "${SPF_CLI[@]}" inspect "$mcap" >"$TMP/$name/inspect.txt" || die "[$name] spf inspect failed"
    grep -E "transitions/|messages|steps" "$TMP/$name/inspect.txt" | head -12 | sed 's/^/  inspect: /'
    local t1; t1=$(date +%s)
    "${SPF_CLI[@]}" reproduce "$mcap" --checkpoint "$ckpt" >"$TMP/$name/reproduce.txt" 2>&1 \
        || { tail -20 "$TMP/$name/reproduce.txt"; die "[$name] spf reproduce failed"; }
    tail -3 "$TMP/$name/reproduce.txt" | sed 's/^/  reproduce: /'
    TIMINGS+=("$name-reproduce $(( $(date +%s) - t1 ))s")
    say "[$name] OK with $COMPOSE_NAME: $mcap"
}

for run in $RUNS; do
    case "$run" in
        plain)
            phase_start "compose run: plain router config"
            EXTRA_FILES=()
            unset SPF_UID SPF_GID SPF_RUNS_DIR
            FIRST_UP=(--scale actor=3); MORE_UP=(--scale actor=4); ACTOR_SERVICES=actor; ACTOR_IDS=hostname
            use_compose "${SPF_SMOKE_COMPOSE_PLAIN:-v2}"
            compose_run plain
            phase_end ;;
        auth)
            phase_start "compose run: auth router config, one identity per actor, services as uid $AUTH_UID"
            # Credentials for this run only (never deploy/credentials.txt, which may be yours), made by the
            # command docs/deploy.md gives; the override under test is the committed deploy/docker-compose.auth.yml.
            "${SPF_CLI[@]}" credentials --actors 4 --out "$TMP/auth" >/dev/null || die "spf credentials failed"
            cmp -s "$TMP/auth/docker-compose.auth.yml" "$REPO/deploy/docker-compose.auth.yml" \
                || die "deploy/docker-compose.auth.yml is not what spf credentials --actors 4 writes"
            set -a; . "$TMP/auth/credentials.env"; set +a   # SPF_<USER>_PASSWORD, as --env-file would give them
            chmod 644 "$TMP/auth/credentials.txt"   # read by the router container's user
            export SPF_CREDENTIALS_FILE=$TMP/auth/credentials.txt
            export SPF_UID=$AUTH_UID SPF_GID=$AUTH_UID
            export SPF_RUNS_DIR=$REPO/runs/compose-smoke-uid$AUTH_UID
            mkdir -p "$SPF_RUNS_DIR" && chown "$AUTH_UID:$AUTH_UID" "$SPF_RUNS_DIR"
            EXTRA_FILES=("$REPO/deploy/docker-compose.auth.yml")
            FIRST_UP=(router recorder learner actor-0 actor-1 actor-2); MORE_UP=(actor-3)
            ACTOR_SERVICES="actor-0 actor-1 actor-2 actor-3"; ACTOR_IDS=login
            # extends.file in the override is project-relative; Compose v1 would read the base file with its
            # top-level name: (which it rejects), so this run needs Compose v2.
            use_compose "${SPF_SMOKE_COMPOSE_AUTH:-v2}"
            compose_run auth
            phase_end ;;
        *) die "unknown run $run (SPF_SMOKE_RUNS: plain, auth)" ;;
    esac
done
