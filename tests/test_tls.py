"""A run over Zenoh's TLS link with mutual TLS, certificates made here by `spf credentials --tls`'s code:
the learner and an actor with certificates of the run's CA train to the budget; an actor whose
certificate another CA signed cannot even open its session (exit 3)."""
from __future__ import annotations

import json

import pytest

from services.exit_codes import ExitCode
from services.protocol import tls
from tests.topology import Topology, _port_open, wait_until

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
    (tmp_path / "router.json5").write_text(tls.router_config(endpoint, ours))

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
