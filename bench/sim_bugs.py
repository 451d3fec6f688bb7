"""Re-introduce each credit bug the field found (behind a switch of this script only) and count the seeds and CPU
seconds the simulator needs to find it: python bench/sim_bugs.py [--seeds 1000] [bug ...]

Each switch puts back the old rule by patching the class in this process; the tree is untouched.
"""
from __future__ import annotations

import argparse
import logging

from services.learner import role
from services.learner.metrics import send_metrics_when_due
from services.learner.credits import ActorBook, CreditLedger
from services.sim.runner import run_seeds


def overshoot() -> None:
    """before this change: the budget summed the live books only, so a retired id's steps were granted again"""
    CreditLedger.committed = property(lambda self: sum(b.granted for b in self.actors.values()))


def cycling() -> None:
    """before this change: a token back after a blink was a new id, with a first grant out of the budget"""
    ActorBook.is_new = property(lambda self: self.granted_at is None)


def probation() -> None:
    """before 061cf49: silent first grants held the run's last steps for the whole lease"""
    CreditLedger.reclaim_probation = lambda self, now: []


def blink_deadlock() -> None:
    """before 8d8f4a7: a void skipped no seqs, so a starved actor's next grant did not tell it to resync"""
    def void(self: ActorBook) -> None:
        self.voided_from = self.next_seq
        self.granted, self.lapsed_grant, self.granted_at, self.lapsed_at = self.received, None, None, None
    ActorBook.void = void


def lease_before_update() -> None:
    """before af47bba: the learner's step read its clock once, before the updates (a lease restarted after a long
    update was timed before it)"""
    def step(self: role.Learner) -> None:
        inbox, now = self.ports.inbox, self.ports.clock()
        self.intake.apply_alive_events(now)
        for key, payload in inbox.drain(256):
            self.ingest(key, payload, now)
        self.train_and_publish()
        self.grant_and_send(now)
        self.maybe_evaluate()
        send_metrics_when_due(self, now)
    role.Learner.step = step


def lapse_forever() -> None:
    """before this change: a lapsed id whose late batch never came (lost, or refused for the budget) stayed lapsed"""
    original = CreditLedger.expire_leases

    def expire_leases(self: CreditLedger, now: float) -> list[str]:
        for b in self.actors.values():
            if b.lapsed_at is not None:
                b.lapsed_at = now  # never old enough to be revived
        return original(self, now)
    CreditLedger.expire_leases = expire_leases


def no_round_robin() -> None:
    """a rule of the ledger's docstring taken out: a split's remainder by sort order, not round robin"""
    CreditLedger.turn = property(lambda self: 0, lambda self, value: None)


def pace_counts_every_token() -> None:
    """a rule taken out: every live id widens the pace window, not only the ids that delivered"""
    CreditLedger.delivering = lambda self, now=0.0: self.alive


def ghosts_hold_the_pace() -> None:
    """a rule taken out: the unspent first grants of ids that never delivered count against the pace limit"""
    CreditLedger.room = lambda self, limit: min(limit, self.budget)


BUGS = {f.__name__: f for f in (overshoot, cycling, probation, blink_deadlock, lease_before_update, lapse_forever,
                                no_round_robin, pace_counts_every_token, ghosts_hold_the_pace)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("bugs", nargs="*", default=list(BUGS))
    parser.add_argument("--seeds", type=int, default=1000)
    args = parser.parse_args()
    logging.disable(logging.WARNING)
    for name in args.bugs:
        BUGS[name]()
        report = run_seeds(range(args.seeds), reproduce=False, stop_at_first=True)
        found = report.failures[0] if report.failures else None
        where = f"seed {found.spec.seed}: {found.violations[0][:90]}" if found else "not found"
        print(f"{name:20s} {report.seeds:5d} seeds {report.cpu_s:7.1f} CPU s  {where}", flush=True)
        break  # one bug per process: the patches are not undone


if __name__ == "__main__":
    main()
