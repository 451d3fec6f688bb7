"""The per-identity ACL (`spf credentials`, services/protocol/acl.py) against a real Zenoh router.

An attacker holding one actor's credential ("actor-0") tries everything the issue's attack table
lists: putting on another actor's transitions, episodes and metrics keys, forging the learner's
metrics, credits, weights and control, declaring another actor's or ghost liveliness tokens,
subscribing to everything. Every forged message is followed by a genuine fence message from the same
session; once the fence arrives, anything forwarded before it would have arrived too (one link, in
order), so "not forwarded" is checked without sleeping.
"""
from __future__ import annotations

import json
import socket
import threading

import pytest
import zenoh

from services.protocol import acl, bus, keys

RUN = "acl"


class TokensSeen:
    """Liveliness keys reported to one watcher (a callback for bus.watch_alive), with a condition to wait on."""

    def __init__(self) -> None:
        self.keys: list[str] = []
        self.cond = threading.Condition()

    def __call__(self, key: str, up: bool) -> None:
        with self.cond:
            self.keys.append(key)
            self.cond.notify_all()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Seen:
    """Samples received by one subscriber, with a condition to wait on."""

    def __init__(self) -> None:
        self.keys: list[tuple[str, bytes]] = []
        self.cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.keys.append((str(sample.key_expr), sample.payload.to_bytes()))
            self.cond.notify_all()

    def wait_for(self, payload: bytes, timeout: float = 10.0) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: any(p == payload for _, p in self.keys), timeout)

    def payloads(self) -> set[bytes]:
        with self.cond:
            return {p for _, p in self.keys}


@pytest.fixture
def router(tmp_path, request):
    """A router with the generated config for actors 0 and 1 (envs per actor: the test's `envs` param, default 1);
    yields a login function."""
    envs = getattr(request, "param", 1)
    port = free_port()
    creds = tmp_path / "credentials.txt"
    creds.write_text(acl.credentials(["0", "1"]))
    passwords = dict(line.split(":", 1) for line in creds.read_text().split())
    path = tmp_path / "router.json5"
    path.write_text(acl.router_config(["0", "1"], f"tcp/127.0.0.1:{port}", dictionary_file=str(creds), envs=envs))
    sessions: list[zenoh.Session] = []

    def login(user: str) -> zenoh.Session:
        session = bus.open_session(bus.BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"], user=user,
                                                 password=passwords[user], connect_timeout_s=5))
        sessions.append(session)
        return session

    with zenoh.open(zenoh.Config.from_file(str(path))):
        try:
            yield login
        finally:
            for session in sessions:
                session.close()


def put_after_match(session: zenoh.Session, key: str, payload: bytes, must_match: bool = True) -> None:
    publisher = session.declare_publisher(key)
    if must_match:
        assert bus.wait_for_subscriber(publisher, 10.0), f"nobody subscribed to {key}"
    publisher.put(payload)
    publisher.undeclare()


def test_generated_config_loads_with_one_user_and_policy_per_actor(tmp_path):
    config = json.loads(acl.router_config(["0", "1", "remote-1"]).split("\n", 6)[-1])
    users = {u for s in config["access_control"]["subjects"] for u in s["usernames"]}
    assert users == {"learner", "recorder", "actor-0", "actor-1", "actor-remote-1"}
    assert {p["id"] for p in config["access_control"]["policies"]} == users
    path = tmp_path / "router.json5"
    path.write_text(acl.router_config(["0"]))
    zenoh.Config.from_file(str(path))  # Zenoh accepts every field


