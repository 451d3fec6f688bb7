"""docker-compose.yml, run as local processes: the compose topology without a Docker engine.

No Docker engine runs here, so the compose file is parsed and its services are started as
subprocesses with exactly their `command` and `environment`, with what a container would differ
in substituted and nothing else:

- the `router` service runs the official eclipse/zenoh image (zenohd) with
  deploy/zenoh-router.json5; here the Python router `spf router` loads the same file, listening
  on a free loopback port instead of 0.0.0.0:7447;
- the host name `router` in SPF_BUS__CONNECT becomes 127.0.0.1:<that port>;
- the `./runs:/runs` volume becomes tmp_path/runs (every /runs path in the environment follows);
- each actor replica gets SPF_ACTOR__ID (in compose, the container's host name differs per
  replica; here all processes share one host name);
- the run shrinks to a test-sized one: its step budget, preset and task (SPF_AGENT__STEPS, SPF_AGENT__PRESET,
  SPF_AGENT__ENV: Pendulum, 200-step episodes, for the default HalfCheetah's 1,000) and, in SPF_AGENT__OVERRIDES,
  20 pre-training updates and one evaluation episode (the learner's work, not the topology, was most of a run);
- the image's own environment (MUJOCO_GL=disable, unbuffered Python) is set, plus
  OMP_NUM_THREADS=1 so five processes share two cores.

The file is parsed with PyYAML (a dev dependency), as docker compose would read it.
"""
from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path

import pytest
import yaml
import zenoh

from services import compose_auth
from tests.topology import free_port

REPO = Path(__file__).resolve().parents[1]
SPF = str(Path(sys.executable).with_name("spf"))
COMPOSE_FILE = REPO / "docker-compose.yml"
GPU_OVERRIDE = REPO / "deploy" / "docker-compose.gpu.yml"
ROUTER_CONFIG = REPO / "deploy" / "zenoh-router.json5"
AUTH_ROUTER_CONFIG = REPO / "deploy" / "zenoh-router-auth.json5"
AUTH_OVERRIDE = REPO / "deploy" / "docker-compose.auth.yml"
TLS_ROUTER_CONFIG = REPO / "deploy" / "zenoh-router-tls.json5"
TLS_OVERRIDE = REPO / "deploy" / "docker-compose.tls.yml"
CREDENTIALS_EXAMPLE = REPO / "deploy" / "credentials.txt.example"
SPF_SERVICES = ("learner", "actor", "recorder")
TEST_STEPS = 1500
IMAGE_ENV = {"MUJOCO_GL": "disable", "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}


# ---------------------------------------------------------------------------------------------
# Reading the compose file
# ---------------------------------------------------------------------------------------------


def load_yaml(path: Path):
    return yaml.safe_load(path.read_text())


_INTERPOLATION = re.compile(r"\$\$|\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])([^}]*))?\}|\$([A-Za-z_][A-Za-z0-9_]*)")


def interpolate(value, variables: dict[str, str]):
    """Compose's ${VAR}, ${VAR:-default}, ${VAR-default}, ${VAR:?error}, $VAR and $$, applied to every string."""
    if isinstance(value, dict):
        return {k: interpolate(v, variables) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, variables) for v in value]
    if not isinstance(value, str):
        return value

    def substitute(match: re.Match) -> str:
        if match.group(0) == "$$":
            return "$"
        name = match.group(1) or match.group(4)
        if match.group(2) == ":-":
            return variables.get(name) or match.group(3)
        if match.group(2) == "-":
            return variables.get(name, match.group(3))
        if match.group(2) in (":?", "?") and not variables.get(name):
            raise KeyError(f"compose would refuse to start: {match.group(3)}")
        return variables.get(name, "")

    return _INTERPOLATION.sub(substitute, value)


def load_compose(path: Path = COMPOSE_FILE) -> dict:
    """The compose file with its own defaults interpolated (the host environment is ignored)."""
    return interpolate(load_yaml(path), {})


def environment(service: dict) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    # A variable without a value is passed through from the shell, and left unset when the shell has none.
    return {k: str(v).lower() if isinstance(v, bool) else str(v) for k, v in env.items() if v is not None}


