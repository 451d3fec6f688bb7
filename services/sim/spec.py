"""What one simulated run is (`SimSpec`, drawn from a seed) and what it gave (`SimResult`)."""
from __future__ import annotations

import random
from dataclasses import dataclass, field
from pathlib import Path

from services.learner.credits import PROBATION_S
from services.settings import LearnerSettings

from .faults import Fault, draw_attack, draw_faults
from .network import ZENOH_LEASE_S, Delays

ENV = "Pendulum-v1"
LEASE_S = LearnerSettings().lease_s  # the learner's credit lease, its default


@dataclass
class SimSpec:
    """What one simulated run is; `SimSpec.draw(seed)` picks it."""

    seed: int
    algo: str = "sac"
    budget: int = 600
    actors: int = 2
    batch: int = 8
    credit_window: int = 64
    first_grant: int = 16
    update_cost_s: float = 0.002
    step_cost_s: float = 0.001
    delays: Delays = field(default_factory=Delays)
    faults: list[Fault] = field(default_factory=list)
    reproduce: bool = True
    record: bool = False  # also run the real recorder on the network, into <folder>/<run>.mcap

    @classmethod
    def draw(cls, seed: int, attacks: bool = True, reproduce: bool = True) -> "SimSpec":
        rng = random.Random(f"spec-{seed}")
        spec = cls(seed=seed, algo=rng.choice(["sac", "sac", "ppo"]), budget=rng.choice([400, 600, 1000]),
                   actors=rng.randint(1, 3), batch=rng.choice([4, 8, 16]), credit_window=rng.choice([32, 64, 128]),
                   first_grant=rng.choice([8, 16, 64]), reproduce=reproduce,
                   update_cost_s=rng.choice([0.002, 0.01, 0.05]),
                   delays=Delays(fast_s=rng.choice([0.001, 0.01]), slow_s=rng.choice([0.5, 3.0]),
                                 p_slow=rng.choice([0.0, 0.02, 0.1]), p_merge=rng.choice([0.0, 0.5])))
        horizon = spec.budget * (spec.update_cost_s + spec.step_cost_s) + 5.0
        if attacks and rng.random() < 0.3:
            # docs/security.md's share bound holds for an honest identity that delivers promptly: seconds-long
            # delays of its batches leave the greedy attacker the only id eligible for credit meanwhile.
            # An attack pays off with time (a cycling id's gains grow per cycle): these runs are long in virtual
            # time, paced by updates as slow as a real learner's.
            spec.delays.p_slow, spec.budget, spec.update_cost_s = 0.0, 2000, 0.05
            spec.faults = [draw_attack(rng, horizon)]
        else:
            spec.faults = draw_faults(rng, spec.actors, horizon)
        return spec

    @property
    def attacked(self) -> bool:
        return any(f.kind == "attack" for f in self.faults)

    def liveness_bound_s(self) -> float:
        """Virtual time within which the run must finish while one honest actor lives: its steps and updates,
        plus per fault what the protocol may spend recovering (the fault itself, a lease, the probation, Zenoh's
        lease, a resync's poll) and the slow links' delays."""
        work = self.budget * (self.update_cost_s * 2 + self.step_cost_s) + 10.0
        per_fault = LEASE_S + PROBATION_S + ZENOH_LEASE_S + 5.0 + 10 * self.delays.slow_s
        return work + sum(f.duration + per_fault for f in self.faults) + 30.0


@dataclass
class SimResult:
    spec: SimSpec
    env_steps: int
    virtual_s: float
    finished: bool
    violations: list[str]
    log: list[str]
    honest_steps: int = 0
    recording: Path | None = None

    @property
    def ok(self) -> bool:
        return not self.violations
