"""Zenoh's TLS link with mutual TLS and the per-identity ACL over certificate common names, as `spf credentials
--tls` writes them: each certificate may do only its identity's part (measured against a real router), the
learner and an actor with certificates of the run's CA train to the budget over it, and an actor whose
certificate another CA signed cannot even open its session (exit 3)."""
from __future__ import annotations

import json

import pytest
import zenoh

from services.exit_codes import ExitCode
from services.protocol import bus, keys, tls
from tests.test_acl import Seen, put_after_match
from tests.topology import Topology, _port_open, free_port, wait_until

pytestmark = pytest.mark.slow
RUN = "tlsrun"
STEPS = 600
RECIPE = {"SPF_AGENT__ENV": "Pendulum-v1", "SPF_AGENT__ALGO": "sac", "SPF_AGENT__AUX": "raw",
          "SPF_AGENT__PRESET": "small", "SPF_AGENT__STEPS": str(STEPS), "OMP_NUM_THREADS": "1",
          "SPF_AGENT__OVERRIDES": '{"train": {"warmup_steps": 200, "eval_interval": 100000, "eval_episodes": 1},'
                                  ' "sac": {"utd": 0.25}}'}


def test_a_run_over_mutual_tls_trains_and_a_foreign_certificate_is_refused(tmp_path):
    ours, foreign = tmp_path / "tls", tmp_path / "foreign"
    tls.write_tls(ours, ["learner", "actor-0"], ["127.0.0.1"])
    tls.write_tls(foreign, ["actor-0"], ["127.0.0.1"])
    topo = Topology(tmp_path, RUN, {})
    endpoint = f"tls/127.0.0.1:{topo.port}"
    (tmp_path / "router.json5").write_text(tls.router_config(endpoint, ours, ["0"]))

    def tls_env(folder, identity: str) -> dict[str, str]:
        return {"SPF_BUS__CONNECT": json.dumps([endpoint]), "SPF_BUS__TLS_ROOT_CA": str(ours / "ca.pem"),
                "SPF_BUS__TLS_CERTIFICATE": str(folder / f"{identity}.pem"),
                "SPF_BUS__TLS_PRIVATE_KEY": str(folder / f"{identity}-key.pem"), "SPF_BUS__TLS_MTLS": "true",
                "SPF_BUS__CONNECT_TIMEOUT_S": "5"}

    try:
        topo.start("router", "router", "--config", str(tmp_path / "router.json5"))
        assert wait_until(lambda: _port_open(topo.port), 30), topo.log("router")
        topo.start("learner", "learner", **RECIPE, **tls_env(ours, "learner"))
        topo.start("actor", "actor", "--id", "0", **RECIPE, **tls_env(ours, "actor-0"))
        topo.start("rogue", "actor", "--id", "9", **RECIPE, **tls_env(foreign, "actor-0"))
        assert topo.wait("rogue", 60) == ExitCode.BUS_UNREACHABLE, topo.log("rogue")[-2000:]
        assert topo.wait("learner", 240) == 0, topo.log("learner")[-3000:]
        assert topo.wait("actor", 60) == 0, topo.log("actor")[-2000:]
    finally:
        topo.stop()
    assert f"step budget reached at {STEPS} env steps" in topo.log("learner")
    assert "cannot open Zenoh session" in topo.log("rogue")


def test_over_tls_each_certificate_does_only_its_identitys_part(tmp_path):
    """The router `spf credentials --tls` configures, on loopback: with actor-0's certificate nothing reaches
    the learner's, actor-1's or the recorder's subscribers on `control`, `credits/*`, `weights`, `trace`,
    `config`, the learner's metrics or actor 1's transitions (before, any certificate of the CA could put all of
    them); its own transitions do, and the learner's certificate's control, credits and weights do. Each forged
    put is followed by a genuine one on the same link (test_acl's fence), so nothing is waited for by time."""
    certs = tmp_path / "tls"
    tls.write_tls(certs, ["learner", "recorder", "actor-0", "actor-1"], ["127.0.0.1"])
    endpoint = f"tls/127.0.0.1:{free_port()}"
    config = tmp_path / "router.json5"
    config.write_text(tls.router_config(endpoint, certs, ["0", "1"]))
    sessions = []

    def connect(identity: str) -> zenoh.Session:
        sessions.append(bus.open_session(bus.BusConfig(
            mode="client", connect=[endpoint], tls_root_ca=str(certs / "ca.pem"), tls_mtls=True, connect_timeout_s=5,
            tls_certificate=str(certs / f"{identity}.pem"), tls_private_key=str(certs / f"{identity}-key.pem"))))
        return sessions[-1]

    run = "tlsacl"
    with zenoh.open(zenoh.Config.from_file(str(config))):
        try:
            learner, recorder, attacker, other = (connect(i) for i in ("learner", "recorder", "actor-0", "actor-1"))
            at_learner, at_recorder, at_other, at_attacker = Seen(), Seen(), Seen(), Seen()
            subs = [learner.declare_subscriber(keys.transitions_wildcard(run), at_learner),
                    learner.declare_subscriber(keys.control_key(run), at_learner),
                    recorder.declare_subscriber("spf/**", at_recorder),
                    other.declare_subscriber(keys.credits_key(run, "1"), at_other),
                    other.declare_subscriber(keys.weights_key(run), at_other),
                    other.declare_subscriber(keys.control_key(run), at_other),
                    attacker.declare_subscriber(keys.credits_key(run, "0"), at_attacker)]
            forged = {keys.control_key(run): b"forged-stop", keys.credits_key(run, "0"): b"forged-own-credits",
                      keys.credits_key(run, "1"): b"forged-credits", keys.weights_key(run): b"forged-weights",
                      keys.transitions_key(run, "1"): b"forged-transitions", keys.trace_key(run): b"forged-trace",
                      keys.config_key(run): b"forged-config", keys.metrics_key(run, "learner"): b"forged-metrics"}
            for key, payload in forged.items():
                put_after_match(attacker, key, payload, must_match=False)
            put_after_match(attacker, keys.transitions_key(run, "0"), b"own-transitions")
            for key, payload in ((keys.credits_key(run, "0"), b"learner-credits-0"),
                                 (keys.credits_key(run, "1"), b"learner-credits-1"),
                                 (keys.weights_key(run), b"learner-weights"), (keys.control_key(run), b"learner-stop")):
                put_after_match(learner, key, payload)
            assert at_learner.wait_for(b"own-transitions") and at_learner.wait_for(b"learner-stop")
            assert at_attacker.wait_for(b"learner-credits-0") and at_recorder.wait_for(b"learner-stop")
            assert all(at_other.wait_for(p) for p in (b"learner-credits-1", b"learner-weights", b"learner-stop"))
            assert at_recorder.wait_for(b"own-transitions")
            # (The attacker's own subscriber gets its own put on credits/0 locally, without the router: no one else.)
            seen = at_learner.payloads() | at_recorder.payloads() | at_other.payloads()
            assert not seen & set(forged.values()), sorted(seen & set(forged.values()))
            for sub in subs:
                sub.undeclare()
        finally:
            for session in sessions:
                session.close()
