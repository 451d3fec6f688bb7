"""The Zenoh bus, on real sessions over loopback TCP (no mocks, no multicast)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from services.protocol import bus, codec, keys, messages
from tests.topology import free_port, wait_until

RUN = "bus-test"


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def listener(endpoint):
    session = bus.open_session(bus.BusConfig(listen=[endpoint]))
    yield session
    session.close()


@pytest.fixture
def connector(listener, endpoint):
    session = bus.open_session(bus.BusConfig(connect=[endpoint]))
    yield session
    session.close()


def batch(stamp: messages.Stamper, first_step: int, n: int = 64) -> messages.TransitionBatch:
    obs = np.full((n, 3), first_step, np.float32)
    return messages.TransitionBatch(
        stamp(), policy_version=0, first_step=first_step, obs=obs, act=np.zeros((n, 1)), rew=np.zeros(n),
        next_obs=obs, terminated=np.zeros(n, bool), truncated=np.zeros(n, bool), episode=np.zeros(n, np.int64))


def test_config_values_reach_zenoh_as_json5(endpoint):
    config = bus.zenoh_config(bus.BusConfig(mode="client", connect=[endpoint], user="alice", password="pw"))
    assert config.get_json("mode") == '"client"'
    assert endpoint in config.get_json("connect/endpoints")
    assert config.get_json("scouting/multicast/enabled") == "false"
    assert config.get_json("transport/auth/usrpwd/user") == '"alice"'


def test_config_file_is_the_base_and_explicit_fields_override_it(tmp_path, endpoint):
    path = tmp_path / "zenoh.json5"
    path.write_text('{ mode: "client", scouting: { multicast: { enabled: true } } }')
    config = bus.zenoh_config(bus.BusConfig(config_file=str(path), connect=[endpoint]))
    assert config.get_json("mode") == '"client"'
    assert config.get_json("scouting/multicast/enabled") == "true"
    assert endpoint in config.get_json("connect/endpoints")


def test_bad_config_is_refused_with_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="tcp/127.0.0.1:7447"):
        bus.BusConfig(connect=["127.0.0.1:7447"])
    with pytest.raises(ValueError, match="both user and password"):
        bus.BusConfig(user="alice")
    with pytest.raises(bus.BusError, match="config file"):
        bus.zenoh_config(bus.BusConfig(config_file=str(tmp_path / "missing.json5")))


def test_usrpwd_credentials_from_config_are_checked_by_the_listener(tmp_path, endpoint):
    users = tmp_path / "users.txt"
    users.write_text("alice:secret\n")
    server_config = tmp_path / "server.json5"
    server_config.write_text('{ transport: { auth: { usrpwd: { dictionary_file: "%s" } } } }' % users)
    server = bus.open_session(bus.BusConfig(mode="router", listen=[endpoint], config_file=str(server_config)))
    try:
        bus.open_session(bus.BusConfig(mode="client", connect=[endpoint], user="alice", password="secret")).close()
        with pytest.raises(bus.BusError):
            bus.open_session(bus.BusConfig(mode="client", connect=[endpoint], user="alice", password="wrong",
                                           connect_timeout_s=1))
    finally:
        server.close()


def test_client_without_router_fails_naming_the_endpoint():
    dead = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(bus.BusError, match=dead):
        bus.open_session(bus.BusConfig(mode="client", connect=[dead], connect_timeout_s=1))


def test_20k_transitions_in_batches_of_64_all_arrive_in_order(listener, connector):
    key = keys.transitions_key(RUN, "actor-0")
    inbox = bus.Inbox(connector, keys.transitions_wildcard(RUN), capacity=1024)
    publisher = bus.data_publisher(listener, key)
    assert bus.wait_for_subscriber(publisher, timeout=5.0)
    stamp = messages.Stamper(RUN, "actor-0")
    total, n = 20_000, 64
    start = time.perf_counter()
    for first_step in range(0, total, n):
        publisher.put(codec.encode(batch(stamp, first_step, min(n, total - first_step))))
    received: list[messages.TransitionBatch] = []
    while sum(b.n for b in received) < total:
        item = inbox.get(timeout=10.0)
        assert item is not None, f"only {sum(b.n for b in received)} of {total} transitions arrived"
        assert item[0] == key
        received.append(codec.decode(item[1], messages.TransitionBatch, RUN))
    elapsed = time.perf_counter() - start
    assert [b.header.seq for b in received] == list(range(len(received)))
    assert [b.first_step for b in received] == list(range(0, total, n))
    assert inbox.dropped == 0
    inbox.close()
    print(f"{total / elapsed:,.0f} transitions/s end to end (encode, put, receive, decode)")


def test_inbox_drops_and_counts_instead_of_blocking_zenoh_forever(listener, connector):
    key = keys.metrics_key(RUN, "learner")
    inbox = bus.Inbox(connector, key, capacity=2, full_wait_s=0.05)
    publisher = bus.data_publisher(listener, key)
    assert bus.wait_for_subscriber(publisher, timeout=5.0)
    for i in range(6):
        publisher.put(b"payload %d" % i)
    assert wait_until(lambda: inbox.dropped == 4)
    assert [payload for _, payload in inbox.drain()] == [b"payload 0", b"payload 1"]
    inbox.close()


def test_liveliness_token_is_seen_then_gone_when_its_session_closes(listener, endpoint):
    events: list[tuple[str, bool]] = []
    lock = threading.Lock()

    def on_change(key: str, alive: bool) -> None:
        with lock:
            events.append((key, alive))

    actor = bus.open_session(bus.BusConfig(connect=[endpoint]))
    key = keys.alive_key(RUN, "actor", "0")
    token = bus.declare_alive(actor, key)
    watcher = bus.watch_alive(listener, keys.alive_wildcard(RUN), on_change)
    assert wait_until(lambda: (key, True) in events), "existing token not reported (history)"
    actor.close()
    del token
    assert wait_until(lambda: (key, False) in events), "token still alive after its session closed"
    watcher.undeclare()


def test_late_subscriber_fetches_the_latest_value_at_once(listener, endpoint):
    key = keys.weights_key(RUN)
    latest = bus.LatestValue(listener, key)
    for version in range(3):
        latest.put(b"weights v%d" % version)
    late = bus.open_session(bus.BusConfig(connect=[endpoint]))
    try:
        assert bus.fetch_latest(late, key, timeout=5.0) == b"weights v2"  # None had nobody answered
    finally:
        late.close()
        latest.close()


def test_fetch_latest_is_none_when_nobody_serves_the_key(connector):
    assert bus.fetch_latest(connector, keys.weights_key("nobody-home"), timeout=0.3) is None


def test_in_process_router_relays_between_clients():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    router = threading.Thread(target=bus.run_router, args=([endpoint],), kwargs={"stop": stop}, daemon=True)
    router.start()
    try:
        config = bus.BusConfig(mode="client", connect=[endpoint])
        assert wait_until(lambda: _can_open(config))
        sender, receiver = bus.open_session(config), bus.open_session(config)
        got: list[bytes] = []
        bus.subscribe(receiver, keys.control_key(RUN), lambda key, payload: got.append(payload))
        publisher = bus.data_publisher(sender, keys.control_key(RUN))
        assert bus.wait_for_subscriber(publisher, timeout=5.0)
        publisher.put(b"stop")
        assert wait_until(lambda: got == [b"stop"])
        sender.close()
        receiver.close()
    finally:
        stop.set()
        router.join(5.0)
    assert not router.is_alive()


def _can_open(config: bus.BusConfig) -> bool:
    try:
        bus.open_session(config).close()
        return True
    except bus.BusError:
        return False


def test_tls_settings_go_to_zenoh_link_config_and_need_certificate_and_key_together():
    import pytest
    from pydantic import ValidationError

    cfg = bus.BusConfig(mode="client", connect=["tls/127.0.0.1:7447"], tls_root_ca="ca.pem", tls_certificate="a.pem",
                        tls_private_key="a-key.pem", tls_mtls=True)
    over = bus._config_overrides(cfg)
    assert over["transport/link/tls/root_ca_certificate"] == "ca.pem" and over["transport/link/tls/enable_mtls"] is True
    assert over["transport/link/tls/connect_certificate"] == "a.pem" == over["transport/link/tls/listen_certificate"]
    for bad in ({"tls_certificate": "a.pem"}, {"tls_private_key": "k.pem"}, {"tls_mtls": True}):
        with pytest.raises(ValidationError, match="tls_"):
            bus.BusConfig(**bad)
