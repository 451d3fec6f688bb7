"""Honest actors' throughput while one actor credential attacks, side by side with the same run unattacked.

Per-identity auth router (`spf credentials` with 2 envs per actor: identity ``actor-<id>`` may use the streams
``<id>-0`` and ``<id>-1`` only), honest actors 0 and 10 (2 envs each) train SAC-raw on Pendulum-v1; once the
learner has the warm-up, the attacker logs in as ``actor-1`` and runs one scenario until the budget is reached:

    none        no attacker: the reference
    grab        liveliness tokens for 20 env streams 1-0 .. 1-19, and batches within its credit on 1-0 and 1-1
    silent      100 liveliness tokens 1-0 .. 1-99 that never deliver
    many-keys   1-row batches put on 5,000 distinct stream keys 1-0 .. 1-4999

Printed per scenario: the honest actors' env steps per second after the warm-up (the learner's own count
over the time it took; every step of the budget is an honest one unless the attacker's were accepted),
the rows the learner accepted from the attacker, and the ratio to `none` measured in the same run.
Scenarios alternate over ``--repeat`` rounds so drifting load hits each alike.

    python bench/attacks.py [--steps 4000] [--repeat 1] [--scenarios none,grab,silent,many-keys]
"""
from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from services.launcher import wait_port
from services.protocol import acl, bus, codec, keys, messages

from topology import BenchTopology

RUN = "attacked"
WARMUP = 400
SCENARIOS = ("none", "grab", "silent", "many-keys")


def recipe(steps: int) -> dict[str, str]:
    return {"SPF_AGENT__ENV": "Pendulum-v1", "SPF_AGENT__ALGO": "sac", "SPF_AGENT__AUX": "raw",
            "SPF_AGENT__PRESET": "small", "SPF_AGENT__STEPS": str(steps), "OMP_NUM_THREADS": "1",
            "SPF_AGENT__OVERRIDES": '{"train": {"warmup_steps": %d, "eval_interval": 100000000, "eval_episodes": 1},'
                                    ' "sac": {"utd": 0.25}}' % WARMUP}


def batch(stream: str, seq: int, n: int) -> bytes:
    obs = np.zeros((n, 3), np.float32)
    return codec.encode(messages.TransitionBatch(
        messages.Header(RUN, stream, seq, 0.0), policy_version=0, first_step=seq * n, obs=obs,
        act=np.zeros((n, 1), np.float32), rew=np.zeros(n), next_obs=obs, terminated=np.zeros(n, bool),
        truncated=np.zeros(n, bool), episode=np.zeros(n, np.int64)))


class Tap:
    """The learner's env-step count over time, and the credit granted to the attacker's two streams."""

    def __init__(self, session):
        self.lock = threading.Lock()
        self.samples: list[tuple[float, dict]] = []
        self.granted = {"1-0": 0, "1-1": 0}
        self.received = {"1-0": 0, "1-1": 0}  # the attacker's rows the learner accepted
        self.subs = [bus.subscribe(session, keys.metrics_key(RUN, "learner"), self.on_metrics),
                     *(bus.subscribe(session, keys.credits_key(RUN, s), self.on_credits) for s in self.granted)]

    def on_metrics(self, key: str, payload: bytes) -> None:
        with self.lock:
            self.samples.append((time.monotonic(), codec.decode(payload, messages.Metrics, RUN).values))

    def on_credits(self, key: str, payload: bytes) -> None:
        msg = codec.decode(payload, messages.Credits, RUN)
        with self.lock:
            self.granted[msg.actor] = max(self.granted[msg.actor], msg.granted)
            self.received[msg.actor] = max(self.received[msg.actor], msg.received_steps)

    def env_steps(self) -> int:
        with self.lock:
            return int(self.samples[-1][1].get("env_steps", 0)) if self.samples else 0


