"""Late joiners, wrong-shape weights and bad messages, against real service processes on a real router."""
from __future__ import annotations

import re
import threading

import msgpack
import numpy as np
import pytest

from services.protocol import bus, codec, errors, keys, messages
from spf_core.agent import make_policy, policy_tensors
from spf_core.checkpoint import load_checkpoint
from spf_core.config import make_config
from tests.topology import Topology, wait_until

pytestmark = pytest.mark.slow
RUN = "faults"
AGENT = {"SPF_AGENT__ENV": "Pendulum-v1", "SPF_AGENT__ALGO": "sac", "SPF_AGENT__AUX": "raw",
         "SPF_AGENT__PRESET": "small", "SPF_AGENT__STEPS": "6000",
         "SPF_AGENT__OVERRIDES": '{"train": {"warmup_steps": 500, "eval_interval": 100000, "eval_episodes": 1},'
                                 ' "sac": {"utd": 0.25}}'}  # paced, at a quarter of the 1:1 update cost


class Tap:
    """A test-side session recording decoded messages of the run."""

    def __init__(self, session):
        self.lock = threading.Lock()
        self.first_version: dict[str, int] = {}
        self.actor_metrics: dict[str, dict] = {}
        self.learner_metrics: dict = {}
        self.weights_version = 0
        self.subs = [bus.subscribe(session, keys.run_wildcard(RUN), self.on_message)]

    def on_message(self, key: str, payload: bytes) -> None:
        try:
            _, stream, who = keys.parse_key(key)
        except ValueError:
            return
        with self.lock:
            try:
                if stream == "transitions":
                    batch = codec.decode(payload, messages.TransitionBatch, RUN)
                    self.first_version.setdefault(who, batch.policy_version)
                elif stream == "metrics" and who == "learner":
                    self.learner_metrics = codec.decode(payload, messages.Metrics, RUN).values
                elif stream == "metrics":
                    self.actor_metrics[who] = codec.decode(payload, messages.Metrics, RUN).values
                elif stream == "weights":
                    self.weights_version = codec.decode(payload, messages.Weights, RUN).version
            except errors.WireError:
                pass  # the tests' own bad messages


def valid_batch(sender: str, seq: int, obs_dim: int = 3, run: str = RUN, n: int = 4) -> messages.TransitionBatch:
    obs = np.zeros((n, obs_dim), np.float32)
    return messages.TransitionBatch(messages.Header(run, sender, seq, 0.0), policy_version=0, first_step=0, obs=obs,
                                act=np.zeros((n, 1), np.float32), rew=np.zeros(n), next_obs=obs,
                                terminated=np.zeros(n, bool), truncated=np.zeros(n, bool),
                                episode=np.zeros(n, np.int64))


