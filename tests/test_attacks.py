"""One valid actor credential against the per-identity auth router: it cannot take the learner down,
nor more than its streams' share of the budget, and what it sends beyond its credit is refused and counted.

One run serves every test here (a module fixture). Credentials for 2 envs per actor: the attacker logs
in as ``actor-1``, whose ACL allows the streams ``1-0`` and ``1-1`` (their transitions keys, tokens and
credits), while the honest ``actor-0`` (streams ``0-0``, ``0-1``) trains SAC. Once both honest streams
have delivered a batch the attacker joins and, till the learner's stop:

  - the three recipes that once made the learner exit 1 within a second (main at 5931d3e): a batch put
    on the key ``transitions/1-$*`` and a liveliness token ``alive/actor/1-$*`` (Zenoh delivers both to
    whatever matches; the router's ACL drops them now), and a well-formed batch within its credit on
    ``1-0`` with a reward of 3e38 (the learner refuses and counts it);
  - tokens for 20 streams ``1-0 .. 1-19`` (the router passes its own two), and 3 more sessions on the
    same login declaring its two tokens again and silent subscribers on every key it may read;
  - it spends every grant on its two streams at once, in 1-row batches, and at its first grant on each
    sends one batch beyond any credit (``STEPS + 1`` rows) and one 1-row batch at a seq it cannot have
    reached; on ``1-0`` also a payload that is not msgpack and a batch in the name of ``0-0``.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
import pytest

from services.protocol import acl, bus, codec, keys, messages
from spf_core.checkpoint import load_checkpoint
from tests.test_services_faults import bad_payloads, valid_batch
from tests.topology import Topology, _port_open, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("attacks")]  # its tests share one attacked run (pytest -n)
RUN = "attacked"
STEPS = 2000
ENVS = 2  # env streams per identity (spf credentials --envs-per-actor)
HONEST, ATTACKER = acl.env_streams("0", ENVS), acl.env_streams("1", ENVS)
FIRST_GRANT = 64  # learner.first_grant's default
UNREACHABLE = 10**6  # seqs ahead of the expected one: beyond any grant (at most STEPS)
RECIPE = {"SPF_AGENT__ENV": "Pendulum-v1", "SPF_AGENT__ALGO": "sac", "SPF_AGENT__AUX": "raw",
          "SPF_AGENT__PRESET": "small", "SPF_AGENT__STEPS": str(STEPS), "OMP_NUM_THREADS": "1",
          "SPF_AGENT__OVERRIDES": '{"train": {"warmup_steps": 300, "eval_interval": 100000, "eval_episodes": 1},'
                                  ' "sac": {"utd": 0.25}}'}


class RunTap:
    """What the recorder's login sees of the learner: its latest metrics, the most actors it held alive at
    once, every stream it sent credits to with the largest grant and count of received steps seen, and whether
    every honest stream has delivered (``honest_delivered``)."""

    def __init__(self, session):
        self.lock = threading.Lock()
        self.values: dict = {}
        self.most_alive = 0
        self.granted: dict[str, int] = {}
        self.received: dict[str, int] = {}
        self.honest_delivered = threading.Event()
        self.subs = [bus.subscribe(session, keys.metrics_key(RUN, "learner"), self.on_metrics),
                     bus.subscribe(session, keys.credits_wildcard(RUN), self.on_credits)]

    def on_metrics(self, key: str, payload: bytes) -> None:
        values = codec.decode(payload, messages.Metrics, RUN).values
        with self.lock:
            self.values = values
            self.most_alive = max(self.most_alive, int(values["actors_alive"]))

    def on_credits(self, key: str, payload: bytes) -> None:
        msg = codec.decode(payload, messages.Credits, RUN)
        with self.lock:
            self.granted[msg.actor] = max(self.granted.get(msg.actor, 0), msg.granted)
            self.received[msg.actor] = max(self.received.get(msg.actor, 0), msg.received_steps)
            if all(self.received.get(s, 0) > 0 for s in HONEST):
                self.honest_delivered.set()


class GreedyAttacker:
    """Spends every grant of its streams at once in 1-row batches; at the first grant on each stream it
    also sends the batches the ledger must refuse (beyond credit, unreachable seq, 3e38 reward on the first)."""

    def __init__(self, session, streams: list[str]):
        self.cond = threading.Condition()
        self.granted = dict.fromkeys(streams, 0)
        self.sent = dict.fromkeys(streams, 0)  # rows sent within credit: all of them must be taken
        self.seq = dict.fromkeys(streams, 0)
        self.stopped = False
        self.publishers = {s: bus.data_publisher(session, keys.transitions_key(RUN, s)) for s in streams}
        self.subs = [*(bus.subscribe(session, keys.credits_key(RUN, s), self.on_credits) for s in streams),
                     bus.subscribe(session, keys.control_key(RUN), self.on_control)]
        self.thread = threading.Thread(target=self.run, daemon=True)

    def on_credits(self, key: str, payload: bytes) -> None:
        msg = codec.decode(payload, messages.Credits, RUN)
        with self.cond:
            self.granted[msg.actor] = max(self.granted[msg.actor], msg.granted)
            self.cond.notify_all()

    def on_control(self, key: str, payload: bytes) -> None:
        self.stop()

    def stop(self) -> None:
        with self.cond:
            self.stopped = True
            self.cond.notify_all()

    def put(self, stream: str, batch: messages.TransitionBatch | bytes) -> None:
        self.publishers[stream].put(batch if isinstance(batch, bytes) else codec.encode(batch))

    def refused_batches(self, stream: str) -> None:
        """Sent while it holds a grant (its first, FIRST_GRANT rows), at the seq it would use next."""
        seq = self.seq[stream]
        self.put(stream, valid_batch(stream, seq, run=RUN, n=STEPS + 1))  # over_credit: beyond any grant
        self.put(stream, valid_batch(stream, seq + UNREACHABLE, run=RUN, n=1))  # implausible_seq
        if stream == ATTACKER[0]:
            huge = valid_batch(stream, seq, run=RUN)  # 4 rows, within its credit: rejected_out_of_range
            self.put(stream, messages.TransitionBatch(
                huge.header, policy_version=0, first_step=0, obs=huge.obs, act=huge.act, rew=np.full(4, 3e38),
                next_obs=huge.next_obs, terminated=huge.terminated, truncated=huge.truncated, episode=huge.episode))
            self.put(stream, bad_payloads()["malformed"])  # rejected_malformed
            self.put(stream, valid_batch(HONEST[0], 0, run=RUN))  # wrong_sender: another stream's name on its key

    def run(self) -> None:
        if not all(bus.wait_for_subscriber(p, 120) for p in self.publishers.values()):
            return  # no learner subscribed: it sends nothing (and the share test finds it took nothing)
        while True:
            with self.cond:
                self.cond.wait_for(lambda: self.stopped or any(self.granted[s] > self.sent[s] for s in self.sent), 1.0)
                if self.stopped:
                    return
                room = {s: self.granted[s] - self.sent[s] for s in self.sent}
            for stream, rows in room.items():
                if rows > 0 and self.sent[stream] == 0:
                    self.refused_batches(stream)
                for _ in range(max(rows, 0)):
                    self.put(stream, valid_batch(stream, self.seq[stream], run=RUN, n=1))
                    self.seq[stream] += 1
                    self.sent[stream] += 1


@dataclass
class AttackedRun:
    learner_exit: int
    actor_exit: int
    log: str
    metrics: dict  # the learner's last metrics
    most_alive: int
    credited: set[str]
    received: dict[str, int]  # the final checkpoint's env steps per stream ...
    env_steps: int  # ... and in all
    honest_granted: int  # what the honest streams had been granted when the attacker declared its tokens
    attacker_sent: int  # rows the attacker sent within its credit


@pytest.fixture(scope="module")
def attacked(tmp_path_factory) -> AttackedRun:
    tmp = tmp_path_factory.mktemp("attacked")
    creds = tmp / "credentials.txt"
    creds.write_text(acl.credentials(["0", "1"]))
    passwords = dict(line.split(":", 1) for line in creds.read_text().split())
    topo = Topology(tmp, RUN, {})
    (tmp / "router.json5").write_text(acl.router_config(["0", "1"], topo.endpoint, dictionary_file=str(creds),
                                                        envs=ENVS))

    def login(user: str):
        session = bus.open_session(bus.BusConfig(mode="client", connect=[topo.endpoint], user=user,
                                                 password=passwords[user]))
        sessions.append(session)
        return session

    def env_login(user: str) -> dict[str, str]:
        return {"SPF_BUS__USER": user, "SPF_BUS__PASSWORD": passwords[user]}

    sessions, entities = [], []
    greedy = None
    try:
        topo.start("router", "router", "--config", str(tmp / "router.json5"))
        assert wait_until(lambda: _port_open(topo.port), 30), topo.log("router")
        tap = RunTap(login("recorder"))
        attacker, twins = login("actor-1"), [login("actor-1") for _ in range(3)]  # the same login, 4 sessions
        greedy = GreedyAttacker(attacker, ATTACKER)
        greedy.thread.start()  # it waits for the learner, then for credit: for its tokens, below
        for twin in twins:  # silent subscribers on every key it may read, 5 on each
            entities += [bus.subscribe(twin, key, lambda key, payload: None) for key in
                         (keys.weights_key(RUN), keys.control_key(RUN), *(keys.credits_key(RUN, s) for s in ATTACKER))
                         for _ in range(5)]
        topo.start("learner", "learner", **RECIPE, **env_login("learner"))
        topo.start("actor", "actor", "--envs", str(ENVS), **RECIPE, **env_login("actor-0"))
        assert tap.honest_delivered.wait(120), topo.log("learner")[-3000:]

        with tap.lock:  # the attacker joins: what the honest streams hold by now is theirs alone
            honest_granted = sum(tap.granted[s] for s in HONEST)
        prefix = keys.run_prefix(RUN)
        entities += [bus.declare_alive(attacker, keys.alive_key(RUN, "actor", f"1-{k}")) for k in range(20)]
        entities += [bus.declare_alive(twin, keys.alive_key(RUN, "actor", s)) for twin in twins for s in ATTACKER]
        entities.append(attacker.liveliness().declare_token(f"{prefix}/alive/actor/1-$*"))
        attacker.put(f"{prefix}/transitions/1-$*", codec.encode(valid_batch("1", 0, run=RUN)))

        learner_exit = topo.wait("learner", 240)
        actor_exit = topo.wait("actor", 60)
    finally:
        if greedy is not None:
            greedy.stop()
            greedy.thread.join(30)
        for session in sessions:  # its tokens and subscribers (kept referenced in entities) go with it
            session.close()
        topo.stop()
    ckpt = tmp / "ckpt" / RUN / "latest.pt"  # none if the learner died: the first test shows its log
    extra = load_checkpoint(ckpt)["extra"] if ckpt.exists() else {"actors": {}, "env_steps": 0}
    with tap.lock:
        return AttackedRun(learner_exit, actor_exit, topo.log("learner"), dict(tap.values), tap.most_alive,
                           set(tap.granted), received={a: int(r) for a, (_, r, _) in extra["actors"].items()},
                           env_steps=int(extra["env_steps"]), honest_granted=honest_granted,
                           attacker_sent=sum(greedy.sent.values()))


def test_one_actor_credential_cannot_kill_the_learner(attacked):
    log = attacked.log
    assert attacked.learner_exit == 0, log[-3000:]
    assert attacked.actor_exit == 0
    assert f"step budget reached at {STEPS} env steps" in log, log[-2000:]
    m = attacked.metrics
    # The ACL allows exactly the declared streams 1-0 and 1-1, so the router drops the wildcard put and token
    # before any service sees them; without auth the learner refuses them itself (test_services_faults.py).
    assert m["rejected_key"] == 0, m
    assert m["rejected_out_of_range"] == 1, m
    assert m["nonfinite_updates"] == 0 and m["weights_refused"] == 0, m
    assert "refused a message from '1-0'" in log and "out_of_range: rew reaches 3e+38" in log, log[-3000:]


def test_an_attacking_identity_takes_at_most_half_the_budget_beside_one_honest_identity(attacked):
    """The ACL gives each identity its K streams, and the ledger splits each grant's free steps equally (the
    remainder round robin) among the streams that deliver, whatever their speed: the greedy attacker's K streams
    get their K first grants, then in every split no more than the honest K streams (delivering within each
    lease: nothing lapsed) plus one leftover step each. What the honest streams held when the attacker's tokens
    came (H) is theirs alone. So honest >= H + split - K and taken <= K * FIRST_GRANT + split, with
    honest + taken = STEPS: the honest actor ends with at least (STEPS + H - K * FIRST_GRANT - K) / 2 steps,
    never below (STEPS - K) / 2 (H holds at least the honest first grants). Counts only, whatever the speeds."""
    received = attacked.received
    honest, taken = sum(received[s] for s in HONEST), sum(received[s] for s in ATTACKER)
    assert attacked.env_steps == honest + taken == STEPS, received
    assert attacked.metrics["lapsed"] == 0, attacked.metrics  # the honest streams kept their leases
    assert honest >= (STEPS + attacked.honest_granted - ENVS * FIRST_GRANT - ENVS) / 2, \
        (honest, taken, attacked.honest_granted)
    assert taken == attacked.attacker_sent, received  # every row it sent within credit was taken, none beyond
    assert taken > ENVS * FIRST_GRANT, received  # it did compete: it spent its first grants and got more


def test_what_one_credential_sends_beyond_its_credit_is_refused_counted_and_the_books_stay_at_the_streams(
        attacked):
    """Each of its refused batches is counted once, by kind (the honest actor sends none); its 20 tokens and its
    tokens declared again from 3 more sessions leave the learner with the 4 streams the ACL allows: no other
    id is in its books (the final checkpoint), gets credit messages or counts as alive."""
    m = attacked.metrics
    counts = {k: m[k] for k in ("over_credit", "over_credit_steps", "implausible_seq", "wrong_sender",
                                "rejected_malformed", "duplicates", "gaps", "lapsed", "inbox_dropped")}
    assert counts == {"over_credit": ENVS, "over_credit_steps": ENVS * (STEPS + 1), "implausible_seq": ENVS,
                      "wrong_sender": 1, "rejected_malformed": 1, "duplicates": 0, "gaps": 0, "lapsed": 0,
                      "inbox_dropped": 0}, counts
    streams = {*HONEST, *ATTACKER}
    assert set(attacked.received) == streams, attacked.received
    assert attacked.credited == streams, attacked.credited
    assert attacked.most_alive == len(streams), attacked.most_alive