def attack(scenario: str, attacker, tap: Tap, done: threading.Event) -> None:
    prefix = keys.run_prefix(RUN)
    tokens = []
    if scenario in ("grab", "silent"):
        for k in range(20 if scenario == "grab" else 100):
            tokens.append(attacker.liveliness().declare_token(f"{prefix}/alive/actor/1-{k}"))
    sent = {"1-0": 0, "1-1": 0}
    key = 0
    while not done.is_set():
        if scenario == "grab":
            for stream in sent:
                with tap.lock:
                    room = tap.granted[stream] - sent[stream] * 4
                if room >= 4:
                    attacker.put(keys.transitions_key(RUN, stream), batch(stream, sent[stream], 4))
                    sent[stream] += 1
            time.sleep(0.005)
        elif scenario == "many-keys" and key < 5000:
            attacker.put(f"{prefix}/transitions/1-{key}", batch(f"1-{key}", 0, 1))
            key += 1
        else:
            time.sleep(0.05)
    for token in tokens:
        token.undeclare()


def run_scenario(scenario: str, steps: int, workdir: Path) -> tuple[float, float]:
    """(honest env steps/s after the warm-up, attacker rows accepted) of one run."""
    creds = workdir / "credentials.txt"
    creds.write_text(acl.credentials(["0", "1", "10"]))
    passwords = dict(line.split(":", 1) for line in creds.read_text().split())

    def login(user: str) -> dict[str, str]:
        return {"SPF_BUS__USER": user, "SPF_BUS__PASSWORD": passwords[user]}

    topo = BenchTopology(workdir, RUN, recipe(steps))
    (workdir / "router.json5").write_text(acl.router_config(["0", "1", "10"], topo.endpoint,
                                                            dictionary_file=str(creds), envs=2))
    try:
        topo.start("router", "router", "--config", str(workdir / "router.json5"))
        if not wait_port(topo.port, 30):
            raise RuntimeError(f"the auth router did not start; see {workdir}/router.log")

        def session_as(user: str):
            return bus.open_session(bus.BusConfig(mode="client", connect=[topo.endpoint], user=user,
                                                  password=passwords[user]))

        watcher = session_as("recorder")
        tap = Tap(watcher)
        topo.base_env.update(login("learner"))
        topo.start("learner", "learner")
        for actor in ("0", "10"):
            topo.base_env.update(login(f"actor-{actor}"))
            topo.start(f"actor-{actor}", "actor", "--id", actor, "--envs", "2")
        deadline = time.monotonic() + 300
        while tap.env_steps() < WARMUP and time.monotonic() < deadline:
            time.sleep(0.1)
        t0, s0 = time.monotonic(), tap.env_steps()
        done = threading.Event()
        attacker = session_as("actor-1") if scenario != "none" else None
        thread = threading.Thread(target=attack, args=(scenario, attacker, tap, done)) if attacker else None
        if thread:
            thread.start()
        learner = topo.procs["learner"]
        while learner.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        t1 = time.monotonic()
        done.set()
        if thread:
            thread.join(30)
            attacker.close()
        if learner.returncode != 0:
            raise RuntimeError(f"{scenario}: the learner exited {learner.returncode}; see {workdir}/learner.log")
        with tap.lock:
            attacker_rows = sum(tap.received.values())
        watcher.close()
    finally:
        topo.__exit__(None, None, None)
    return (steps - s0) / max(t1 - t0, 1e-9), attacker_rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--scenarios", default=",".join(SCENARIOS))
    args = parser.parse_args()
    scenarios = args.scenarios.split(",")
    results: dict[str, list[tuple[float, float]]] = {s: [] for s in scenarios}
    with tempfile.TemporaryDirectory(prefix="spf-bench-attacks-") as tmp:
        for r in range(args.repeat):
            for scenario in scenarios:
                workdir = Path(tmp) / f"{scenario}-{r}"
                workdir.mkdir()
                results[scenario].append(run_scenario(scenario, args.steps, workdir))
                print(f"round {r + 1}: {scenario} {results[scenario][-1][0]:.0f} honest steps/s", flush=True)
    best = {s: max(rate for rate, _ in rs) for s, rs in results.items()}
    print(f"Pendulum-v1 SAC-raw, {args.steps} env steps, 2 honest actors x 2 envs, auth router; best of {args.repeat}")
    print(f"{'scenario':<10} {'honest steps/s':>15} {'vs none':>8} {'attacker rows accepted':>23}")
    for s in scenarios:
        ratio = f"{best[s] / best['none']:.2f}x" if "none" in best else "-"
        print(f"{s:<10} {best[s]:>15.0f} {ratio:>8} {max(rows for _, rows in results[s]):>23.0f}")


if __name__ == "__main__":
    main()
