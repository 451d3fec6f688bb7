"""Faults survived by real processes on loopback: actor SIGKILL and restart, learner SIGKILL and --resume,
a hung learner replaced before its liveliness expires, router restart, recorder SIGKILL and restart, an unwritable
log directory, and a soak with periodic kills."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest

from services.exit_codes import ExitCode
from services.protocol import bus, codec, keys, messages
from spf_core.checkpoint import load_checkpoint
from tests.topology import Topology, wait_until

pytestmark = pytest.mark.slow
RUN = "faults2"


def overrides(eval_interval: int = 100_000) -> str:
    """The faults need a paced run, not a 1:1 one: a quarter update per env step keeps the learner pacing
    the actors by its credits (what the faults exercise) at a quarter of the paper's update cost."""
    return json.dumps({"train": {"warmup_steps": 500, "eval_interval": eval_interval, "eval_episodes": 1},
                       "sac": {"utd": 0.25}})


def agent_env(steps: int) -> dict[str, str]:
    return {"SPF_AGENT__ENV": "Pendulum-v1", "SPF_AGENT__ALGO": "sac", "SPF_AGENT__AUX": "raw",
            "SPF_AGENT__PRESET": "small", "SPF_AGENT__STEPS": str(steps), "SPF_AGENT__OVERRIDES": overrides(),
            "SPF_LEARNER__CHECKPOINT_EVERY": "300"}


class MetricsTap:
    """The latest metrics of every service of the run and how many messages each sent (a missing metric fails)."""

    def __init__(self, session):
        self.lock = threading.Lock()
        self.values: dict[str, dict] = {}
        self.messages: Counter = Counter()
        self.sub = bus.subscribe(session, keys.metrics_wildcard(RUN), self.on_message)

    def on_message(self, key: str, payload: bytes) -> None:
        service = keys.parse_key(key)[2]
        values = codec.decode(payload, messages.Metrics, RUN).values
        with self.lock:
            self.values[service] = values
            self.messages[service] += 1

    def value(self, name: str, service: str = "learner") -> float:
        with self.lock:
            values = self.values.get(service)
            assert values is not None and name in values, f"no metric {name!r} from {service} (have {self.values})"
            return values[name]

    def reached(self, name: str, at_least: float, service: str = "learner") -> bool:
        """For waits: the metric exists and is at least ``at_least``."""
        with self.lock:
            return self.values.get(service, {}).get(name, -float("inf")) >= at_least

    def equals(self, name: str, expected: float, service: str = "learner") -> bool:
        with self.lock:
            return self.values.get(service, {}).get(name) == expected

    def count(self, service: str) -> int:
        with self.lock:
            return self.messages[service]


class TransitionTap:
    """The transition rows put on the bus, per (actor, seq): a count of the steps independent of the learner's."""

    def __init__(self, session):
        self.lock = threading.Lock()
        self.rows: dict[tuple[str, int], int] = {}
        self.sub = bus.subscribe(session, keys.transitions_wildcard(RUN), self.on_message)

    def on_message(self, key: str, payload: bytes) -> None:
        msg = codec.decode(payload, messages.TransitionBatch, RUN)
        with self.lock:
            self.rows[(msg.header.sender, msg.header.seq)] = msg.n

    def total(self) -> int:
        with self.lock:
            return sum(self.rows.values())

    def below(self, actors: dict) -> int:
        """Rows of the seqs the learner's checkpoint says it holds (seq < next_seq, per actor id)."""
        with self.lock:
            return sum(n for (actor, seq), n in self.rows.items() if seq < actors[actor][2])


def sent_steps_logged(log: str) -> int:
    """The actor's own count of the steps it sent, from its last line ('stopped after N env steps, M sent')."""
    found = re.findall(r"stopped after \d+ env steps, (\d+) sent", log)
    assert found, log[-2000:]
    return int(found[-1])


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def start_training(topology: Topology, session, actors: int = 2) -> MetricsTap:
    """The learner and actors 0..actors-1 as processes; returns a tap on the run's metrics."""
    m = MetricsTap(session)
    topology.start("learner", "learner")
    for i in range(actors):
        topology.start(f"actor-{i}", "actor", "--id", str(i))
    return m


@pytest.fixture
def topology(tmp_path, request):
    topo = Topology(tmp_path, RUN, agent_env(request.param))
    topo.start_router()
    yield topo
    topo.stop()