def volumes(service: dict) -> dict[str, str]:
    """container path -> host path, for the short `host:container[:mode]` syntax."""
    mounts = {}
    for volume in service.get("volumes") or []:
        host, container = volume.split(":")[:2]
        mounts[container] = host
    return mounts


@pytest.fixture(scope="module")
def compose() -> dict:
    return load_compose()


# ---------------------------------------------------------------------------------------------
# The compose file and the router configs, statically
# ---------------------------------------------------------------------------------------------


def test_compose_services_are_the_cli_subcommands(compose):
    services = compose["services"]
    assert set(services) == {"router", "learner", "actor", "recorder"}
    for name in SPF_SERVICES:
        assert services[name]["command"] == [name], f"{name} should run `spf {name}`"
        assert services[name]["image"] == "spf:latest"
        assert services[name]["build"]["dockerfile"] == "deploy/Dockerfile"
        assert "router" in services[name]["depends_on"]


def test_compose_router_is_the_official_image_of_the_wheels_zenoh_version(compose):
    router = compose["services"]["router"]
    assert router["image"] == f"eclipse/zenoh:{version('eclipse-zenoh')}"
    config_in_container = router["command"][router["command"].index("-c") + 1]
    assert Path(volumes(router)[config_in_container]) == Path("./deploy/zenoh-router.json5")
    assert "7447:7447" in router["ports"]


def test_compose_bus_roles_router_in_router_mode_services_in_client_mode(compose):
    config = zenoh.Config.from_file(str(ROUTER_CONFIG))
    assert config_value(config, "mode") == "router"
    assert config_value(config, "listen/endpoints") == ["tcp/0.0.0.0:7447"]
    assert config_value(config, "scouting/multicast/enabled") is False
    for name in SPF_SERVICES:
        env = environment(compose["services"][name])
        assert env["SPF_BUS__MODE"] == "client", name
        assert json.loads(env["SPF_BUS__CONNECT"]) == ["tcp/router:7447"], name


def test_compose_actor_scales_and_restarts_on_failure(compose):
    actor = compose["services"]["actor"]
    assert "container_name" not in actor and "ports" not in actor
    assert "SPF_ACTOR__ID" not in environment(actor), "replicas take their host name as actor id"
    assert actor["restart"].startswith("on-failure")


def test_compose_runs_volume_holds_logs_and_checkpoints(compose):
    learner, recorder = compose["services"]["learner"], compose["services"]["recorder"]
    assert volumes(learner)["/runs"] == volumes(recorder)["/runs"] == "./runs"
    assert environment(learner)["SPF_LEARNER__CHECKPOINT_DIR"] == "/runs/checkpoints"
    assert environment(recorder)["SPF_RECORDER__LOG_DIR"] == "/runs/logs"


def test_compose_services_share_one_recipe(compose):
    recipe = {name: {k: v for k, v in environment(compose["services"][name]).items()
                     if (k.startswith("SPF_AGENT__") and k != "SPF_AGENT__DEVICE") or k == "SPF_RUN_ID"}
              for name in SPF_SERVICES}
    assert recipe["learner"] == recipe["actor"] == recipe["recorder"]
    assert {"SPF_RUN_ID", "SPF_AGENT__ENV", "SPF_AGENT__ALGO", "SPF_AGENT__AUX", "SPF_AGENT__PRESET",
            "SPF_AGENT__STEPS", "SPF_AGENT__SEED"} <= set(recipe["learner"])


def test_gpu_override_gives_the_learner_an_nvidia_gpu_and_cuda_torch():
    override = interpolate(load_yaml(GPU_OVERRIDE), {})
    assert set(override["services"]) == {"learner"}
    learner = override["services"]["learner"]
    assert environment(learner)["SPF_AGENT__DEVICE"] == "cuda"
    devices = learner["deploy"]["resources"]["reservations"]["devices"]
    assert devices == [{"driver": "nvidia", "count": 1, "capabilities": ["gpu"]}]
    assert "cpu" not in learner["build"]["args"]["TORCH_INDEX_URL"]
    assert learner["image"] != "spf:latest", "actors keep the CPU image"


