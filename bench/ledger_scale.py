"""The credit ledger's cost as the ids grow: 10, 100 and 1,000 live actor ids (and 1,000 attacking one-shot ids
beside 10 honest ones), each delivering batches of 8 under its grants, the learner's loop granting after every
batch and repeating every grant each half second. Prints the ledger's CPU time per accepted batch, the credit
messages per (virtual) second, and the ratios to the 10-id run, side by side in one run:

    python bench/ledger_scale.py [--batches 200000]
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import time

import numpy as np

from services.learner.credits import Admission, CreditLedger
from services.protocol import messages

RUN = "scale"
BATCH = 8


def batch(actor: str, seq: int, n: int) -> messages.TransitionBatch:
    z = np.zeros((n, 3), np.float32)
    return messages.TransitionBatch(messages.Header(RUN, actor, seq, 0.0), policy_version=-1, first_step=0, obs=z,
                                    act=np.zeros((n, 1), np.float32), rew=np.zeros(n, np.float32), next_obs=z,
                                    terminated=np.zeros(n, bool), truncated=np.zeros(n, bool),
                                    episode=np.zeros(n, np.int64))


def run(live: int, one_shot: int, batches: int) -> tuple[float, float]:
    """(ledger CPU microseconds per accepted batch, credit messages per virtual second). One round of the loop
    (10 virtual ms): grant, then every id holding a batch's worth of credit delivers one; the batches are built
    outside the timed part."""
    ledger = CreditLedger(10**9, lease_s=10.0)
    ids = [f"a{k}" for k in range(live)]
    for a in ids:
        ledger.set_alive(a, True, 0.0)
    stamp = messages.Stamper(RUN, "learner")
    seqs, ghosts, template = dict.fromkeys(ids, 0), itertools.count(), batch("a0", 0, BATCH)
    now, sent, t_credits, accepted, cpu = 0.0, 0, 0.0, 0, 0.0
    while accepted < batches:
        now += 0.01
        if next(ghosts) < one_shot:  # an attacking name per round comes up, takes its first grant, and goes
            ghost = f"x{now:.2f}"
            ledger.set_alive(ghost, True, now)
            ledger.grant(ledger.env_steps + 4 * BATCH * live, now)
            ledger.set_alive(ghost, False, now)
        due = [a for a in ids if ledger.actors[a].outstanding >= BATCH]
        msgs = [dataclasses.replace(template, header=messages.Header(RUN, a, seqs[a], 0.0)) for a in due]
        start = time.perf_counter()
        ledger.grant(ledger.env_steps + 4 * BATCH * live, now)
        for actor, msg in zip(due, msgs):
            if ledger.admit(actor, msg, now) is Admission.ACCEPTED:
                seqs[actor] += 1
                accepted += 1
        if now - t_credits >= 0.5:
            sent += len(ledger.credits(lambda a: stamp(), now=now))
            t_credits = now
        cpu += time.perf_counter() - start
    return 1e6 * cpu / accepted, sent / max(t_credits, 0.5)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--batches", type=int, default=200_000)
    args = parser.parse_args()
    rows = [(f"{n} live ids", run(n, 0, args.batches)) for n in (10, 100, 1000)]
    rows.append(("10 live + 1,000 one-shot ids", run(10, 1000, args.batches)))
    base = rows[0][1][0]
    print(f"{'ids':32s} {'us/batch':>10s} {'x 10 ids':>9s} {'credit msgs/s':>14s}")
    for name, (us, rate) in rows:
        print(f"{name:32s} {us:10.1f} {us / base:9.1f} {rate:14.0f}")


if __name__ == "__main__":
    main()
