"""Bus throughput and latency on loopback, publisher and subscriber in separate processes.

Prints, measured side by side in this run:
  * transitions/s sustained from a publisher to a strictly-decoding sink over a Zenoh router
    (batches of 64, RELIABLE + BLOCK, paced by credits as actors are), and whether any was lost;
  * the same with the MCAP recorder subscribed too, and the ratio (the recorder's cost);
  * weights publish-to-applied latency p50 / p99 (decode + shape check + copy into the policy),
    for the paper-preset SPF policy of HalfCheetah.

    python bench/bus.py [--seconds 5] [--batch 64]
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from services.protocol import bus, codec, keys, messages
from services.launcher import free_port, wait_port

RUN = "bench"


WINDOW = 32_768  # transitions a publisher may run ahead of the sink, as the learner's credit window


def sink(endpoint: str, duration: float, out: mp.Queue) -> None:
    """Strictly decode and count transitions, granting credits as the learner does."""
    session = bus.open_session(bus.BusConfig(mode="client", connect=[endpoint]))
    inbox = bus.Inbox(session, keys.transitions_wildcard(RUN), capacity=65536)
    credits = bus.data_publisher(session, keys.credits_key(RUN, "0"))
    stamp = messages.Stamper(RUN, "learner")
    rows, msgs, gaps, expected, t0 = 0, 0, 0, 0, None
    granted = WINDOW
    while not bus.wait_for_subscriber(credits, 1.0):
        pass
    credits.put(codec.encode(messages.Credits(stamp(), actor="0", granted=granted, received_seq=-1)))
    while True:
        if rows + WINDOW // 2 >= granted:
            granted = rows + WINDOW
            credits.put(codec.encode(messages.Credits(stamp(), actor="0", granted=granted, received_seq=expected - 1,
                                                 received_steps=rows)))
        item = inbox.get(timeout=5.0)
        if item is None:
            break
        msg = codec.decode(item[1], messages.TransitionBatch, RUN)
        t0 = t0 or time.perf_counter()
        gaps += msg.header.seq - expected
        expected = msg.header.seq + 1
        rows += msg.n
        msgs += 1
        if time.perf_counter() - t0 > duration + 10:
            break
    out.put({"rows": rows, "msgs": msgs, "gaps": gaps})
    session.close()


def publish(endpoint: str, seconds: float, batch: int, target_rate: float | None = None) -> dict:
    """Publish for `seconds`, as fast as credits allow or paced at `target_rate` transitions/s."""
    ctx = mp.get_context("spawn")  # a fresh interpreter: no Zenoh state inherited through fork
    ready = ctx.Queue()
    proc = ctx.Process(target=sink, args=(endpoint, seconds, ready))
    proc.start()
    session = bus.open_session(bus.BusConfig(mode="client", connect=[endpoint]))
    granted = [0]
    cond = threading.Condition()

    def on_credit(key: str, payload: bytes) -> None:
        with cond:
            granted[0] = max(granted[0], codec.decode(payload, messages.Credits, RUN).granted)
            cond.notify_all()

    credit_sub = bus.subscribe(session, keys.credits_key(RUN, "0"), on_credit)
    pub = bus.data_publisher(session, keys.transitions_key(RUN, "0"))
    assert bus.wait_for_subscriber(pub, 30), "sink never subscribed"
    stamp = messages.Stamper(RUN, "0")
    obs = np.random.default_rng(0).normal(size=(batch, 17)).astype(np.float32)
    act = np.zeros((batch, 6), np.float32)
    zeros = np.zeros(batch, np.float32)
    flags = np.zeros(batch, bool)
    ep = np.zeros(batch, np.int64)
    sent, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        if target_rate is not None:
            ahead = sent / target_rate - (time.perf_counter() - t0)
            if ahead > 0:
                time.sleep(ahead)
        with cond:
            while granted[0] < sent + batch:
                cond.wait(1.0)
        msg = messages.TransitionBatch(stamp(), policy_version=0, first_step=sent, obs=obs, act=act, rew=zeros,
                                   next_obs=obs, terminated=flags, truncated=flags, episode=ep)
        pub.put(codec.encode(msg))
        sent += batch
    elapsed = time.perf_counter() - t0
    result = ready.get(timeout=60)
    proc.join(10)
    credit_sub.undeclare()
    session.close()
    return {"sent": sent, "rate": sent / elapsed, **result}


def weights_latency(endpoint: str, samples: int) -> tuple[float, float]:
    from spf_core.agent import make_agent, make_policy
    from spf_core.config import make_config

    from services.protocol.policy_sync import load_weights, weights_message

    cfg = make_config("HalfCheetah-v5", "sac", "spf", "paper")
    agent = make_agent(cfg, 17, 6, device="cpu")
    policy = make_policy(cfg, 17, 6)
    session_a = bus.open_session(bus.BusConfig(mode="client", connect=[endpoint]))
    session_b = bus.open_session(bus.BusConfig(mode="client", connect=[endpoint]))
    latencies: list[float] = []

    def on_weights(key: str, payload: bytes) -> None:
        msg = codec.decode(payload, messages.Weights, RUN)
        load_weights(policy, msg, 17, 6)
        latencies.append(time.time() - msg.header.t)

    sub = bus.subscribe(session_b, keys.weights_key(RUN), on_weights)
    pub = bus.data_publisher(session_a, keys.weights_key(RUN))
    bus.wait_for_subscriber(pub, 30)
    stamp = messages.Stamper(RUN, "learner")
    for v in range(samples):
        pub.put(codec.encode(weights_message(agent, stamp(), v + 1, 0)))
        time.sleep(0.05)
    time.sleep(1.0)
    sub.undeclare()
    session_a.close()
    session_b.close()
    ms = np.array(latencies) * 1e3
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--paced-rate", type=float, default=100_000, help="transitions/s of the paced runs")
    args = parser.parse_args()
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", endpoint],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    recorder = None
    try:
        assert wait_port(port, 30)
        plain = publish(endpoint, args.seconds, args.batch)
        plain_paced = publish(endpoint, args.seconds, args.batch, args.paced_rate)
        with tempfile.TemporaryDirectory() as logs:
            recorder = subprocess.Popen([sys.executable, "-m", "services.cli", "recorder", "--run-id", RUN,
                                         "--mode", "client", "--connect", endpoint, "--out", logs],
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            time.sleep(3.0)
            recorded = publish(endpoint, args.seconds, args.batch)
            recorded_paced = publish(endpoint, args.seconds, args.batch, args.paced_rate)
            recorder.terminate()
            recorder.wait(30)
        p50, p99 = weights_latency(endpoint, 40)
    finally:
        router.terminate()
        router.wait(10)
    for name, r in (("recorder off", plain), ("recorder on", recorded), (f"off @{args.paced_rate:.0f}/s", plain_paced),
                    (f"on  @{args.paced_rate:.0f}/s", recorded_paced)):
        lost = r["sent"] - r["rows"]
        print(f"{name:12s}: {r['rate']:10,.0f} transitions/s sent ({r['msgs']:,} msgs of {args.batch}); "
              f"received {r['rows']:,}, lost {lost}, seq gaps {r['gaps']}")
    print(f"recorder on / off throughput at saturation (3 processes on this machine's cores): "
          f"{recorded['rate'] / plain['rate']:.3f}x")
    print(f"recorder on / off throughput paced at {args.paced_rate:.0f}/s: "
          f"{recorded_paced['rate'] / plain_paced['rate']:.3f}x")
    print(f"weights (paper SPF policy, HalfCheetah) publish-to-applied latency: p50 {p50:.1f} ms, p99 {p99:.1f} ms")
    print(json.dumps({"plain": plain, "recorded": recorded, "plain_paced": plain_paced,
                      "recorded_paced": recorded_paced, "weights_ms": [p50, p99]}))


if __name__ == "__main__":
    main()