def test_dockerfile_installs_the_project_with_spf_as_entrypoint():
    dockerfile = (REPO / "deploy" / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim\s*$", dockerfile, re.MULTILINE)
    assert re.search(r"^ARG TORCH_INDEX_URL=https://download\.pytorch\.org/whl/cpu\s*$", dockerfile, re.MULTILINE)
    assert re.search(r'^ENTRYPOINT \["spf"\]\s*$', dockerfile, re.MULTILINE)
    pinned = re.search(r'"torch==([^"]+)"', (REPO / "pyproject.toml").read_text()).group(1)
    assert re.search(rf"^ARG TORCH_VERSION={re.escape(pinned)}\s*$", dockerfile, re.MULTILINE), \
        "the image's torch must be pyproject's pin"


def test_auth_router_config_loads_with_acl_and_usrpwd():
    config = zenoh.Config.from_file(str(AUTH_ROUTER_CONFIG))
    assert config_value(config, "mode") == "router"
    assert config_value(config, "access_control/enabled") is True
    assert config_value(config, "access_control/default_permission") == "deny"
    assert config_value(config, "transport/auth/usrpwd/dictionary_file") == "deploy/credentials.txt"
    users = {line.split(":", 1)[0] for line in CREDENTIALS_EXAMPLE.read_text().split()}
    acl_users = {u for s in config_value(config, "access_control/subjects") for u in s.get("usernames", [])}
    assert acl_users <= users


def test_auth_router_forwards_only_what_each_role_may_publish(tmp_path):
    """Actors' transitions and the learner's weights pass; forged ones never leave the router."""
    from services.protocol import bus

    port = free_port()
    credentials = tmp_path / "credentials.txt"
    credentials.write_text(CREDENTIALS_EXAMPLE.read_text())
    router_config = zenoh.Config.from_file(str(AUTH_ROUTER_CONFIG))
    router_config.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    router_config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(credentials)))
    passwords = dict(line.split(":", 1) for line in credentials.read_text().split())

    def login(user: str, password: str | None = None) -> zenoh.Session:
        return bus.open_session(bus.BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"], user=user,
                                              password=password or passwords[user], connect_timeout_s=1))

    sessions: list[zenoh.Session] = []
    with zenoh.open(router_config):
        try:
            for user in ("learner", "actor-1", "recorder"):
                sessions.append(login(user))
            learner, actor, watcher = sessions
            seen: list[tuple[str, bytes]] = []
            # Kept referenced until the sessions close. The queryables are declared first, so the
            # router knows both long before the query below.
            declared = [
                watcher.declare_subscriber("spf/r/**", lambda s: seen.append((str(s.key_expr), s.payload.to_bytes()))),
                learner.declare_queryable("spf/r/weights", lambda q: q.reply("spf/r/weights", b"learner-reply")),
                actor.declare_queryable("spf/r/weights", lambda q: q.reply("spf/r/weights", b"forged-reply")),
            ]
            puts = [(actor, "spf/r/transitions/1", b"actor-transitions"),
                    (learner, "spf/r/transitions/1", b"forged-transitions"),
                    (actor, "spf/r/weights", b"forged-weights"),
                    (learner, "spf/r/weights", b"learner-weights")]
            for session, key, payload in puts:
                publisher = session.declare_publisher(key)
                assert bus.wait_for_subscriber(publisher, 5.0), key
                publisher.put(payload)
            deadline = time.monotonic() + 5
            while len(seen) < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.3)  # time for a forged message to arrive, were it forwarded
            assert sorted(p for _, p in seen) == [b"actor-transitions", b"learner-weights"]
            answered = watcher.get("spf/r/weights", timeout=2.0, consolidation=zenoh.ConsolidationMode.NONE)
            assert [r.ok.payload.to_bytes() for r in answered if r.ok] == [b"learner-reply"]
            with pytest.raises(bus.BusError):
                sessions.append(login("actor-1", "wrong-password"))
            with pytest.raises(bus.BusError):  # no credentials at all: no session, so no puts and no weights
                sessions.append(bus.open_session(bus.BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"],
                                                               connect_timeout_s=1)))
            for entity in declared:
                entity.undeclare()
        finally:
            for session in sessions:
                session.close()


