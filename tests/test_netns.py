"""Across machines: router, learner and actor on three network hosts, joined only via the router.

Each "machine" is a Linux network namespace made by this test, wired to the router's namespace
by its own veth pair and subnet, with no route between learner and actor:

    learner ns 10.200.1.2 ---- 10.200.1.1  router ns  10.200.2.1 ---- 10.200.2.2 actor ns
                                  (zenoh router on tcp/0.0.0.0:7447, recorder on its loopback)

The services run with `ip netns exec NS spf ...` exactly as on separate hosts: learner and actor
are Zenoh clients that connect only to the router's address on their own link (the one command
of docs/deploy.md for a remote actor). The router loads deploy/zenoh-router.json5 unchanged.
The 10.200.x.y addresses exist only inside these namespaces, which are always deleted at the end.

Needs root and iproute2 (`ip netns add` must work); skipped otherwise, except under CI (the `CI`
environment variable set), where CI runs as root and a skip would hide a broken test: it fails.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys

import pytest

from tests.test_compose_topology import REPO, SPF, Service, base_env, report, start_service, stop_all, wait_exit
from tests.topology import wait_until

STEPS = 1200
RUN_ID = "netns"
ROUTER_PORT = 7447
LINKS = {  # namespace role -> (router side address, host side address), one /24 each
    "learner": ("10.200.1.1", "10.200.1.2"),
    "actor": ("10.200.2.1", "10.200.2.2"),
}


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


def netns_unavailable() -> str | None:
    """Why this test cannot run here, or None."""
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    if shutil.which("ip") is None:
        return "needs iproute2's `ip`"
    probe = f"spfprobe{os.getpid()}"
    added = ip("netns", "add", probe, check=False)
    if added.returncode != 0:
        return f"`ip netns add` failed: {added.stderr.strip()}"
    try:
        entered = subprocess.run(["ip", "netns", "exec", probe, "true"], check=False, capture_output=True,
                                 text=True, timeout=30)
        if entered.returncode != 0:
            return f"`ip netns exec` failed: {entered.stderr.strip()}"
    finally:
        ip("netns", "del", probe, check=False)
    return None


@pytest.fixture
def hosts():
    """Three namespaces, router <-> learner and router <-> actor; deleted (and emptied) at teardown."""
    reason = netns_unavailable()
    if reason and os.environ.get("CI"):
        pytest.fail(f"CI must run the network-namespace tests: {reason}")
    if reason:
        pytest.skip(reason)
    tag = os.getpid() % 100_000
    names = {role: f"spf{tag}{role}" for role in ("router", "learner", "actor")}
    created: list[str] = []
    try:
        for name in names.values():
            ip("netns", "add", name)
            created.append(name)
            ip("-n", name, "link", "set", "lo", "up")  # `ip netns exec` starts with lo down
        for role, (router_addr, host_addr) in LINKS.items():
            router_end, host_end = f"to-{role}", "to-router"
            ip("link", "add", router_end, "netns", names["router"], "type", "veth",
               "peer", "name", host_end, "netns", names[role])
            ip("-n", names["router"], "addr", "add", f"{router_addr}/24", "dev", router_end)
            ip("-n", names[role], "addr", "add", f"{host_addr}/24", "dev", host_end)
            ip("-n", names["router"], "link", "set", router_end, "up")
            ip("-n", names[role], "link", "set", host_end, "up")
        yield names
    finally:
        for name in created:
            for pid in ip("netns", "pids", name, check=False).stdout.split():
                try:  # only processes this test started can live in its namespaces
                    os.kill(int(pid), 9)
                except (ProcessLookupError, ValueError):
                    pass
            ip("netns", "del", name, check=False)


def in_ns(name: str) -> tuple[str, ...]:
    return ("ip", "netns", "exec", name)


def wait_for_router(ns: str, address: str, timeout: float, router: Service) -> None:
    """From namespace `ns`, wait until tcp/address:7447 accepts connections."""
    probe = ("import socket, sys, time\n"
             f"deadline = time.monotonic() + {timeout}\n"
             "while time.monotonic() < deadline:\n"
             "    with socket.socket() as s:\n"
             "        s.settimeout(0.5)\n"
             f"        if s.connect_ex(({address!r}, {ROUTER_PORT})) == 0: sys.exit(0)\n"
             "    time.sleep(0.1)\n"
             "sys.exit(1)\n")
    done = subprocess.run([*in_ns(ns), sys.executable, "-c", probe], check=False, capture_output=True, text=True,
                          timeout=timeout + 10)
    assert done.returncode == 0, f"router not reachable at {address}:{ROUTER_PORT} from {ns}\n{router.tail()}"


def start_router_host(hosts: dict[str, str], logs, services: list[Service]) -> Service:
    """The deploy router config on the router host (added to `services` at once, so it is stopped
    even if a host cannot reach it), reachable from every other host."""
    router = start_service("router", [SPF, "router", "--config", str(REPO / "deploy" / "zenoh-router.json5")],
                           base_env(), logs, prefix=in_ns(hosts["router"]))
    services.append(router)
    for role, (router_addr, _) in LINKS.items():
        wait_for_router(hosts[role], router_addr, 20, router)
    return router


def service_env(connect: str, **extra: str) -> dict[str, str]:
    return {**base_env(), "SPF_RUN_ID": RUN_ID, "SPF_BUS__MODE": "client",
            "SPF_BUS__CONNECT": f'["tcp/{connect}:{ROUTER_PORT}"]', "SPF_AGENT__ENV": "Pendulum-v1",
            "SPF_AGENT__ALGO": "sac", "SPF_AGENT__AUX": "raw", "SPF_AGENT__PRESET": "small",
            "SPF_AGENT__STEPS": str(STEPS), **extra}


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_learner_and_actor_on_separate_hosts_train_through_the_router(hosts, tmp_path):
    from spf_core.checkpoint import load_checkpoint

    unreachable = ip("-n", hosts["actor"], "route", "get", LINKS["learner"][1], check=False)
    assert unreachable.returncode != 0, "actor host must reach the learner only through the router"

    logs, checkpoints = tmp_path / "service-logs", tmp_path / "checkpoints"
    services: list[Service] = []
    try:
        router = start_router_host(hosts, logs, services)
        recorder = start_service("recorder", [SPF, "recorder"],
                                 service_env("127.0.0.1", SPF_RECORDER__LOG_DIR=str(tmp_path / "mcap")),
                                 logs, prefix=in_ns(hosts["router"]))
        learner = start_service("learner", [SPF, "learner"],
                                service_env(LINKS["learner"][0], SPF_LEARNER__CHECKPOINT_DIR=str(checkpoints)),
                                logs, prefix=in_ns(hosts["learner"]))
        actor = start_service("actor", [SPF, "actor"], service_env(LINKS["actor"][0], SPF_ACTOR__ID="remote-1"),
                              logs, prefix=in_ns(hosts["actor"]))
        services += [recorder, learner, actor]
        wait_exit([learner], timeout=150)
        wait_exit([actor, recorder], timeout=30)
        for service in (learner, actor, recorder):
            assert service.proc.returncode == 0, f"{service.name} did not exit 0\n{report(services)}"
        stop_all([router])
        assert router.proc.returncode == 0, router.tail()
    finally:
        stop_all(services)

    extra = load_checkpoint(checkpoints / RUN_ID / "latest.pt")["extra"]
    assert extra["env_steps"] >= STEPS, extra
    logged = re.search(r"step budget reached at (\d+) env steps", learner.log.read_text())
    assert logged and int(logged.group(1)) == extra["env_steps"], learner.tail()
    assert list((tmp_path / "mcap").glob("*.mcap")), "recorder on the router host wrote no MCAP file"


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_actor_host_partitioned_for_10s_reconnects_without_duplicates(hosts, tmp_path):
    """The actor host's only link goes down for 10 s mid-run, then comes back: the actor reconnects by
    itself and the run reaches its budget; every transition is delivered once or counted as lost."""
    import time

    from spf_core.checkpoint import load_checkpoint

    steps = 3000
    logs, checkpoints = tmp_path / "service-logs", tmp_path / "checkpoints"
    ckpt = checkpoints / RUN_ID / "latest.pt"
    services: list[Service] = []
    try:
        start_router_host(hosts, logs, services)
        over = {"SPF_AGENT__STEPS": str(steps),  # a quarter update per step: the partition, not the learning, is tested
                "SPF_AGENT__OVERRIDES": '{"train": {"warmup_steps": 500}, "sac": {"utd": 0.25}}',
                "SPF_LEARNER__CHECKPOINT_EVERY": "100"}
        learner = start_service("learner", [SPF, "learner"],
                                service_env(LINKS["learner"][0], SPF_LEARNER__CHECKPOINT_DIR=str(checkpoints), **over),
                                logs, prefix=in_ns(hosts["learner"]))
        actor = start_service("actor", [SPF, "actor"], service_env(LINKS["actor"][0], SPF_ACTOR__ID="remote-1", **over),
                              logs, prefix=in_ns(hosts["actor"]))
        services += [learner, actor]
        # Mid-run: past the warm-up, training under way (the learner has checkpointed after some updates).
        assert wait_until(lambda: ckpt.exists() and checkpointed_steps(ckpt) >= 1000, 150, interval=0.5), learner.tail()
        ip("-n", hosts["actor"], "link", "set", "to-router", "down")
        at_partition = checkpointed_steps(ckpt)
        time.sleep(10.0)  # the partition itself
        assert learner.proc.poll() is None and actor.proc.poll() is None, report(services)
        ip("-n", hosts["actor"], "link", "set", "to-router", "up")
        wait_exit([learner], timeout=300)
        wait_exit([actor], timeout=30)
        for service in (learner, actor):
            assert service.proc.returncode == 0, f"{service.name} did not exit 0\n{report(services)}"
    finally:
        stop_all(services)

    # The partition hit a live run: the budget was still ahead and the learner was waiting for the actor.
    assert at_partition < steps, at_partition
    extra = load_checkpoint(ckpt)["extra"]
    assert extra["env_steps"] == steps, extra
    _, received, next_seq = extra["actors"]["remote-1"]
    assert received == steps
    final = re.search(r"seq gaps (\d+), duplicates (\d+)", learner.log.read_text())
    assert final, learner.tail()
    assert int(final.group(2)) == 0  # lost messages show up as gaps, never as duplicates


def checkpointed_steps(path) -> int:
    from spf_core.checkpoint import load_checkpoint

    try:
        return int(load_checkpoint(path)["extra"]["env_steps"])
    except (OSError, EOFError, RuntimeError, KeyError):  # being written right now
        return 0
