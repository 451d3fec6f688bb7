"""docker-compose.yml on a real Docker engine: deploy/compose-smoke.sh, run with SPF_COMPOSE_DOCKER=1.

The script builds deploy/Dockerfile and runs the compose file with 3 actors scaled to 4 while the
run goes, once with deploy/zenoh-router.json5 and once with deploy/docker-compose.auth.yml (the
auth router config, one service and login per actor, actor-3 added while the run goes, services
as a non-root user), and checks the MCAP, the learner's checkpoint,
`spf inspect` and `spf reproduce` from the host. It installs what it needs with apt-get and
starts its own dockerd, so it needs root, as CI here is. Where Docker Hub and the PyTorch index
cannot be reached (here) it uses stand-ins for python:3.11-slim, eclipse/zenoh and the torch
index, and says so in its output (docs/deploy.md).

It takes 8-12 minutes on a fresh 2-core machine (12 min 16 s in the last run, 2026-12-17) (most of it the first
image build, which later runs take from the layer cache, SPF_SMOKE_CACHE): more than the whole rest of the suite, so CI
does not run it; `SPF_COMPOSE_DOCKER=1` does, and then it fails on anything missing (it never
skips once asked for). docs/deploy.md has the output of the last real run.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "deploy" / "compose-smoke.sh"
WANTED = os.environ.get("SPF_COMPOSE_DOCKER") == "1"  # not CI: see the module docstring


def test_smoke_script_parses():
    subprocess.run(["bash", "-n", str(SCRIPT)], check=True)


@pytest.mark.slow
@pytest.mark.timeout(2400)
@pytest.mark.skipif(not WANTED, reason="real Docker run (8-12 min, outside CI's budget): "
                                       "set SPF_COMPOSE_DOCKER=1 (needs root)")
def test_compose_up_on_a_real_docker_engine(tmp_path):
    assert os.geteuid() == 0, "deploy/compose-smoke.sh installs packages and starts dockerd: run as root"
    env = {**os.environ, "SPF_SMOKE_PYTHON": sys.executable}
    log = tmp_path / "compose-smoke.log"
    with open(log, "wb") as out:
        proc = subprocess.run(["bash", str(SCRIPT)], cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT,
                              stdin=subprocess.DEVNULL, timeout=2300)
    text = log.read_text(errors="replace")
    print(text[-6000:])
    assert proc.returncode == 0, f"deploy/compose-smoke.sh exited {proc.returncode}:\n{text[-8000:]}"
    for run in ("plain", "auth"):
        assert f"[{run}] OK with " in text, f"the {run} run did not pass:\n{text[-8000:]}"
    assert "stopping dockerd" in text or "using the Docker engine" in text


@pytest.mark.skipif(not WANTED, reason="needs docker compose (set SPF_COMPOSE_DOCKER=1 where the engine is)")
def test_docker_compose_merges_the_one_tls_override_as_the_suite_reads_it():
    """`docker compose config` of docker-compose.yml + deploy/docker-compose.tls.yml: what
    test_compose_topology's static merge checks, from compose itself."""
    import json

    out = subprocess.run(["docker", "compose", "-f", "docker-compose.yml", "-f", "deploy/docker-compose.tls.yml",
                          "config", "--format", "json"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    services = json.loads(out.stdout)["services"]
    assert services["router"]["command"] == ["-c", "/deploy/zenoh-router-tls.json5"]
    for name in ("learner", "recorder", "actor-0", "actor-1", "actor-2", "actor-3"):
        env = services[name]["environment"]
        assert env["SPF_BUS__TLS_CERTIFICATE"] == f"/deploy/tls/{name}.pem" and env["SPF_BUS__TLS_MTLS"] == "true"
        assert json.loads(env["SPF_BUS__CONNECT"]) == ["tls/router:7447"]
    assert "actor" not in services  # the scaled actor (no certificate of its own) only with --profile scaled