@pytest.mark.parametrize("topology", [8000], indirect=True)  # room for the restarted actor to join before the end
def test_actor_sigkill_then_restart_with_same_id(topology):
    """Actors stepping several envs (actor 0: 2, actor 1: 3; each env streams as <id>-<k>): actor 1 is
    SIGKILLed, actor 0 goes on alone, a new actor 1 continues every env stream's seqs and counts."""
    session = topology.session()
    try:
        m = MetricsTap(session)
        topology.start("learner", "learner")
        topology.start("actor-0", "actor", "--id", "0", "--envs", "2")
        topology.start("actor-1", "actor", "--id", "1", "--envs", "3")
        assert wait_until(lambda: m.reached("env_steps", 1500) and m.equals("actors_alive", 5), 120), \
            topology.log("learner")
        topology.procs["actor-1"].send_signal(signal.SIGKILL)
        topology.procs["actor-1"].wait(10)
        assert wait_until(lambda: m.equals("actors_alive", 2), 30), "liveliness did not report the killed actor's envs"
        # The learner paces the actors: the dead actor's three env streams had run ahead by their credit
        # windows (learner.credit_window per env stream), so the survivor waits for the updates to catch up first.
        at_kill = m.value("env_steps")
        assert wait_until(lambda: m.reached("env_steps", at_kill + 300), 180), "training stopped with one actor gone"
        topology.start("actor-1b", "actor", "--id", "1", "--envs", "3")
        assert topology.wait("learner", 240) == 0, topology.log("learner")
        assert topology.wait("actor-0", 30) == 0 and topology.wait("actor-1b", 30) == 0
        assert "actor 1-2 gone" in topology.log("learner")
        assert m.value("duplicates") == 0 and m.value("env_steps") == 8000
        extra = load_checkpoint(topology.tmp / "ckpt" / RUN / "latest.pt")["extra"]
        assert extra["env_steps"] == 8000
        lanes = {"0": ["0-0", "0-1"], "1": ["1-0", "1-1", "1-2"]}
        assert sorted(extra["actors"]) == sorted(lanes["0"] + lanes["1"])
        assert all(extra["actors"][lane][1] > 0 for lane in extra["actors"]), extra["actors"]
        # The actors' own counts: the survivor sent what the learner holds from it; the restarted one
        # continued the learner's count of its env streams (their sent steps start from the learner's).
        assert sent_steps_logged(topology.log("actor-0")) == sum(extra["actors"][k][1] for k in lanes["0"])
        assert sent_steps_logged(topology.log("actor-1b")) == sum(extra["actors"][k][1] for k in lanes["1"])
        assert "learner (re)joined" not in topology.log("actor-1b")  # a plain rejoin, not a learner restart
    finally:
        session.close()


@pytest.mark.parametrize("topology", [4000], indirect=True)
def test_learner_sigkill_then_resume_reaches_the_budget(topology):
    session = topology.session()
    try:
        tap = TransitionTap(session)
        m = start_training(topology, session)
        ckpt = topology.tmp / "ckpt" / RUN / "latest.pt"
        assert wait_until(lambda: ckpt.exists() and m.reached("env_steps", 1500), 120), topology.log("learner")
        topology.procs["learner"].send_signal(signal.SIGKILL)
        topology.procs["learner"].wait(10)
        assert wait_until(lambda: all("the learner is gone" in topology.log(f"actor-{i}") for i in (0, 1)), 30)
        # The actors pause: alive and looping (their metrics keep coming), but not one transition is sent.
        sent_at_pause = tap.total()
        seen = {i: m.count(f"actor-{i}") for i in (0, 1)}
        assert wait_until(lambda: all(m.count(f"actor-{i}") >= seen[i] + 3 for i in (0, 1)), 30), m.messages
        assert tap.total() == sent_at_pause, "an actor sent transitions with no learner to grant credit"
        for name in ("actor-0", "actor-1"):
            assert topology.procs[name].poll() is None, f"{name} died with the learner: " + topology.log(name)
            assert rss_mb(topology.procs[name].pid) < 600
        saved = load_checkpoint(ckpt)["extra"]["env_steps"]
        topology.start("learner-2", "learner", "--resume")
        assert topology.wait("learner-2", 240) == 0, topology.log("learner-2")
        assert topology.wait("actor-0", 30) == 0 and topology.wait("actor-1", 30) == 0
        assert "resumed" in topology.log("learner-2")
        extra = load_checkpoint(ckpt)["extra"]
        assert saved < 4000 and extra["env_steps"] == 4000
        # The actors' own counts (resynced to the resumed learner's, then their sends) agree with the learner's.
        assert sum(sent_steps_logged(topology.log(f"actor-{i}")) for i in (0, 1)) == 4000
        for i in (0, 1):
            assert sent_steps_logged(topology.log(f"actor-{i}")) == extra["actors"][str(i)][1]
        assert m.value("duplicates", "learner") == 0
    finally:
        session.close()


