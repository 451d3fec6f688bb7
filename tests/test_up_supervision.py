"""`spf up` under faults and strangers, as real subprocesses over a real Zenoh router.

- an actor SIGKILLed mid-run is restarted, the run reaches its budget, `spf up` exits 0 and
  reports one restart; the step counts from the MCAP, from the actors' own metrics and from the
  learner's checkpoint agree (three independent counts);
- into one run, by the endpoint `spf up` printed: the plain zenoh + msgpack actor of docs/wire.md
  (no spf imports) has its batches accepted; 20 ghost liveliness tokens each get at most one
  small grant; an actor id jumping its seq to 1e9 is refused without losing its next genuine batch;
  the run still reaches its budget.
"""
from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from services.protocol import bus, codec, keys, messages
from spf_core.checkpoint import load_checkpoint

pytestmark = pytest.mark.slow
DOC = Path(__file__).resolve().parents[1] / "docs" / "wire.md"
FIRST_GRANT = 64  # learner.first_grant's default


class SpfUp:
    """`spf up` in the background; its output lines collected; the endpoint it prints."""

    def __init__(self, run_dir: Path, run_id: str, steps: int, actors: int, *extra: str):
        self.run_dir, self.run_id = run_dir, run_id
        cmd = [sys.executable, "-m", "services.cli", "up", "--env", "Pendulum-v1", "--algo", "sac", "--aux", "raw",
               "--preset", "small", "--steps", str(steps), "--actors", str(actors), "--run-id", run_id,
               "--out", str(run_dir), "--set", f"train.warmup_steps={steps // 5}", "--set",
               f"train.eval_interval={steps}", "--set", "train.eval_episodes=1", *extra]
        env = dict(os.environ, OMP_NUM_THREADS="1", COLUMNS="200")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        self.lines: list[str] = []
        self.cond = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            with self.cond:
                self.lines.append(line.rstrip("\n"))
                self.cond.notify_all()

    def wait_line(self, prefix: str, timeout: float = 120) -> str:
        with self.cond:
            assert self.cond.wait_for(lambda: any(l.startswith(prefix) for l in self.lines)
                                      or self.proc.poll() is not None, timeout), self.output()
            found = [l for l in self.lines if l.startswith(prefix)]
        assert found, f"spf up printed no {prefix!r} line:\n{self.output()}"
        return found[0]

    def join_args(self) -> dict[str, str]:
        """The flags of the `spf actor` command `spf up` printed."""
        words = shlex.split(self.wait_line("join: ").removeprefix("join: "))
        assert words[:2] == ["spf", "actor"]
        return {k: v for k, v in zip(words[2::2], words[3::2])}

    def output(self) -> str:
        return "\n".join(self.lines)

    def finish(self, timeout: float) -> int:
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGINT)
            self.proc.wait(timeout=60)
            raise
        base = self.run_dir / self.run_id
        logs = {p.name: p.read_text()[-1500:] for p in (base / "logs").glob("*.log")}
        self.report = f"{self.output()[-3000:]}\n{logs}"
        return rc

    @property
    def base(self) -> Path:
        return self.run_dir / self.run_id


def client(endpoint: str):
    return bus.open_session(bus.BusConfig(mode="client", connect=[endpoint], connect_timeout_s=30))


