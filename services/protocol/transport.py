"""The transport port: what the services use of a pub/sub network, as one small interface.

Two implementations: `bus.ZenohTransport` (a Zenoh session: production, the process shells) and
`services.sim.network.SimTransport` (an in-memory network on a virtual clock, every delivery chosen by
one seeded scheduler: the simulator). The roles never see either; the shells build their ports
(`learner.outbox.Outbox`, `actor.process.TransportActorOutbox`, `bus.Presence`) on a `Transport`, so the
same port code runs over Zenoh and in the simulator.

What a transport must promise (Zenoh's guarantees, which the simulator keeps and no more):
- ``publisher(key).put`` is reliable and FIFO per publisher and subscriber; across publishers and keys any
  interleaving; a put reaches the subscribers matching when it is routed (none: it is gone);
- ``declare_alive`` tokens are seen by ``watch_alive`` watchers, late, and two changes of one key may be
  merged into the latest (a token that blinked may never be seen gone); existing tokens are reported at once;
- ``serve_latest(key)`` answers ``fetch_latest(key)`` with the last value it put (late joiners), or nothing.
"""
from __future__ import annotations

import threading
from typing import Callable, Protocol

OnMessage = Callable[[str, bytes], None]
OnAliveChange = Callable[[str, bool], None]


class Declared(Protocol):
    """A subscription or token: undeclare it to stop receiving, or to withdraw the token."""

    def undeclare(self) -> None: ...


class Publisher(Protocol):
    def put(self, payload: bytes) -> None: ...


class LatestServer(Protocol):
    """Publishes on one key and answers `Transport.fetch_latest` on it with the latest payload."""

    def put(self, payload: bytes) -> None: ...

    def close(self) -> None: ...


class Transport(Protocol):
    def publisher(self, key: str) -> Publisher: ...

    def subscribe(self, key_expr: str, on_message: OnMessage) -> Declared: ...

    def declare_alive(self, key: str) -> Declared: ...

    def watch_alive(self, pattern: str, on_change: OnAliveChange) -> Declared: ...

    def serve_latest(self, key: str) -> LatestServer: ...

    def fetch_latest(self, key: str, timeout: float) -> bytes | None: ...


class Presence:
    """Who is up, from the liveliness tokens matching ``pattern``; a service can wait for the others to leave.

    ``on_change(key, alive)`` (optional) is called too, on Zenoh's callback thread.
    """

    def __init__(self, transport: Transport, pattern: str, on_change: OnAliveChange | None = None):
        self._changed = threading.Condition()
        self._up: set[str] = set()
        self._on_change = on_change
        self._subscriber = transport.watch_alive(pattern, self._on_alive)

    def _on_alive(self, key: str, alive: bool) -> None:
        with self._changed:
            (self._up.add if alive else self._up.discard)(key)
            self._changed.notify_all()
        if self._on_change is not None:
            self._on_change(key, alive)

    def up(self) -> set[str]:
        with self._changed:
            return set(self._up)

    def wait_gone(self, keys: Callable[[str], bool], timeout: float) -> bool:
        """Wait until no token for which ``keys(key)`` holds is up; False if some still are after ``timeout`` s."""
        with self._changed:
            return self._changed.wait_for(lambda: not any(keys(k) for k in self._up), timeout)

    def close(self) -> None:
        self._subscriber.undeclare()