def bad_payloads() -> dict[str, bytes]:
    good = codec.encode(valid_batch("intruder", 0))
    wire_map = msgpack.unpackb(good)
    nan = dict(wire_map, rew={"dtype": "<f4", "shape": [4], "data": np.full(4, np.nan, np.float32).tobytes()})
    bomb = dict(wire_map, obs={"dtype": "<f4", "shape": [2**40, 3], "data": b""})
    return {"malformed": b"\x00not msgpack at all", "truncated": good[: len(good) // 2],
            "version": msgpack.packb(dict(wire_map, v=99)),
            "run": codec.encode(valid_batch("intruder", 1, run="other")),
            "shape": codec.encode(valid_batch("intruder", 2, obs_dim=5)), "nonfinite": msgpack.packb(nan),
            "too_large": msgpack.packb(bomb)}


@pytest.fixture
def topology(tmp_path):
    topo = Topology(tmp_path, RUN, AGENT)
    topo.start_router()
    yield topo
    topo.stop()


def test_late_actor_gets_weights_at_once_and_bad_input_is_counted_not_fatal(topology):
    session = topology.session()
    try:
        tap = Tap(session)
        topology.start("learner", "learner")
        topology.start("actor-0", "actor", "--id", "0")
        assert wait_until(lambda: tap.weights_version >= 3, 120), topology.log("learner") + topology.log("actor-0")

        topology.start("actor-late", "actor", "--id", "late")
        assert wait_until(lambda: "late" in tap.first_version, 60), topology.log("actor-late")
        assert tap.first_version["late"] >= 1, "a late actor must act with the current weights from its first batch"
        assert tap.first_version["0"] == -1

        # Weights of another shape (an 11-dim task) on the weights key: the actors refuse them, clearly.
        bad = messages.Weights(messages.Header(RUN, "learner", 0, 0.0), version=10_000, updates=0, env_steps=0,
                               obs_dim=11, act_dim=3, algo="sac", aux="raw",
                               tensors={"actor.net.0.weight": np.zeros((64, 11))})
        session.put(keys.weights_key(RUN), codec.encode(bad))
        for kind, payload in bad_payloads().items():
            session.put(keys.transitions_key(RUN, "intruder"), payload)
        session.put(keys.transitions_key(RUN, "stranger"), codec.encode(valid_batch("stranger", 0)))  # no credit
        # Keys with wildcard chunks: Zenoh delivers both to the learner, which must refuse them, not die.
        session.put(f"{keys.run_prefix(RUN)}/transitions/1-$*", codec.encode(valid_batch("1", 0)))
        wildcard_token = session.liveliness().declare_token(f"{keys.run_prefix(RUN)}/alive/actor/1-$*")

        assert topology.wait("learner", 180) == 0, topology.log("learner")
        assert topology.wait("actor-0", 30) == 0
        assert topology.wait("actor-late", 30) == 0
        log = topology.log("actor-0")
        assert "weights v10000 for obs dim 11 / act dim 3, env has 3 / 1" in log, log[-2000:]
        wildcard_token.undeclare()
        m = tap.learner_metrics
        for kind in bad_payloads():
            assert m[f"rejected_{kind}"] >= 1, (kind, m)
        assert m["rejected_key"] >= 2, m  # the wildcard put and the wildcard token
        assert m["over_credit"] == 1
        assert m["env_steps"] == 6000 and m["gaps"] == 0 and m["duplicates"] == 0
        state = load_checkpoint(topology.tmp / "ckpt" / RUN / "latest.pt")
        assert state["extra"]["env_steps"] == 6000
        assert all(np.isfinite(v.numpy()).all() for v in state["agent"]["modules"].values() if v.is_floating_point())
        assert state["extra"]["actors"]["stranger"][1] == 0  # known, but nothing of it stored
    finally:
        session.close()


def pendulum_weights(version: int) -> messages.Weights:
    """Valid weights for the actors of AGENT (SAC, raw states, small preset, Pendulum: obs 3, act 1)."""
    policy = make_policy(make_config("Pendulum-v1", "sac", "raw", "small"), 3, 1)
    return messages.Weights(messages.Header(RUN, "learner", version, 0.0), version=version, updates=0, env_steps=0,
                            obs_dim=3, act_dim=1, algo="sac", aux="raw",
                        tensors={k: v.numpy() for k, v in policy_tensors(policy).items()})


def test_actor_spends_a_credit_only_with_the_weights_it_names(topology):
    """Credits.min_version: holding credit but not those weights, an actor waits, asks the learner's
    latest-weights queryable (their put was lost here: never made), and steps once it has them."""
    session = topology.session()
    stop = threading.Event()

    def grant() -> None:  # this test plays the learner: 200 steps, to be spent with weights v1 or newer
        stamp = messages.Stamper(RUN, "learner")
        while not stop.is_set():
            session.put(keys.credits_key(RUN, "0"), codec.encode(messages.Credits(
                stamp(), actor="0", granted=200, received_seq=-1, received_steps=0, min_version=1)))
            stop.wait(0.2)

    granter = threading.Thread(target=grant, daemon=True)
    try:
        tap = Tap(session)
        granter.start()
        topology.start("actor-0", "actor", "--id", "0")
        assert wait_until(lambda: "actor-0" in tap.actor_metrics, 60), topology.log("actor-0")
        assert not wait_until(lambda: "0" in tap.first_version, 2.0), "the actor stepped without the weights v1"
        assert tap.actor_metrics["actor-0"]["sent_steps"] == 0
        payload = codec.encode(pendulum_weights(1))

        def answer(query) -> None:
            with query:
                query.reply(keys.weights_key(RUN), payload)

        queryable = session.declare_queryable(keys.weights_key(RUN), answer)
        assert wait_until(lambda: tap.actor_metrics.get("actor-0", {}).get("sent_steps") == 200, 60), \
            (tap.actor_metrics, topology.log("actor-0"))
        assert tap.first_version["0"] == 1
        stop_message = messages.Control(messages.Header(RUN, "learner", 0, 0.0), command="stop", reason="test over")
        session.put(keys.control_key(RUN), codec.encode(stop_message))
        assert topology.wait("actor-0", 30) == 0, topology.log("actor-0")
        queryable.undeclare()
    finally:
        stop.set()
        granter.join(5)
        session.close()


def test_a_clean_leave_delivers_its_last_partial_batch_and_voids_nothing(topology):
    """SIGTERM mid-batch (1000-row batches, within a 50,000-step warm-up grant): the actor sends its partial batch
    and waits for the learner's grant to count it before its token goes. Its closing line says every step was
    delivered and none voided, and the learner holds exactly those steps with none voided (before: the partial
    batch was never sent, so the actor had stepped more than it sent)."""
    warmup = {"SPF_AGENT__STEPS": "100000",
              "SPF_AGENT__OVERRIDES": '{"train": {"warmup_steps": 50000, "eval_interval": 100000, "eval_episodes": 1}}'}
    session = topology.session()
    try:
        tap = Tap(session)
        topology.start("learner", "learner", **warmup)
        actor = topology.start("actor-0", "actor", "--id", "0", **warmup, SPF_ACTOR__BATCH="1000")
        service = keys.actor_service("0")
        assert wait_until(lambda: tap.actor_metrics.get(service, {}).get("env_steps", 0) > 200, 120), \
            topology.log("actor-0")
        actor.terminate()
        assert topology.wait("actor-0", 60) == 0, topology.log("actor-0")
        line = re.findall(r"stopped after (\d+) env steps, (\d+) sent; (\d+) steps delivered \(the learner's count\), "
                          r"(\d+) voided", topology.log("actor-0"))
        assert line, topology.log("actor-0")[-2000:]
        stepped, sent, delivered, voided = map(int, line[-1])
        assert (stepped, sent, voided) == (delivered, delivered, 0)
        assert 64 < delivered < 50000  # stopped mid warm-up: the partial batch (1 in 1000 stops falls between batches)
        assert wait_until(lambda: tap.learner_metrics.get("env_steps") == delivered, 30), tap.learner_metrics
        assert tap.learner_metrics["voided_steps"] == 0
    finally:
        session.close()