@pytest.mark.parametrize("topology", [4000], indirect=True)
def test_hung_learner_replaced_before_its_liveliness_expires(topology):
    """A learner hangs (SIGSTOP) and a resumed replacement comes up while the hung one's liveliness
    token still stands, so the actors never see the learner go: Zenoh merges the two tokens of one
    key. The actors must notice the new learner by its credits (their seq restarts) and resync."""
    session = topology.session()
    learner_key = keys.alive_key(RUN, "learner", "learner")
    events: list[bool] = []
    watcher = bus.watch_alive(session, learner_key, lambda key, alive: events.append(alive))
    try:
        m = MetricsTap(session)
        # The hung learner announces a 2-minute lease: the router keeps its link (and its token) that long
        # after it stops answering, so the replacement surely comes up while the old token stands.
        long_lease = topology.tmp / "long-lease.json5"
        long_lease.write_text('{ transport: { link: { tx: { lease: 120000 } } }, '
                              'scouting: { multicast: { enabled: false } } }')
        topology.start("learner", "learner", SPF_BUS__CONFIG_FILE=str(long_lease))
        topology.start("actor-0", "actor", "--id", "0")
        ckpt = topology.tmp / "ckpt" / RUN / "latest.pt"
        assert wait_until(lambda: ckpt.exists() and m.reached("env_steps", 1500), 120), topology.log("learner")
        topology.procs["learner"].send_signal(signal.SIGSTOP)
        seen = len(events)
        topology.start("learner-2", "learner", "--resume")
        assert wait_until(lambda: "learner: run" in topology.log("learner-2"), 60), topology.log("learner-2")
        assert False not in events[seen:], "the hung learner's token expired before the replacement came up"
        topology.procs["learner"].send_signal(signal.SIGKILL)
        topology.procs["learner"].wait(10)
        assert topology.wait("learner-2", 240) == 0, topology.log("learner-2") + topology.log("actor-0")
        assert topology.wait("actor-0", 30) == 0, topology.log("actor-0")
        extra = load_checkpoint(ckpt)["extra"]
        assert extra["env_steps"] == 4000 and extra["actors"]["0"][1] == 4000
        assert "a new learner" in topology.log("actor-0"), topology.log("actor-0")
    finally:
        watcher.undeclare()
        session.close()


@pytest.mark.parametrize("topology", [4000], indirect=True)
def test_router_restart_services_reconnect_and_finish(topology):
    topology.start("learner", "learner")
    topology.start("actor-0", "actor", "--id", "0")
    ckpt = topology.tmp / "ckpt" / RUN / "latest.pt"
    assert wait_until(ckpt.exists, 120), topology.log("learner")
    topology.procs["router"].send_signal(signal.SIGKILL)
    topology.procs["router"].wait(10)
    time.sleep(2.0)  # the outage itself: services keep retrying while no router listens
    topology.start_router()
    assert topology.wait("learner", 240) == 0, topology.log("learner")[-3000:]
    assert topology.wait("actor-0", 30) == 0, topology.log("actor-0")[-3000:]
    assert load_checkpoint(ckpt)["extra"]["env_steps"] == 4000


def spf_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


EVAL_OFTEN = overrides(eval_interval=1000)


@pytest.mark.parametrize("topology", [6000], indirect=True)  # room for the second recorder to come up before the end
def test_recorder_sigkill_file_recovers_and_a_restarted_recorder_opens_a_new_file(topology):
    logs = topology.tmp / "logs"
    session = topology.session()
    try:
        m = MetricsTap(session)
        topology.start("recorder", "recorder")
        assert wait_until(lambda: list(logs.glob("*.mcap")), 60), topology.log("recorder")
        topology.start("learner", "learner", SPF_AGENT__OVERRIDES=EVAL_OFTEN)
        topology.start("actor-0", "actor", "--id", "0")
        assert wait_until(lambda: m.reached("env_steps", 2000), 120), topology.log("learner")
        topology.procs["recorder"].send_signal(signal.SIGKILL)
        topology.procs["recorder"].wait(10)
        topology.start("recorder-2", "recorder")
        assert topology.wait("learner", 240) == 0, topology.log("learner")
        assert topology.wait("recorder-2", 30) == 0, topology.log("recorder-2")
    finally:
        session.close()
    first, second = sorted(logs.glob("*.mcap"), key=lambda p: p.stat().st_mtime)
    fixed = topology.tmp / "fixed.mcap"
    out = spf_cli("recover", str(first), "-o", str(fixed))
    assert out.returncode == 0, out.stdout + out.stderr
    out = spf_cli("inspect", str(fixed), str(second))
    assert out.returncode == 0, out.stderr
    assert "2 files" in out.stdout and "spf/faults2/transitions/0" in out.stdout
    plot = topology.tmp / "curves.png"
    out = spf_cli("plot", "curves", str(fixed), str(second), "-o", str(plot))
    assert out.returncode == 0 and plot.stat().st_size > 0, out.stdout + out.stderr
    from services.offline.curves import learning_curves

    (curve,) = learning_curves([fixed, second])
    assert curve.runs == 1  # two files of one run are one run, not two seeds
    assert curve.steps[0] <= 2000 and curve.steps[-1] == 6000  # evaluations from both files


