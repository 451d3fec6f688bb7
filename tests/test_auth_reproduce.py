"""A run under the per-identity auth router, recorded by a recorder started alone and attacked with the actor's
own login, reproduces exactly.

The router runs `spf credentials`' config; learner, recorder and actor each log in as their own
identity (the actor takes its id from its login `actor-0`). The recorder gets only the run id and
its login, no recipe: its own defaults say HalfCheetah-v5 with the SPF auxiliary task, while the run
is Pendulum-v1 SAC without one. Before the actor starts, a second session on the actor's login puts,
on the actor's own key at the seqs the actor will use, in-credit batches the learner's own checks
refuse: a reward of 3e38, observations 5 wide (Pendulum's are 3) and a NaN reward, at seqs 0-2, and at
seq 3 a valid batch beyond any credit, which its ledger refuses. None moves the seq, so the actor's
batches at those seqs are the ones trained on. The recording must hold the learner's config (and its
trace, which only the learner's identity may put), and `spf reproduce` must end at identical weights
(taking the first wire-valid batch per seq, it crashed on the 5-wide one; taking the first that passes
the learner's value checks, it replayed the one beyond credit and came out DIFFERENT).
"""
from __future__ import annotations

import subprocess
import sys
import threading

import msgpack
import numpy as np
import pytest

from services.protocol import acl, bus, codec, keys, messages
from services.recording.reader import open_recording
from tests.test_services_faults import valid_batch
from tests.topology import Topology, _port_open, wait_until

pytestmark = pytest.mark.slow
STEPS = 800


def test_an_attacked_auth_run_recorded_by_a_recorder_started_alone_reproduces(tmp_path):
    creds = tmp_path / "credentials.txt"
    creds.write_text(acl.credentials(["0"]))
    passwords = dict(line.split(":", 1) for line in creds.read_text().split())
    topo = Topology(tmp_path, "authrepro", {})
    router_config = tmp_path / "router.json5"
    router_config.write_text(acl.router_config(["0"], topo.endpoint, dictionary_file=str(creds)))

    def login(user: str) -> dict[str, str]:
        return {"SPF_BUS__USER": user, "SPF_BUS__PASSWORD": passwords[user]}

    recipe = {"SPF_AGENT__ENV": "Pendulum-v1", "SPF_AGENT__ALGO": "sac", "SPF_AGENT__AUX": "raw",
              "SPF_AGENT__PRESET": "small", "SPF_AGENT__STEPS": str(STEPS),
              "SPF_AGENT__OVERRIDES": '{"train": {"warmup_steps": 200, "eval_interval": 800, "eval_episodes": 1}}',
              "OMP_NUM_THREADS": "1"}
    try:
        topo.start("router", "router", "--config", str(router_config))
        assert wait_until(lambda: _port_open(topo.port), 30), topo.log("router")
        topo.start("recorder", "recorder", **login("recorder"))  # no recipe: its defaults are another task
        topo.start("learner", "learner", **recipe, **login("learner"))
        refused = attack_with_the_actors_login(topo, login)
        topo.start("actor", "actor", **recipe, **login("actor-0"))
        assert topo.wait("learner", 300) == 0, topo.log("learner")
        assert topo.wait("actor", 60) == 0, topo.log("actor")
        assert topo.wait("recorder", 60) == 0, topo.log("recorder")
    finally:
        topo.stop()
    assert f"step budget reached at {STEPS} env steps" in topo.log("learner")
    assert refused == {"rejected_out_of_range": 3, "rejected_shape": 3, "rejected_nonfinite": 3, "over_credit": 1}
    (mcap,) = (tmp_path / "logs").glob("*.mcap")
    recording = open_recording(mcap)
    assert recording.config["config_source"] == "learner"
    assert recording.run_config().train.env_id == "Pendulum-v1" and recording.run_config().aux.kind == "raw"
    out = subprocess.run([sys.executable, "-m", "services.cli", "reproduce", str(mcap), "--checkpoint",
                          str(tmp_path / "ckpt" / "authrepro" / "latest.pt")], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0 and "identical" in out.stdout, out.stdout + out.stderr


def refused_batches(run: str, actor: str, seq: int) -> list[bytes]:
    """Three in-credit batches (4 rows) at ``seq`` that only the learner's own checks refuse, in a varying order."""
    huge = valid_batch(actor, seq, run=run)
    huge.rew[:] = 3e38
    nan = msgpack.unpackb(codec.encode(valid_batch(actor, seq, run=run)))
    nan["rew"] = {"dtype": "<f4", "shape": [4], "data": np.full(4, np.nan, np.float32).tobytes()}
    batches = [codec.encode(huge), codec.encode(valid_batch(actor, seq, obs_dim=5, run=run)), msgpack.packb(nan)]
    return batches[seq:] + batches[:seq]


def attack_with_the_actors_login(topo: Topology, login) -> dict[str, int]:
    """Once the learner is up, put `refused_batches` at seqs 0-2 and a batch beyond any credit at seq 3 on actor
    0's key with actor 0's login; return the learner's refusal counts (read with the recorder's login) once it
    has counted all ten."""
    def session_as(user: str):
        credentials = login(user)
        return bus.session_for(bus.BusConfig(mode="client", connect=[topo.endpoint],
                                             user=credentials["SPF_BUS__USER"],
                                             password=credentials["SPF_BUS__PASSWORD"]))

    kinds = ("rejected_out_of_range", "rejected_shape", "rejected_nonfinite", "over_credit")
    counts: dict[str, int] = {}
    counted = threading.Event()

    def on_metrics(key: str, payload: bytes) -> None:
        values = codec.decode(payload, messages.Metrics, topo.run_id).values
        counts.update({k: int(values[k]) for k in kinds})
        if sum(counts.values()) >= 10:
            counted.set()

    with session_as("recorder") as watcher, session_as("actor-0") as attacker:
        metrics = bus.subscribe(watcher, keys.metrics_key(topo.run_id, keys.LEARNER_SERVICE), on_metrics)
        up = bus.Presence(bus.ZenohTransport(watcher), keys.alive_key(topo.run_id, *keys.RECORDER))
        assert wait_until(lambda: bool(up.up()), 120), topo.log("recorder")  # its token follows its subscription
        publisher = bus.data_publisher(attacker, keys.transitions_key(topo.run_id, "0"))
        assert bus.wait_for_subscriber(publisher, 120), topo.log("learner")
        assert wait_until(lambda: bool(counts), 120), topo.log("learner")  # the learner's metrics: it is up
        for seq in range(3):
            for payload in refused_batches(topo.run_id, "0", seq):
                publisher.put(payload)
        publisher.put(codec.encode(valid_batch("0", 3, run=topo.run_id, n=STEPS + 1)))  # in bounds, beyond credit
        assert counted.wait(60), (counts, topo.log("learner"))
        metrics.undeclare()
        up.close()
    return dict(counts)
