"""The faults a simulated run can meet, each drawn by the seed, and the Zenoh behaviour it stays within.

- blink: an actor's session is dropped and reconnects after a while (a router drops a session whose link stalls;
  the client reconnects and redeclares);
- starve: an actor's process runs nothing for seconds, within or past the lease (a descheduled process; past
  Zenoh's lease the router drops its session);
- kill_restart: an actor dies (state lost) and the same id starts again later (a crashed process's tokens go with
  its session);
- leave: an actor stops for good, cleanly (SIGTERM: it finishes, then its tokens are undeclared);
- learner_restart: the learner dies and resumes from its last checkpoint (as kill_restart);
- router_restart: every session loses the router: all tokens go, what is in flight is lost (a router restart
  loses what it buffers);
- clock_jump: one process's monotonic clock jumps forward (a VM suspended and resumed);
- slow_update: one learner update takes seconds (a long PPO update, a first compiled one);
- attack: an identity with K stream names: greedy spending, silent tokens, one-shot names, fast or slow cycling of
  its tokens, batches beyond its grant or at unreachable seqs (what any credential may send).
"""
from __future__ import annotations

import random
from dataclasses import dataclass

HONEST_FAULTS = ("blink", "starve", "kill_restart", "leave", "learner_restart", "router_restart", "clock_jump",
                 "slow_update")
ATTACKS = ("greedy", "silent", "one_shot", "fast_cycle", "slow_cycle", "forger")


@dataclass(frozen=True)
class Fault:
    kind: str
    at: float          # virtual seconds after the start
    target: int = 0    # the actor it hits (actor faults)
    duration: float = 0.0
    attack: str = ""   # for kind == "attack": which behaviour


def draw_faults(rng: random.Random, actors: int, horizon_s: float, kinds: tuple[str, ...] = HONEST_FAULTS,
                most: int = 3) -> list[Fault]:
    """Up to ``most`` faults of ``kinds`` at uniform times within ``horizon_s``; actor 0 never leaves for good (one
    honest actor lives, so the run must finish)."""
    faults = []
    for _ in range(rng.randint(0, most)):
        kind = rng.choice(kinds)
        target = rng.randrange(actors)
        if kind == "leave" and target == 0:
            target = actors - 1 if actors > 1 else 0
            if target == 0:
                continue
        faults.append(Fault(kind, rng.uniform(0.2, horizon_s), target, fault_duration(rng, kind)))
    return sorted(faults, key=lambda f: f.at)


def fault_duration(rng: random.Random, kind: str) -> float:
    if kind == "starve":
        return rng.choice([rng.uniform(0.5, 5.0), rng.uniform(10.5, 25.0)])  # within and past the lease
    if kind in ("blink", "kill_restart", "learner_restart", "router_restart"):
        return rng.uniform(0.05, 15.0)
    if kind in ("clock_jump", "slow_update"):
        return rng.uniform(1.0, 30.0)
    return 0.0


def draw_attack(rng: random.Random, horizon_s: float) -> Fault:
    return Fault("attack", rng.uniform(0.0, horizon_s / 2), attack=rng.choice(ATTACKS))
