"""A run under the per-identity auth router, recorded by a recorder started alone, reproduces exactly.

The router runs `spf credentials`' config; learner, recorder and actor each log in as their own
identity (the actor takes its id from its login `actor-0`). The recorder gets only the run id and
its login, no recipe: its own defaults say HalfCheetah-v5 with the SPF auxiliary task, while the run
is Pendulum-v1 SAC without one. The recording must hold the learner's config (and its trace, which
only the learner's identity may put), and `spf reproduce` must end at identical weights.
"""
from __future__ import annotations

import subprocess
import sys

import pytest

from services.protocol import acl
from services.recording.reader import open_recording
from tests.topology import Topology, _port_open, wait_until

pytestmark = pytest.mark.slow
STEPS = 800


def test_an_auth_run_recorded_by_a_recorder_started_alone_reproduces(tmp_path):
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
        topo.start("actor", "actor", **recipe, **login("actor-0"))
        assert topo.wait("learner", 300) == 0, topo.log("learner")
        assert topo.wait("actor", 60) == 0, topo.log("actor")
        assert topo.wait("recorder", 60) == 0, topo.log("recorder")
    finally:
        topo.stop()
    assert f"step budget reached at {STEPS} env steps" in topo.log("learner")
    (mcap,) = (tmp_path / "logs").glob("*.mcap")
    recording = open_recording(mcap)
    assert recording.config["config_source"] == "learner"
    assert recording.run_config().train.env_id == "Pendulum-v1" and recording.run_config().aux.kind == "raw"
    out = subprocess.run([sys.executable, "-m", "services.cli", "reproduce", str(mcap), "--checkpoint",
                          str(tmp_path / "ckpt" / "authrepro" / "latest.pt")], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0 and "identical" in out.stdout, out.stdout + out.stderr
