"""`spf simulate`: many seeds, each one simulated run, every failure printed with its seed and event log."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

from .world import SimResult, simulate


@dataclass
class SimReport:
    seeds: int = 0
    failures: list[SimResult] = field(default_factory=list)
    cpu_s: float = 0.0
    virtual_s: float = 0.0

    @property
    def simulated_hours_per_cpu_s(self) -> float:
        return self.virtual_s / 3600 / max(self.cpu_s, 1e-9)


def run_seeds(seeds: range, attacks: bool = True, reproduce: bool = True, stop_at_first: bool = False,
              on_result=None) -> SimReport:
    """Simulate each seed; the roles' own log lines are silenced (the event log replaces them)."""
    report = SimReport()
    start = time.process_time()
    previous = logging.root.manager.disable
    logging.disable(logging.WARNING)
    try:
        for seed in seeds:
            result = simulate(seed, attacks=attacks, reproduce=reproduce)
            report.seeds += 1
            report.virtual_s += result.virtual_s
            if on_result is not None:
                on_result(result)
            if not result.ok:
                report.failures.append(result)
                if stop_at_first:
                    break
    finally:
        logging.disable(previous)
        report.cpu_s = time.process_time() - start
    return report


def describe(result: SimResult) -> str:
    spec = result.spec
    faults = ", ".join(f"{f.kind}{'/' + f.attack if f.attack else ''}@{f.at:.1f}s" for f in spec.faults) or "none"
    return (f"seed {spec.seed}: {spec.algo}, budget {spec.budget}, {spec.actors} actors, faults {faults}: "
            f"{'; '.join(result.violations)}")