def test_an_actor_identity_can_put_only_on_its_own_keys(router):
    learner, recorder = router("learner"), router("recorder")
    attacker, other = router("actor-0"), router("actor-1")
    at_learner, at_recorder, at_other = Seen(), Seen(), Seen()
    subs = [learner.declare_subscriber(f"spf/{RUN}/transitions/*", at_learner),
            learner.declare_subscriber(f"spf/{RUN}/control", at_learner),
            recorder.declare_subscriber("spf/**", at_recorder),
            other.declare_subscriber(f"spf/{RUN}/credits/1", at_other),
            other.declare_subscriber(f"spf/{RUN}/weights", at_other)]
    forged = [(f"spf/{RUN}/transitions/1", b"forged-transitions"), (f"spf/{RUN}/episodes/1", b"forged-episode"),
              (f"spf/{RUN}/metrics/actor-1", b"forged-actor-metrics"), (f"spf/{RUN}/metrics/learner", b"forged-lm"),
              (f"spf/{RUN}/credits/1", b"forged-credits"), (f"spf/{RUN}/weights", b"forged-weights"),
              (f"spf/{RUN}/control", b"forged-stop"), (f"spf/{RUN}/trace", b"forged-trace"),
              (f"spf/{RUN}/config", b"forged-config"), (f"spf/{RUN}/transitions/1-0", b"forged-env-stream"),
              (f"spf/{RUN}/transitions/0-3", b"undeclared-env-stream"), (f"spf/{RUN}/transitions/0-$*", b"wildcard")]
    for key, payload in forged:
        put_after_match(attacker, key, payload, must_match=False)
    put_after_match(attacker, f"spf/{RUN}/transitions/0", b"own-transitions")
    put_after_match(attacker, f"spf/{RUN}/metrics/actor-0", b"own-metrics")
    put_after_match(learner, f"spf/{RUN}/credits/1", b"learner-credits")
    put_after_match(learner, f"spf/{RUN}/control", b"learner-stop")
    assert at_learner.wait_for(b"own-transitions") and at_recorder.wait_for(b"own-metrics")
    assert at_other.wait_for(b"learner-credits") and at_learner.wait_for(b"learner-stop")
    seen = at_learner.payloads() | at_recorder.payloads() | at_other.payloads()
    assert not seen & {p for _, p in forged}, "a forged message was forwarded"
    for sub in subs:
        sub.undeclare()


def test_an_actor_identity_cannot_subscribe_to_others_or_declare_their_tokens(router):
    learner, attacker, honest = router("learner"), router("actor-0"), router("actor-1")
    spy, mine, at_learner = Seen(), Seen(), Seen()
    subs = [attacker.declare_subscriber("spf/**", spy),  # denied by the router: it sees nothing through it
            attacker.declare_subscriber(f"spf/{RUN}/credits/0", mine),  # its own credits: allowed
            learner.declare_subscriber(f"spf/{RUN}/transitions/*", at_learner)]
    put_after_match(honest, f"spf/{RUN}/transitions/1", b"honest-transitions")
    assert at_learner.wait_for(b"honest-transitions")  # the router has forwarded it (to whoever may have it) ...
    put_after_match(learner, f"spf/{RUN}/credits/0", b"credits-for-0")
    assert mine.wait_for(b"credits-for-0")  # ... before this, on the attacker's one link
    assert spy.payloads() <= {b"credits-for-0"}, spy.payloads()  # only what its own subscription may see

    tokens_seen = TokensSeen()
    watch = bus.watch_alive(learner, f"spf/{RUN}/alive/actor/*", tokens_seen)
    alive, cond = tokens_seen.keys, tokens_seen.cond
    ghosts = [bus.declare_alive(attacker, f"spf/{RUN}/alive/actor/ghost-{i}") for i in range(20)]
    ghosts.append(bus.declare_alive(attacker, f"spf/{RUN}/alive/actor/1"))
    fence = bus.declare_alive(attacker, f"spf/{RUN}/alive/actor/0")
    with cond:
        assert cond.wait_for(lambda: f"spf/{RUN}/alive/actor/0" in alive, 10.0)
        assert alive == [f"spf/{RUN}/alive/actor/0"], alive  # no ghost, no other actor's token
    for entity in (*subs, watch, fence, *ghosts):
        entity.undeclare()


