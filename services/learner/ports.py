"""What the learner reads and writes, as ports: the Zenoh shell (`process.py`) wires them to a session,
tests wire in-memory fakes (`tests/fake_ports.py`) and drive the same role without a bus.

Everything that reaches the learner from outside comes through these (transitions from the inbox,
actors coming and going through ``Learner.on_alive``, a stop through ``Learner.on_control``), and
everything it says goes out through the outbox; the clock is a port too, so a test decides when a
lease runs out.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

from services.protocol import messages


class TransitionInbox(Protocol):
    """Actors' transition batches as (key, payload), in arrival order."""

    def drain(self, max_items: int | None = None) -> list[tuple[str, bytes]]: ...

    def get(self, timeout: float | None = None) -> tuple[str, bytes] | None: ...

    def qsize(self) -> int: ...

    def close(self) -> None: ...

    @property
    def dropped(self) -> int: ...


class LearnerOutbox(Protocol):
    """The learner's publications, one method per stream (headers stamped per key)."""

    def stamp(self, stream: str) -> messages.Header: ...

    def credit_header(self, actor: str) -> messages.Header: ...

    def run_config(self, config: dict) -> None: ...

    def weights(self, msg: messages.Weights) -> None: ...

    def credits(self, grants: list[messages.Credits]) -> None: ...

    def metrics(self, values: dict[str, float]) -> None: ...

    def eval(self, at: int, version: int, returns: list[float], lengths: list[int]) -> None: ...

    def trace(self, ops: list) -> None: ...

    def stop(self, reason: str) -> None: ...


class ActorsPresent(Protocol):
    """Which actors' liveliness tokens are up (their changes arrive through ``Learner.on_alive``)."""

    def up(self) -> set[str]: ...

    def wait_gone(self, keys: Callable[[str], bool], timeout: float) -> bool: ...


@dataclass
class LearnerPorts:
    inbox: TransitionInbox
    out: LearnerOutbox
    actors: ActorsPresent
    clock: Callable[[], float] = field(default=time.monotonic)