@pytest.mark.parametrize("topology", [3000], indirect=True)
def test_unwritable_log_dir_is_reported_and_training_is_unharmed(topology):
    blocker = topology.tmp / "not-a-dir"
    blocker.write_text("a file where the log directory should be")
    topology.start("recorder", "recorder", SPF_RECORDER__LOG_DIR=str(blocker / "logs"))
    topology.start("learner", "learner")
    topology.start("actor-0", "actor", "--id", "0")
    assert topology.wait("recorder", 60) == ExitCode.RECORDING_UNWRITABLE
    assert "cannot record run faults2" in topology.log("recorder")
    assert topology.wait("learner", 240) == 0, topology.log("learner")
    assert load_checkpoint(topology.tmp / "ckpt" / RUN / "latest.pt")["extra"]["env_steps"] == 3000


SOAK_SECONDS = float(os.environ.get("SPF_SOAK_SECONDS", "20"))


@pytest.mark.timeout(SOAK_SECONDS + 300)
@pytest.mark.parametrize("topology", [10_000_000], indirect=True)
def test_soak_with_periodic_actor_kills(topology):
    """SPF_SOAK_SECONDS long (CI: 20 s, four kills; the issue's 10-minute soak: SPF_SOAK_SECONDS=600)."""
    duration = SOAK_SECONDS
    session = topology.session()
    try:
        tap = TransitionTap(session)
        m = start_training(topology, session)
        learner = topology.procs["learner"]
        assert wait_until(lambda: m.reached("rl_updates", 1), 120), topology.log("learner")
        t0, kills, peak_rss, restarts = time.monotonic(), 0, 0.0, 0
        while time.monotonic() - t0 < duration:
            time.sleep(min(15.0, duration / 4))
            victim = f"actor-{kills % 2}"
            running = [n for n, p in topology.procs.items() if n.startswith(victim) and p.poll() is None]
            for n in running:
                topology.procs[n].send_signal(signal.SIGKILL)
                topology.procs[n].wait(10)
            kills += 1
            restarts += 1
            topology.start(f"{victim}-r{restarts}", "actor", "--id", victim[-1])
            peak_rss = max(peak_rss, rss_mb(learner.pid))
        learner.send_signal(signal.SIGINT)  # a clean stop: checkpoint, broadcast stop
        assert learner.wait(120) == 0, topology.log("learner")
    finally:
        session.close()
    state = load_checkpoint(topology.tmp / "ckpt" / RUN / "latest.pt")
    extra = state["extra"]
    print(f"soak: {duration:.0f} s, {kills} actor kills, {extra['env_steps']} env steps, "
          f"peak learner RSS {peak_rss:.0f} MB, duplicates {m.value('duplicates'):.0f}, gaps {m.value('gaps'):.0f}")
    assert kills >= 3
    # Counted on the bus: the rows of every batch the test saw below the learner's expected seqs are the steps it
    # took and those of the batches it refused as sent under a voided grant (a killed actor's last ones, arriving
    # after its token went: the void skipped their seqs); any other refused batch never moves the expected seq.
    assert extra["env_steps"] == tap.below(extra["actors"]) - m.value("voided_steps")
    assert m.value("duplicates") == 0 and m.value("gaps") == 0
    assert peak_rss < 1500, f"learner RSS {peak_rss:.0f} MB"
    from spf_core.agent import make_agent
    from spf_core.config import RunConfig

    agent = make_agent(RunConfig.model_validate_json(state["agent"]["config"]), state["agent"]["obs_dim"],
                  state["agent"]["act_dim"], device="cpu")
    agent.load_state_dict_full(state["agent"])  # the final checkpoint loads