def test_the_deploy_config_is_the_generated_one_for_the_example_credentials():
    """deploy/zenoh-router-auth.json5 is `spf credentials`' output for the users of credentials.txt.example."""
    from pathlib import Path

    deploy = Path(__file__).resolve().parents[1] / "deploy"
    users = [line.split(":", 1)[0] for line in (deploy / "credentials.txt.example").read_text().split()]
    ids = [keys.actor_of_service(u) for u in users if keys.actor_of_service(u)]
    assert users == ["learner", "recorder", *(acl.actor_user(a) for a in ids)]
    assert (deploy / "zenoh-router-auth.json5").read_text() == acl.router_config(ids)


def test_the_deploy_compose_override_is_the_generated_one_for_the_example_compose_actors():
    """deploy/docker-compose.auth.yml is `spf credentials --actors 4`' override: one service and login per actor."""
    from pathlib import Path

    from services import compose_auth

    deploy = Path(__file__).resolve().parents[1] / "deploy"
    text = (deploy / "docker-compose.auth.yml").read_text()
    assert text == compose_auth.compose_override(["0", "1", "2", "3"])
    for a in "0123":
        assert f"  actor-{a}:\n" in text and f"SPF_BUS__USER: actor-{a}\n" in text and f"SPF_ACTOR_{a}_PASSWORD" in text


def test_password_variables_name_the_user_and_refuse_a_clash():
    from services import compose_auth

    assert compose_auth.password_variable("actor-gpu-box-1") == "SPF_ACTOR_GPU_BOX_1_PASSWORD"
    assert compose_auth.env_file("learner:a-b\nactor-0:x:y\n") == "SPF_LEARNER_PASSWORD=a-b\nSPF_ACTOR_0_PASSWORD=x:y\n"
    with pytest.raises(ValueError, match="share the variable"):
        compose_auth.compose_override(["a-b", "a_b"])


@pytest.mark.parametrize("router", [4], indirect=True)
def test_an_identity_with_k_envs_gets_exactly_k_streams_however_many_it_declares(router):
    """spf credentials --envs-per-actor 4: actor-0 may use 0-0 .. 0-3; its 20 tokens and puts beyond them
    (0-4 .., 0-p, the plain 0, a wildcard) never reach the learner, so it cannot take more than 4 windows."""
    learner, attacker = router("learner"), router("actor-0")
    at_learner = Seen()
    sub = learner.declare_subscriber(f"spf/{RUN}/transitions/*", at_learner)
    for key in ("0-4", "0-19", "0-p", "0", "0-$*"):
        put_after_match(attacker, f"spf/{RUN}/transitions/{key}", f"beyond-{key}".encode(), must_match=False)
    put_after_match(attacker, f"spf/{RUN}/transitions/0-3", b"own-env-3")
    assert at_learner.wait_for(b"own-env-3")
    assert at_learner.payloads() == {b"own-env-3"}, at_learner.payloads()

    tokens_seen = TokensSeen()
    watch = bus.watch_alive(learner, f"spf/{RUN}/alive/actor/*", tokens_seen)
    alive, cond = tokens_seen.keys, tokens_seen.cond
    tokens = [bus.declare_alive(attacker, f"spf/{RUN}/alive/actor/0-{i}") for i in range(4, 20)]
    tokens.append(attacker.liveliness().declare_token(f"spf/{RUN}/alive/actor/0-$*"))
    tokens += [bus.declare_alive(attacker, f"spf/{RUN}/alive/actor/0-{i}") for i in range(4)]  # the last: a fence
    allowed = {f"spf/{RUN}/alive/actor/0-{i}" for i in range(4)}
    with cond:  # the live tokens may come as liveliness history, in any order: wait for all four allowed ones
        assert cond.wait_for(lambda: allowed <= set(alive), 10.0), alive
        assert set(alive) == allowed, alive
    for entity in (sub, watch, *tokens):
        entity.undeclare()
