"""What an actor reads and writes, as ports: the Zenoh shell (`process.py`) wires them to a session,
tests wire in-memory fakes (`tests/test_actor_role.py`) and drive the same role without a bus.

What reaches the actor comes through its callbacks (`Actor.on_credits`, `on_weights`,
`on_learner_alive`, `on_control`); what it says goes out through the outbox, one method per stream,
each message already stamped by the role (a lane's seqs are part of the credit protocol, not the
transport's business).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

from services.protocol import messages


class ActorOutbox(Protocol):
    def transitions(self, msg: messages.TransitionBatch) -> None:
        """A lane's batch, on the transitions key of its sender (the lane's stream id)."""

    def episode(self, msg: messages.Episode) -> None: ...

    def metrics(self, msg: messages.Metrics) -> None: ...

    def latest_weights(self, timeout: float) -> bytes | None:
        """Ask for the newest published weights (the learner serves them to late joiners)."""


@dataclass
class ActorPorts:
    out: ActorOutbox
    clock: Callable[[], float] = field(default=time.monotonic)
