"""The learner's intake: every transition batch and liveliness change from outside passes here.

A batch is decoded strictly (key, payload, header), checked against the env's shapes and the value
bounds, then admitted or refused by the credit ledger (seq, credit, lease); a refusal is counted by
kind and sender, never raised, so no input can stop the learner. Liveliness changes arrive on
Zenoh's threads and are applied on the loop's, so the ledger has one writer.
"""
from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import Callable

from services.protocol import errors, keys, messages, refusals

from .bounds import ValueBounds
from .credits import Admission, CreditLedger

log = logging.getLogger("spf.learner")


@dataclass(frozen=True)
class BatchChecks:
    """The learner's own checks of a transition batch, before its ledger, in this order: strict decoding of
    the key and payload (wire format, run, finite values), then, for a batch whose header names the key's
    sender, the env's obs/act widths and the value bounds.

    None of them moves the sender's seq, so a later batch at the same seq is the one the learner takes:
    ``spf reproduce`` applies these same checks to the recorded payloads to find it.
    """

    run_id: str
    dims: tuple[int, int]
    bounds: ValueBounds

    def passed(self, key: str, payload: bytes, rejects: refusals.RejectCounter
               ) -> tuple[str, messages.TransitionBatch] | None:
        """(the key's actor, the batch) if it passes; None if refused (counted in ``rejects``). A batch whose
        header names another sender passes here: the ledger refuses it (``wrong_sender``)."""
        msg = rejects.decode(key, payload, messages.TransitionBatch, self.run_id)
        if msg is None:
            return None
        _, _, actor = keys.parse_key(key)  # decode checked the key
        if msg.header.sender == actor:
            try:
                self.check_values(msg)
            except errors.WireError as error:
                rejects.count(error, key)
                return None
        return actor, msg

    def check_values(self, msg: messages.TransitionBatch) -> None:
        obs_dim, act_dim = self.dims
        if msg.obs.shape[1] != obs_dim or msg.act.shape[1] != act_dim:
            raise errors.WireError("shape", f"transitions of obs dim {msg.obs.shape[1]} / act dim {msg.act.shape[1]}, "
                                          f"env has {obs_dim} / {act_dim}")
        self.bounds.check(msg)


class Intake:
    def __init__(self, run_id: str, dims: tuple[int, int], bounds: ValueBounds, ledger: CreditLedger,
                 seen: Callable[[str], object]):
        self.run_id, self.ledger = run_id, ledger
        self.checks = BatchChecks(run_id, dims, bounds)
        self.seen = seen  # told each actor id in the order they are first seen (replay stream numbers)
        self.rejects = refusals.RejectCounter(log)
        self._alive_lock = threading.Lock()
        self._alive_events: list[tuple[str, bool]] = []

    def batch(self, key: str, payload: bytes, now: float) -> messages.TransitionBatch | None:
        """The batch if it passes `BatchChecks` and the ledger accepts it; None if it is refused (and counted)."""
        passed = self.checks.passed(key, payload, self.rejects)
        if passed is None:
            return None
        actor, msg = passed
        if msg.header.sender == actor:
            self.seen(actor)
        return msg if self.ledger.admit(actor, msg, now) is Admission.ACCEPTED else None

    def on_alive(self, key: str, alive: bool) -> None:
        """An actor's liveliness token appeared or went (called on Zenoh's threads)."""
        with self._alive_lock:
            self._alive_events.append((key, alive))

    def apply_alive_events(self, now: float) -> None:
        with self._alive_lock:
            events, self._alive_events = self._alive_events, []
        for key, alive in events:
            try:
                actor = keys.alive_id(key, keys.ACTOR_ROLE)
            except errors.WireError as error:  # a token such as alive/actor/1-$* names no actor
                self.rejects.count(error, key)
                continue
            self.seen(actor)
            self.ledger.set_alive(actor, alive, now)
            if alive:
                log.info("learner: actor %s up", actor)
            else:  # its unused credit is void, so it is re-granted to the living
                log.info("learner: actor %s gone (%d steps received)", actor, self.ledger.actors[actor].received)
