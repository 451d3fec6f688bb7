"""Faults survived by real processes on loopback: actor SIGKILL and restart, learner SIGKILL and --resume,
router restart."""
from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import pytest

from services import bus, wire
from spf_core.checkpoint import load_checkpoint
from tests.topology import Topology, wait_until

pytestmark = pytest.mark.slow
RUN = "faults2"


def agent_env(steps: int) -> dict[str, str]:
    return {"SPF_AGENT__ENV": "Pendulum-v1", "SPF_AGENT__ALGO": "sac", "SPF_AGENT__AUX": "raw",
            "SPF_AGENT__PRESET": "small", "SPF_AGENT__STEPS": str(steps),
            "SPF_AGENT__OVERRIDES": '{"train": {"warmup_steps": 500, "eval_interval": 100000, "eval_episodes": 1}}',
            "SPF_LEARNER__CHECKPOINT_EVERY": "300"}


class LearnerMetrics:
    def __init__(self, session):
        self.lock = threading.Lock()
        self.values: dict = {}
        self.sub = bus.subscribe(session, wire.metrics_key(RUN, "learner"), self.on_message)

    def on_message(self, key: str, payload: bytes) -> None:
        with self.lock:
            self.values = wire.decode(payload, wire.Metrics, RUN).values

    def get(self, name: str, default: float = 0.0) -> float:
        with self.lock:
            return self.values.get(name, default)


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


@pytest.fixture
def topology(tmp_path, request):
    topo = Topology(tmp_path, RUN, agent_env(request.param))
    topo.start_router()
    yield topo
    topo.stop()


@pytest.mark.parametrize("topology", [5000], indirect=True)
def test_actor_sigkill_then_restart_with_same_id(topology):
    session = topology.session()
    try:
        m = LearnerMetrics(session)
        topology.start("learner", "learner")
        topology.start("actor-0", "actor", "--id", "0")
        topology.start("actor-1", "actor", "--id", "1")
        assert wait_until(lambda: m.get("env_steps") >= 1500 and m.get("actors_alive") == 2, 120), topology.log("learner")
        topology.procs["actor-1"].send_signal(signal.SIGKILL)
        topology.procs["actor-1"].wait(10)
        assert wait_until(lambda: m.get("actors_alive") == 1, 30), "liveliness did not report the killed actor"
        at_kill = m.get("env_steps")
        assert wait_until(lambda: m.get("env_steps") >= at_kill + 300, 60), "training stopped with one actor gone"
        topology.start("actor-1b", "actor", "--id", "1")
        assert topology.wait("learner", 240) == 0, topology.log("learner")
        assert topology.wait("actor-0", 30) == 0 and topology.wait("actor-1b", 30) == 0
        assert "actor 1 gone" in topology.log("learner")
        assert m.get("duplicates") == 0 and m.get("env_steps") == 5000
        extra = load_checkpoint(topology.tmp / "ckpt" / RUN / "latest.pt")["extra"]
        assert extra["env_steps"] == 5000
        assert extra["actors"]["1"][1] > 0 and extra["actors"]["0"][1] > 0
        assert "continuing at seq" not in topology.log("actor-1b")  # a plain rejoin, not a learner restart
    finally:
        session.close()


@pytest.mark.parametrize("topology", [4000], indirect=True)
def test_learner_sigkill_then_resume_reaches_the_budget(topology):
    session = topology.session()
    try:
        m = LearnerMetrics(session)
        topology.start("learner", "learner")
        topology.start("actor-0", "actor", "--id", "0")
        topology.start("actor-1", "actor", "--id", "1")
        ckpt = topology.tmp / "ckpt" / RUN / "latest.pt"
        assert wait_until(lambda: ckpt.exists() and m.get("env_steps") >= 1500, 120), topology.log("learner")
        topology.procs["learner"].send_signal(signal.SIGKILL)
        topology.procs["learner"].wait(10)
        time.sleep(4.0)  # actors run out of credit and pause
        for name in ("actor-0", "actor-1"):
            assert topology.procs[name].poll() is None, f"{name} died with the learner: " + topology.log(name)
            assert rss_mb(topology.procs[name].pid) < 600
        assert "the learner is gone" in topology.log("actor-0")
        saved = load_checkpoint(ckpt)["extra"]["env_steps"]
        topology.start("learner-2", "learner", "--resume")
        assert topology.wait("learner-2", 240) == 0, topology.log("learner-2")
        assert topology.wait("actor-0", 30) == 0 and topology.wait("actor-1", 30) == 0
        assert "resumed" in topology.log("learner-2")
        extra = load_checkpoint(ckpt)["extra"]
        assert saved < 4000 and extra["env_steps"] == 4000
        assert sum(received for _, received, _ in extra["actors"].values()) == 4000
        assert m.get("duplicates") == 0
    finally:
        session.close()


@pytest.mark.parametrize("topology", [4000], indirect=True)
def test_router_restart_services_reconnect_and_finish(topology):
    topology.start("learner", "learner")
    topology.start("actor-0", "actor", "--id", "0")
    ckpt = topology.tmp / "ckpt" / RUN / "latest.pt"
    assert wait_until(ckpt.exists, 120), topology.log("learner")
    topology.procs["router"].send_signal(signal.SIGKILL)
    topology.procs["router"].wait(10)
    time.sleep(2.0)
    topology.start_router()
    assert topology.wait("learner", 240) == 0, topology.log("learner")[-3000:]
    assert topology.wait("actor-0", 30) == 0, topology.log("actor-0")[-3000:]
    assert load_checkpoint(ckpt)["extra"]["env_steps"] == 4000
