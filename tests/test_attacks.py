"""One valid actor credential against the per-identity auth router cannot take the learner down.

The attacker logs in as ``actor-1`` (credentials for 2 envs per actor: its ACL allows the streams
``1-0`` and ``1-1``, their transitions keys and liveliness tokens) while the honest ``actor-0`` trains SAC. Each recipe below once made
the learner exit 1 within a second (main at 5931d3e); now the router's ACL drops the first two
(it allows exactly the declared streams) and the learner refuses and counts the third, and the run
reaches its budget with the honest actor:

  - a transition batch put on the key ``transitions/1-$*`` (Zenoh delivers a put on a wildcard chunk)
  - a liveliness token ``alive/actor/1-$*``
  - a well-formed batch within its credit on its own env stream ``1-0`` with a reward of 3e38
"""
from __future__ import annotations

import threading

import numpy as np
import pytest

from services.protocol import acl, bus, codec, keys, messages
from tests.test_services_faults import valid_batch
from tests.topology import Topology, _port_open, wait_until

pytestmark = pytest.mark.slow
RUN = "attacked"
STEPS = 2000
RECIPE = {"SPF_AGENT__ENV": "Pendulum-v1", "SPF_AGENT__ALGO": "sac", "SPF_AGENT__AUX": "raw",
          "SPF_AGENT__PRESET": "small", "SPF_AGENT__STEPS": str(STEPS), "OMP_NUM_THREADS": "1",
          "SPF_AGENT__OVERRIDES": '{"train": {"warmup_steps": 300, "eval_interval": 100000, "eval_episodes": 1},'
                                  ' "sac": {"utd": 0.25}}'}


class LearnerMetrics:
    """The learner's latest metrics and the credits granted to one stream, as the recorder's login sees them."""

    def __init__(self, session, stream: str):
        self.lock = threading.Lock()
        self.values: dict = {}
        self.granted = 0
        self.subs = [bus.subscribe(session, keys.metrics_key(RUN, "learner"), self.on_metrics),
                     bus.subscribe(session, keys.credits_key(RUN, stream), self.on_credits)]

    def on_metrics(self, key: str, payload: bytes) -> None:
        with self.lock:
            self.values = codec.decode(payload, messages.Metrics, RUN).values

    def on_credits(self, key: str, payload: bytes) -> None:
        with self.lock:
            self.granted = max(self.granted, codec.decode(payload, messages.Credits, RUN).granted)


def test_one_actor_credential_cannot_kill_the_learner(tmp_path):
    creds = tmp_path / "credentials.txt"
    creds.write_text(acl.credentials(["0", "1"]))
    passwords = dict(line.split(":", 1) for line in creds.read_text().split())
    topo = Topology(tmp_path, RUN, {})
    (tmp_path / "router.json5").write_text(acl.router_config(["0", "1"], topo.endpoint, dictionary_file=str(creds),
                                                             envs=2))

    def login(user: str) -> bus.BusConfig:
        return bus.BusConfig(mode="client", connect=[topo.endpoint], user=user, password=passwords[user])

    def env_login(user: str) -> dict[str, str]:
        return {"SPF_BUS__USER": user, "SPF_BUS__PASSWORD": passwords[user]}

    sessions = []
    try:
        topo.start("router", "router", "--config", str(tmp_path / "router.json5"))
        assert wait_until(lambda: _port_open(topo.port), 30), topo.log("router")
        sessions.append(watcher := bus.open_session(login("recorder")))
        tap = LearnerMetrics(watcher, "1-0")
        topo.start("learner", "learner", **RECIPE, **env_login("learner"))
        topo.start("actor", "actor", "--envs", "2", **RECIPE, **env_login("actor-0"))
        assert wait_until(lambda: tap.values.get("env_steps", 0) >= 400, 120), topo.log("learner")

        sessions.append(attacker := bus.open_session(login("actor-1")))
        batch = valid_batch("1", 0, run=RUN)
        attacker.put(f"{keys.run_prefix(RUN)}/transitions/1-$*", codec.encode(batch))
        wildcard_token = attacker.liveliness().declare_token(f"{keys.run_prefix(RUN)}/alive/actor/1-$*")
        stream_token = bus.declare_alive(attacker, keys.alive_key(RUN, "actor", "1-0"))
        assert wait_until(lambda: tap.granted >= 4, 30), (tap.granted, topo.log("learner")[-2000:])
        huge = valid_batch("1-0", 0, run=RUN)
        huge = messages.TransitionBatch(huge.header, policy_version=0, first_step=0, obs=huge.obs, act=huge.act,
                                    rew=np.full(4, 3e38), next_obs=huge.next_obs, terminated=huge.terminated,
                                    truncated=huge.truncated, episode=huge.episode)
        attacker.put(keys.transitions_key(RUN, "1-0"), codec.encode(huge))

        assert topo.wait("learner", 240) == 0, topo.log("learner")[-3000:]
        assert topo.wait("actor", 60) == 0, topo.log("actor")[-2000:]
        wildcard_token.undeclare(), stream_token.undeclare()
    finally:
        for session in sessions:
            session.close()
        topo.stop()
    log = topo.log("learner")
    assert f"step budget reached at {STEPS} env steps" in log, log[-2000:]
    m = tap.values
    # The ACL allows exactly the declared streams 1-0 and 1-1, so the router drops the wildcard put and token
    # before any service sees them; without auth the learner refuses them itself (test_services_faults.py).
    assert m["rejected_key"] == 0, m
    assert m["rejected_out_of_range"] == 1, m
    assert m["nonfinite_updates"] == 0 and m["weights_refused"] == 0, m
    assert "refused a message from '1-0'" in log and "out_of_range: rew reaches 3e+38" in log, log[-3000:]
