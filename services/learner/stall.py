"""The learner reports its own stall: no batch accepted for `STALL_S` while budget remains and actors are up.

Then one log line with the ledger's books (per id: granted, received, next seq, lapsed grant, alive) goes out,
repeated every `STALL_S` until a batch is accepted again; the ``stalled_s`` metric (seconds without an accepted
batch while stalled, 0 otherwise) reaches `spf up`'s display and TensorBoard. Every credit stall the field found
(pace window, liveliness blink, silent first grants, a lease timed before a long update) would have printed it.
"""
from __future__ import annotations

import logging

from .credits import CreditLedger

log = logging.getLogger("spf.learner")

STALL_S = 30.0  # three credit leases: longer than any wait the protocol means to have


class StallWatch:
    def __init__(self, now: float):
        self.progress_at = now  # when env steps last moved
        self.steps = -1
        self.reported_at: float | None = None
        self.last = 0.0  # stalled_s at the last report

    def stalled_s(self, ledger: CreditLedger, now: float) -> float:
        """Seconds without an accepted batch, while the budget is not received and an actor is up (else 0)."""
        if ledger.env_steps != self.steps:
            self.steps, self.progress_at, self.reported_at = ledger.env_steps, now, None
        if ledger.env_steps >= ledger.budget or ledger.alive == 0:
            return 0.0
        idle = now - self.progress_at
        return idle if idle >= STALL_S else 0.0

    def report(self, ledger: CreditLedger, now: float) -> float:
        """Log the books once per `STALL_S` of a stall; returns ``stalled_s``."""
        stalled = self.last = self.stalled_s(ledger, now)
        if stalled and (self.reported_at is None or now - self.reported_at >= STALL_S):
            self.reported_at = now
            log.warning("learner: stalled %.0f s at %d of %d env steps; books: %s", stalled, ledger.env_steps,
                        ledger.budget, books(ledger))
        return stalled


def books(ledger: CreditLedger) -> str:
    return "; ".join(f"{actor} granted {b.granted} received {b.received} next seq {b.next_seq} lapsed "
                     f"{b.lapsed_grant if b.lapsed_grant is not None else '-'} alive {b.alive}"
                     for actor, b in sorted(ledger.actors.items())) or "none"