# ---------------------------------------------------------------------------------------------
# Processes
# ---------------------------------------------------------------------------------------------


def config_value(config: zenoh.Config, key: str):
    """A Zenoh config value as Python (``get_json`` returns JSON text)."""
    return json.loads(config.get_json(key))


@dataclass
class Service:
    name: str
    proc: subprocess.Popen
    log: Path

    def tail(self, lines: int = 40) -> str:
        text = self.log.read_text(errors="replace") if self.log.exists() else ""
        return f"--- {self.name} (rc={self.proc.returncode}) ---\n" + "\n".join(text.splitlines()[-lines:])


def start_service(name: str, argv: list[str], env: dict[str, str], log_dir: Path,
                  prefix: tuple[str, ...] = ()) -> Service:
    """Start one service in its own process group, stdout and stderr to <log_dir>/<name>.log.

    It runs in `log_dir` (every path it gets is absolute), so files a library drops into the
    working directory, such as MuJoCo's MUJOCO_LOG.TXT, stay out of the checkout.
    """
    log_dir.mkdir(parents=True, exist_ok=True)
    log = log_dir / f"{name}.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([*prefix, *argv], env=env, cwd=log_dir, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
    return Service(name, proc, log)


def base_env() -> dict[str, str]:
    """This process's environment without SPF_* settings, plus what the image sets."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPF_")}
    env.update(IMAGE_ENV)
    return env


def wait_exit(services: list[Service], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    for service in services:
        try:
            service.proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            pass


def stop_all(services: list[Service], grace: float = 5.0) -> None:
    """SIGTERM whatever still runs, then SIGKILL after `grace` seconds (each by its own group)."""
    for service in services:
        if service.proc.poll() is None:
            _signal_group(service.proc, signal.SIGTERM)
    deadline = time.monotonic() + grace
    for service in services:
        try:
            service.proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            _signal_group(service.proc, signal.SIGKILL)
            service.proc.wait(timeout=5)


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        pass


def wait_for_port(host: str, port: int, timeout: float, alive: Service) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert alive.proc.poll() is None, alive.tail()
        with socket.socket() as s:
            s.settimeout(0.5)
            if s.connect_ex((host, port)) == 0:
                return
        time.sleep(0.1)
    raise AssertionError(f"nothing listens on {host}:{port} after {timeout}s\n{alive.tail()}")


def report(services: list[Service]) -> str:
    return "\n".join(s.tail() for s in services)


# ---------------------------------------------------------------------------------------------
# The topology itself
# ---------------------------------------------------------------------------------------------


def service_env(compose: dict, name: str, port: int, runs: Path, replica: int | None = None,
                override: dict | None = None, mounts: dict[str, Path] | None = None) -> dict[str, str]:
    """The compose environment of `name` (with an override file's service merged over it, as compose merges
    environments and volume lists), as it would be inside its container, mapped onto this host: /runs to
    ``runs``, and each container path of ``mounts`` to its host folder."""
    service = dict(compose["services"][name])
    extra = (override or {}).get(name, {})
    env = {**environment(service), **environment(extra)}
    service["volumes"] = [*(service.get("volumes") or []), *(extra.get("volumes") or [])]
    mounts = {"/runs": runs, **(mounts or {})}
    endpoints = []
    for endpoint in json.loads(env["SPF_BUS__CONNECT"]):
        protocol, host_port = endpoint.split("/", 1)
        assert host_port == "router:7447", f"{name} should connect to the router service, not {endpoint}"
        endpoints.append(f"{protocol}/127.0.0.1:{port}")
    env["SPF_BUS__CONNECT"] = json.dumps(endpoints)
    for container, host in volumes(service).items():
        assert container in mounts, f"unexpected volume {host}:{container}"
        assert container != "/runs" or Path(host) == Path("./runs"), f"unexpected volume {host}:{container}"
        env = {k: str(mounts[container]) + v[len(container):] if v == container or v.startswith(container + "/") else v
               for k, v in env.items()}
    env["SPF_AGENT__STEPS"] = str(TEST_STEPS)
    env["SPF_AGENT__PRESET"] = "small"
    env["SPF_AGENT__ENV"] = "Pendulum-v1"
    env["SPF_AGENT__OVERRIDES"] = json.dumps({"train": {"pretrain_updates": 20, "eval_episodes": 1}})
    if replica is not None:
        env["SPF_ACTOR__ID"] = f"actor-{replica}"
    return {**base_env(), **env}


def run_to_the_end(services: list[Service]) -> Service:
    """Wait for the learner of [router, recorder, learner, actor] to end the run, then the others; all exit 0."""
    recorder, learner, actor = services[1:]
    wait_exit([learner], timeout=150)
    wait_exit([actor, recorder], timeout=30)
    for service in (learner, actor, recorder):
        assert service.proc.returncode == 0, f"{service.name} did not exit 0\n{report(services)}"
    return learner


def router_config_on(tmp_path: Path, endpoint: str, source: Path = ROUTER_CONFIG, **settings) -> Path:
    """A copy of a deploy/ router config with its listen endpoint (and `settings`) replaced."""
    config = zenoh.Config.from_file(str(source))
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    for key, value in settings.items():
        config.insert_json5(key.replace("__", "/"), json.dumps(value))
    path = tmp_path / source.name
    path.write_text(str(config))
    assert config_value(zenoh.Config.from_file(str(path)), "listen/endpoints") == [endpoint]
    return path


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_compose_topology_runs_as_local_processes(compose, tmp_path):
    from mcap.reader import make_reader

    from services.protocol import keys

    port = free_port()
    runs = tmp_path / "runs"
    logs = tmp_path / "service-logs"
    services: list[Service] = []
    try:
        router = start_service("router", [SPF, "router", "--listen", f"tcp/127.0.0.1:{port}",
                                          "--config", str(router_config_on(tmp_path, f"tcp/127.0.0.1:{port}"))],
                               base_env(), logs)
        services.append(router)
        wait_for_port("127.0.0.1", port, 20, router)
        # compose's order: recorder and learner after the router, actors whenever.
        recorder = start_service("recorder", [SPF, *compose["services"]["recorder"]["command"]],
                                 service_env(compose, "recorder", port, runs), logs)
        learner = start_service("learner", [SPF, *compose["services"]["learner"]["command"]],
                                service_env(compose, "learner", port, runs), logs)
        actors = [start_service(f"actor-{k}", [SPF, *compose["services"]["actor"]["command"]],
                                service_env(compose, "actor", port, runs, replica=k), logs) for k in (1, 2)]
        services += [recorder, learner, *actors]
        started = time.monotonic()
        wait_exit([learner], timeout=150)
        assert learner.proc.returncode == 0, report(services)
        wait_exit([*actors, recorder], timeout=30)
        elapsed = time.monotonic() - started
        for service in (learner, *actors, recorder):
            assert service.proc.returncode == 0, f"{service.name} did not exit 0\n{report(services)}"
        stop_all([router])
        assert router.proc.returncode == 0, router.tail()
    finally:
        stop_all(services)

    run_id = environment(compose["services"]["learner"])["SPF_RUN_ID"]
    checkpoints = [p for p in (runs / "checkpoints" / run_id).rglob("*") if p.is_file() and not p.name.endswith(".tmp")]
    assert checkpoints, f"no checkpoint under {runs / 'checkpoints' / run_id}"
    mcaps = sorted((runs / "logs").rglob("*.mcap"))
    assert len(mcaps) == 1, mcaps
    with open(mcaps[0], "rb") as f:
        summary = make_reader(f).get_summary()
    counts = summary.statistics.channel_message_counts
    per_topic = {ch.topic: counts.get(ch_id, 0) for ch_id, ch in summary.channels.items()}
    for k in (1, 2):
        topic = keys.transitions_key(run_id, f"actor-{k}")
        assert per_topic.get(topic, 0) > 0, f"no transitions from actor-{k} in {mcaps[0]}: {sorted(per_topic)}"
    print(f"compose topology: {TEST_STEPS} steps, 2 actors, all exited 0 in {elapsed:.1f}s")


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_compose_topology_runs_under_the_auth_router_config(compose, tmp_path):
    """deploy/docker-compose.auth.yml over deploy/zenoh-router-auth.json5: every service logs in with the user and
    password variable the override gives it (the passwords from `spf credentials`' env file), actor 1 as its own
    service `actor-1` extending the base file's `actor`, and the ACL lets the whole run through."""
    port = free_port()
    runs, logs = tmp_path / "runs", tmp_path / "service-logs"
    credentials = tmp_path / "credentials.txt"
    credentials.write_text(CREDENTIALS_EXAMPLE.read_text())
    variables = dict(line.split("=", 1) for line in compose_auth.env_file(credentials.read_text()).split())
    override = interpolate(load_yaml(AUTH_OVERRIDE), variables)["services"]
    with pytest.raises(KeyError, match="SPF_ACTOR_1_PASSWORD"):  # a missing password stops compose, as it should
        interpolate(load_yaml(AUTH_OVERRIDE), {k: v for k, v in variables.items() if k != "SPF_ACTOR_1_PASSWORD"})
    assert override["actor"]["profiles"] == ["scaled"], "the scaled actor has no login: it must not start under auth"
    assert override["actor-1"]["extends"] == {"file": "docker-compose.yml", "service": "actor"}
    assert (REPO / override["actor-1"]["extends"]["file"]).resolve() == COMPOSE_FILE.resolve()  # project-relative
    endpoint = f"tcp/127.0.0.1:{port}"
    config = router_config_on(tmp_path, endpoint, AUTH_ROUTER_CONFIG,
                              transport__auth__usrpwd__dictionary_file=str(credentials))

    services: list[Service] = []
    try:
        router = start_service("router", [SPF, "router", "--listen", endpoint, "--config", str(config)],
                               base_env(), logs)
        services.append(router)
        wait_for_port("127.0.0.1", port, 20, router)
        for name, base, replica in (("recorder", "recorder", None), ("learner", "learner", None),
                                    ("actor-1", "actor", 1)):
            env = {**service_env(compose, base, port, runs, replica=replica), **environment(override[name])}
            if replica is not None:  # one identity per actor: its id is its login's (actor-<id>)
                env.pop("SPF_ACTOR__ID")
            services.append(start_service(name, [SPF, *compose["services"][base]["command"]], env, logs))
        learner = run_to_the_end(services)
    finally:
        stop_all(services)
    run_id = environment(compose["services"]["learner"])["SPF_RUN_ID"]
    assert (runs / "checkpoints" / run_id / "latest.pt").is_file()
    assert "step budget reached at 1500 env steps" in learner.log.read_text()


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_compose_topology_runs_over_mutual_tls(compose, tmp_path):
    """deploy/docker-compose.tls.yml over deploy/zenoh-router-tls.json5: the router on tls/ requiring client
    certificates and allowing each identity only its part by its certificate's common name, every service dialling
    tls/router:7447 with its own certificate as the override names it, made here by `spf credentials --tls`' own
    code for the host names compose uses; actor 0 as its own service `actor-0`; the run reaches its budget."""
    from services.protocol import tls

    port = free_port()
    runs, logs, certs = tmp_path / "runs", tmp_path / "service-logs", tmp_path / "deploy-tls"
    tls.write_tls(certs, ["learner", "recorder", "actor-0"], ["router", "127.0.0.1"])
    override = load_compose(TLS_OVERRIDE)["services"]
    assert volumes(override["router"])["/deploy/tls"] == "./deploy/tls"
    router_tls = config_value(zenoh.Config.from_file(str(TLS_ROUTER_CONFIG)), "transport/link/tls")
    assert router_tls["enable_mtls"] is True and router_tls["root_ca_certificate"] == "deploy/tls/ca.pem"
    endpoint = f"tls/127.0.0.1:{port}"
    config = router_config_on(tmp_path, endpoint, TLS_ROUTER_CONFIG, **{  # the container's /deploy/tls, here
        f"transport__link__tls__{key}": str(certs / Path(value).name) for key, value in router_tls.items()
        if isinstance(value, str)})
    services: list[Service] = []
    try:
        router = start_service("router", [SPF, "router", "--listen", endpoint, "--config", str(config)], base_env(),
                               logs)
        services.append(router)
        wait_for_port("127.0.0.1", port, 20, router)
        for name, base in (("recorder", "recorder"), ("learner", "learner"), ("actor-0", "actor")):
            env = service_env(compose, base, port, runs, override={base: override[name]}, mounts={"/deploy/tls": certs})
            assert json.loads(env["SPF_BUS__CONNECT"]) == [endpoint] and env["SPF_BUS__TLS_MTLS"] == "true"
            services.append(start_service(name, [SPF, *compose["services"][base]["command"]], env, logs))
        learner = run_to_the_end(services)
    finally:
        stop_all(services)
    assert f"step budget reached at {TEST_STEPS} env steps" in learner.log.read_text()


def merged(base: dict, override: dict) -> dict:
    """The services of a compose file with an override merged over it as compose merges them: a service's mappings
    (environment) key by key, its volumes by container path, anything else replaced; a service that ``extends``
    a service of the base file starts from that one."""
    services = {name: dict(service) for name, service in base["services"].items()}
    for name, extra in override["services"].items():
        extends = extra.get("extends")
        start = dict(base["services"][extends["service"]]) if extends else services.get(name, {})
        service = {**start, **{k: v for k, v in extra.items() if k not in ("extends", "environment", "volumes")}}
        service["environment"] = {**environment(start), **environment(extra)}
        service["volumes"] = [f"{host}:{container}" for container, host in {**volumes(start), **volumes(extra)}.items()]
        services[name] = service
    return services


def test_the_one_tls_override_gives_every_identity_its_own_certificate_and_the_router_the_acl(compose):
    """docker-compose.yml + deploy/docker-compose.tls.yml, merged as compose merges them: the router runs the TLS
    config (one override: no other sets its command), whose ACL names every certificate's common name; every
    service that starts dials tls/router:7447 with mutual TLS and a certificate of its own, actor-<id> with
    actor-<id>.pem and id <id>; the scaled actor (replicas would share a certificate) starts only on request.
    Both deploy files are what `spf credentials --actors 4 --tls` writes."""
    from services.protocol import tls

    assert TLS_OVERRIDE.read_text() == compose_auth.tls_compose_override(["0", "1", "2", "3"])
    assert TLS_ROUTER_CONFIG.read_text() == tls.router_config("tls/0.0.0.0:7447", "deploy/tls", ["0", "1", "2", "3"])
    services = merged(compose, load_compose(TLS_OVERRIDE))
    router = services["router"]
    assert router["command"] == ["-c", "/deploy/zenoh-router-tls.json5"]
    assert volumes(router)["/deploy/zenoh-router-tls.json5"] == "./deploy/zenoh-router-tls.json5"
    acl_config = config_value(zenoh.Config.from_file(str(TLS_ROUTER_CONFIG)), "access_control")
    names = {n for subject in acl_config["subjects"] for n in subject["cert_common_names"]}
    assert acl_config["default_permission"] == "deny"
    assert names == {"learner", "recorder", *(f"actor-{a}" for a in "0123")}
    assert services["actor"]["profiles"] == ["scaled"]
    started = {name: s for name, s in services.items() if name != "router" and "profiles" not in s}
    assert set(started) == {"learner", "recorder", "actor-0", "actor-1", "actor-2", "actor-3"}
    certificates = set()
    for name, service in started.items():
        env = environment(service)
        assert json.loads(env["SPF_BUS__CONNECT"]) == ["tls/router:7447"] and env["SPF_BUS__TLS_MTLS"] == "true", name
        assert env["SPF_BUS__TLS_CERTIFICATE"] == f"/deploy/tls/{name}.pem" and name in names, name
        assert env["SPF_BUS__TLS_PRIVATE_KEY"] == f"/deploy/tls/{name}-key.pem", name
        assert volumes(service)["/deploy/tls"] == "./deploy/tls", name
        assert service["command"] == compose["services"][name.split("-")[0]]["command"], name
        if name.startswith("actor-"):
            assert env["SPF_ACTOR__ID"] == name.removeprefix("actor-"), name
        certificates.add(env["SPF_BUS__TLS_CERTIFICATE"])
    assert len(certificates) == len(started)
