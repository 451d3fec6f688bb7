"""Host-side checks of one docker-compose run (deploy/compose-smoke.sh).

    python deploy/compose_smoke_check.py --mcap runs/logs/<run>-<time>.mcap \
        --checkpoint runs/checkpoints/<run>/latest.pt --run-id <run> --steps N --actors ID ...

Reads the MCAP file with the mcap and msgpack libraries alone (docs/wire.md) and the learner's
checkpoint with torch.load(weights_only=True), so it does not depend on the project's modules.
Checks: every actor id given (the containers' host names; under auth, the logins' ids) has transitions, each
actor's batch seqs are exactly 0..n-1, no other actor sent any, the rows add up to the step budget, and the
learner's own counts in its final checkpoint (rows and next seq per actor, global env steps)
equal the MCAP's. Prints one line per actor; exit 1 with the reason on the first mismatch.
"""
from __future__ import annotations

import argparse
import sys
from collections import defaultdict

import msgpack
import torch
from mcap.reader import make_reader


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mcap", required=True)
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--run-id", required=True)
    parser.add_argument("--steps", type=int, required=True)
    parser.add_argument("--actors", nargs="+", required=True,
                        help="the actor ids expected (container host names, or the ids of the actor-<id> logins)")
    args = parser.parse_args()

    prefix = f"spf/{args.run_id}/transitions/"
    seqs: dict[str, list[int]] = defaultdict(list)
    rows: dict[str, int] = defaultdict(int)
    with open(args.mcap, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if not channel.topic.startswith(prefix) or channel.message_encoding != "msgpack":
                continue
            actor = channel.topic[len(prefix):]
            batch = msgpack.unpackb(message.data, raw=False)
            if batch.get("type") != "transition_batch" or batch.get("sender") != actor:
                return fail(f"{channel.topic}: not a transition batch of {actor}: {batch.get('type')} "
                            f"from {batch.get('sender')}")
            seqs[actor].append(int(batch["seq"]))
            rows[actor] += int(batch["obs"]["shape"][0])

    state = torch.load(args.checkpoint, map_location="cpu", weights_only=True)
    extra = state["extra"]
    learner = {actor: (int(received), int(next_seq)) for actor, (_, received, next_seq) in extra["actors"].items()}

    errors = []
    if set(seqs) != set(args.actors):
        errors.append(f"actors in the MCAP {sorted(seqs)} != the expected {sorted(args.actors)}")
    for actor in sorted(set(seqs) | set(args.actors)):
        got = seqs.get(actor, [])
        ok_seqs = sorted(got) == list(range(len(got))) and len(got) > 0
        print(f"  actor {actor}: {len(got)} batches, {rows.get(actor, 0)} rows, seqs 0..{len(got) - 1} "
              f"{'exact' if ok_seqs else 'NOT 0..n-1'}; learner counted {learner.get(actor)}")
        if not ok_seqs:
            errors.append(f"actor {actor}: seqs are not 0..n-1 (n={len(got)}): {sorted(got)[:10]}...")
        if learner.get(actor) != (rows.get(actor, 0), len(got)):
            errors.append(f"actor {actor}: learner counted (rows, next seq) {learner.get(actor)}, "
                          f"the MCAP has {(rows.get(actor, 0), len(got))}")
    total = sum(rows.values())
    print(f"  total: {total} rows in the MCAP, learner env_steps {extra['env_steps']}, budget {args.steps}")
    if not total == int(extra["env_steps"]) == args.steps:
        errors.append(f"rows in the MCAP {total}, learner env_steps {extra['env_steps']}, budget {args.steps} differ")
    for error in errors:
        print(f"  MISMATCH: {error}", file=sys.stderr)
    return 1 if errors else 0


def fail(reason: str) -> int:
    print(f"  MISMATCH: {reason}", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