def actor_pid(config_path: str, actor_id: str) -> int:
    """The pid of `spf up`'s actor process with this id (its command line names the run's config)."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            args = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        words = [a.decode(errors="replace") for a in args]
        if "actor" in words and config_path in words and words[words.index("--id") + 1:][:1] == [actor_id]:
            return int(entry.name)
    raise AssertionError(f"no actor {actor_id} process with config {config_path}")


def recorded_messages(mcap: Path):
    with open(mcap, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if channel.message_encoding == "msgpack":
                yield channel.topic, message


def test_an_actor_killed_mid_run_restarts_the_run_reaches_its_budget_and_three_counts_agree(tmp_path):
    steps, run = 2000, "killed"
    up = SpfUp(tmp_path, run, steps, 2)
    endpoint = up.join_args()["--connect"]
    session = client(endpoint)
    batches = threading.Semaphore(0)
    sub = bus.subscribe(session, keys.transitions_key(run, "0"), lambda key, payload: batches.release())
    try:
        for _ in range(2):  # actor 0 is delivering: the run is under way
            assert batches.acquire(timeout=240), up.output()
        os.kill(actor_pid(str(up.base / "service.json"), "0"), signal.SIGKILL)
        rc = up.finish(timeout=480)
    finally:
        sub.undeclare()
        session.close()
    assert rc == 0, up.report
    assert re.search(r"restarts: 1 \{'actor-0': 1\}", up.output()), up.report

    learner = load_checkpoint(up.base / "checkpoints" / "latest.pt")["extra"]
    (mcap,) = up.base.glob("*.mcap")
    rows: dict[tuple[str, int], int] = {}
    last_metrics: dict[str, dict] = {}
    for topic, message in recorded_messages(mcap):
        _, stream, who = keys.parse_key(topic)
        if stream == "transitions":
            batch = codec.decode(message.data, messages.TransitionBatch, run)
            rows[(who, batch.header.seq)] = batch.n
        elif stream == "metrics" and (who.startswith("actor-") or who == keys.LEARNER_SERVICE):
            last_metrics[who] = codec.decode(message.data, messages.Metrics, run).values
    # the killed actor's batches still on the way when its token went are on the wire but refused as voided
    from_mcap = sum(rows.values()) - int(last_metrics.pop(keys.LEARNER_SERVICE)["voided_steps"])
    from_actors = sum(int(v["sent_steps"]) for v in last_metrics.values())
    assert set(last_metrics) == {"actor-0", "actor-1"}
    assert (from_mcap, from_actors, learner["env_steps"]) == (steps, steps, steps), up.report


def test_a_docs_only_actor_joins_while_ghosts_and_a_seq_jump_cannot_stall_the_run(tmp_path):
    steps, run = 1500, "strangers"
    up = SpfUp(tmp_path, run, steps, 1)
    joined = up.join_args()
    endpoint, run_id = joined["--connect"], joined["--run-id"]
    assert run_id == run
    snippet = re.search(r"## An actor with zenoh and msgpack only.*?```python\n(.*?)```", DOC.read_text(),
                        re.S).group(1)
    assert "services" not in snippet and "spf_core" not in snippet  # someone else's script: no project imports
    script = snippet.replace('ENDPOINT, RUN, ME = "tcp/127.0.0.1:7447", "my-run", "outside"',
                             f'ENDPOINT, RUN, ME = "{endpoint}", "{run}", "outside"')
    script = script.replace("time.monotonic() + 60", "time.monotonic() + 600").replace("timeout=60)", "timeout=600)")
    assert endpoint in script
    outside = subprocess.Popen([sys.executable, "-u", "-c", script], stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))

    session = client(endpoint)
    most_granted: dict[str, int] = {}
    lock = threading.Lock()
    evil_granted = threading.Event()

    def on_credits(key: str, payload: bytes) -> None:
        msg = codec.decode(payload, messages.Credits, run)
        with lock:
            most_granted[msg.actor] = max(most_granted.get(msg.actor, 0), msg.granted)
        if msg.actor == "evil" and msg.granted > 0:
            evil_granted.set()

    credits = bus.subscribe(session, keys.credits_wildcard(run), on_credits)
    tokens = [bus.declare_alive(session, keys.alive_key(run, "actor", f"ghost-{i}")) for i in range(20)]
    tokens.append(bus.declare_alive(session, keys.alive_key(run, "actor", "evil")))
    evil = bus.data_publisher(session, keys.transitions_key(run, "evil"))
    try:
        assert evil_granted.wait(240), up.output()
        assert bus.wait_for_subscriber(evil, 30)

        def batch(seq: int) -> bytes:
            return codec.encode(messages.TransitionBatch(
                messages.Header(run, "evil", seq, time.time()), policy_version=-1, first_step=0,
                obs=np.zeros((1, 3)), act=np.zeros((1, 1)), rew=np.zeros(1), next_obs=np.zeros((1, 3)),
                terminated=np.zeros(1, bool), truncated=np.zeros(1, bool), episode=np.zeros(1, np.int64)))

        evil.put(batch(10**9))  # refused: no sender could reach that seq under its grant
        evil.put(batch(0))  # the genuine next batch is still taken
        rc = up.finish(timeout=480)
        out, _ = outside.communicate(timeout=120)
    finally:
        for token in tokens:
            token.undeclare()
        credits.undeclare()
        session.close()
        if outside.poll() is None:
            outside.kill()
    assert rc == 0, up.report
    learner = load_checkpoint(up.base / "checkpoints" / "latest.pt")["extra"]
    assert learner["env_steps"] == steps, up.report
    held = re.search(r"the learner holds (\d+)", out)
    assert held and int(held.group(1)) > 0, out
    assert learner["actors"]["outside"][1] > 0  # (stream, received, next seq): its batches were accepted
    received, next_seq = learner["actors"]["evil"][1:]
    # one row taken (seq 0); the 1e9 seq never moved the count (a lapse of evil's unspent grant, on a slow machine,
    # may void it, which skips the seqs that grant allowed: still far from 1e9)
    assert received == 1 and 1 <= next_seq < 10**6, (received, next_seq)
    ghosts = {a: g for a, g in most_granted.items() if a.startswith("ghost-")}
    assert len(ghosts) == 20 and all(g <= FIRST_GRANT for g in ghosts.values()), ghosts
    (mcap,) = up.base.glob("*.mcap")
    final = [codec.decode(m.data, messages.Metrics, run).values for t, m in recorded_messages(mcap)
             if t == keys.metrics_key(run, "learner")][-1]
    assert final["implausible_seq"] >= 1 and final["env_steps"] == steps
    print(f"strangers: ghosts' most credit {max(ghosts.values())}, evil {learner['actors']['evil']}, outside "
          f"{learner['actors']['outside']}, learner counts " + str({k: final[k] for k in (
              "env_steps", "implausible_seq", "over_credit", "lapsed", "wrong_sender", "gaps", "duplicates")}))
