"""An in-memory network on a virtual clock, every delivery chosen by one seeded scheduler.

The model keeps what Zenoh promises (`services.protocol.transport`) and no more:
- a put is delivered to each subscriber matching its key when it is sent, after a drawn delay (usually
  milliseconds, sometimes seconds), FIFO per (publisher, subscriber); any interleaving across publishers;
- liveliness: tokens of one key merge (a watcher sees 0 -> 1 and 1 -> 0, not each token); a change reaches each
  watcher after a drawn delay, FIFO per (watcher, key), and may be merged into the key's state at delivery time
  (a token that blinked may never be seen gone); a new watcher is told the tokens already up;
- a node (one process's session) can be killed (its tokens withdrawn, nothing more delivered to it), paused (what
  is sent to it waits; past `ZENOH_LEASE_S` the router drops it: its tokens go, what is sent to it meanwhile is
  lost, and on resuming it reconnects and redeclares them), and the router can restart (every token gone, every
  message in flight lost, then all sessions reconnect and redeclare);
- `fetch_latest` answers at once with the serving node's latest value, or None if it is down.
"""
from __future__ import annotations

import heapq
import random
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

from services.protocol.transport import OnAliveChange, OnMessage

ZENOH_LEASE_S = 10.0  # Zenoh's default session lease: a silent session is dropped by the router after it


def key_matches(expr: str, key: str) -> bool:
    """Zenoh's key-expression match of a concrete ``key``: ``*`` is one chunk, ``**`` any number (zero included)."""
    return _match(expr.split("/"), key.split("/"))


def _match(expr: list[str], key: list[str]) -> bool:
    if not expr:
        return not key
    if expr[0] == "**":
        return any(_match(expr[1:], key[i:]) for i in range(len(key) + 1))
    return bool(key) and (expr[0] == "*" or expr[0] == key[0]) and _match(expr[1:], key[1:])


class Scheduler:
    """The virtual clock and one seeded queue of events; ``log`` keeps what ran (a failing seed prints it)."""

    def __init__(self, seed: int, log_limit: int = 200_000):
        self.rng = random.Random(seed)
        self.t = 0.0
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._n = 0
        self.log: list[str] = []
        self.log_limit = log_limit

    def at(self, t: float, fn: Callable[[], None]) -> None:
        self._n += 1
        heapq.heappush(self._heap, (max(t, self.t), self._n, fn))

    def after(self, dt: float, fn: Callable[[], None]) -> None:
        self.at(self.t + dt, fn)

    def note(self, what: str) -> None:
        if len(self.log) < self.log_limit:
            self.log.append(f"{self.t:10.4f} {what}")

    def run_one(self) -> bool:
        """Run the next event (time never goes back); False when none is left."""
        if not self._heap:
            return False
        t, _, fn = heapq.heappop(self._heap)
        self.t = max(self.t, t)
        fn()
        return True


@dataclass
class Delays:
    """The network's delay distribution: ``fast_s`` most of the time, up to ``slow_s`` with probability ``p_slow``."""

    fast_s: float = 0.005
    slow_s: float = 2.0
    p_slow: float = 0.02
    p_merge: float = 0.3  # a liveliness change delivered as the key's state at delivery time

    def draw(self, rng: random.Random) -> float:
        return rng.uniform(0, self.slow_s) if rng.random() < self.p_slow else rng.uniform(0.0002, self.fast_s)


@dataclass
class Node:
    """One process's session: what it declared, and whether it is up, paused or dropped by the router."""

    name: str
    up: bool = True
    paused_until: float = 0.0
    connected: bool = True
    tokens: list[str] = field(default_factory=list)
    wake: Callable[[], None] | None = None  # the role's loop, woken when something is delivered to it


@dataclass
class Sub:
    node: Node
    expr: str
    on_message: OnMessage
    active: bool = True

    def undeclare(self) -> None:
        self.active = False


@dataclass
class Watch:
    node: Node
    expr: str
    on_change: OnAliveChange
    told: dict[str, bool] = field(default_factory=dict)
    active: bool = True

    def undeclare(self) -> None:
        self.active = False


class SimNetwork:
    def __init__(self, sched: Scheduler, delays: Delays | None = None):
        self.sched, self.delays = sched, delays or Delays()
        self.subs: list[Sub] = []
        self.watches: list[Watch] = []
        self.tokens: Counter[str] = Counter()
        self.latest: dict[str, tuple[Node, bytes]] = {}
        self.fifo: dict[tuple[int, int], float] = {}
        self.epoch = 0  # bumped by a router restart: what was in flight before is lost
        self.router_up = True
        self.taps: list[OnMessage] = []  # see every put as it is sent (the simulator's recorder)
        self.nodes: list[Node] = []

    def transport(self, name: str) -> "SimTransport":
        node = Node(name, connected=self.router_up)  # a process started while the router is down connects later
        self.nodes.append(node)
        return SimTransport(self, node)

    # data
    def put(self, node: Node, publisher: int, key: str, payload: bytes) -> None:
        if not self.reachable(node):
            return
        for tap in self.taps:
            tap(key, payload)
        for sub in self.subs:
            if sub.active and key_matches(sub.expr, key):
                self.schedule_delivery(publisher, sub, key, payload)

    def schedule_delivery(self, publisher: int, sub: Sub, key: str, payload: bytes) -> None:
        lane = (publisher, id(sub))
        t = max(self.sched.t + self.delays.draw(self.sched.rng), self.fifo.get(lane, 0.0))
        self.fifo[lane] = t
        epoch = self.epoch
        self.sched.at(t, lambda: self.deliver(sub, key, payload, epoch))

    def deliver(self, sub: Sub, key: str, payload: bytes, epoch: int) -> None:
        node = sub.node
        if epoch != self.epoch or not sub.active or not node.up or not node.connected:
            return
        if node.paused_until > self.sched.t:  # a paused process reads it when it runs again, in order
            self.sched.at(node.paused_until, lambda: self.deliver(sub, key, payload, epoch))
            return
        sub.on_message(key, payload)
        if node.wake is not None:
            node.wake()

    def reachable(self, node: Node) -> bool:
        return node.up and node.connected and self.router_up

    # liveliness
    def declare_token(self, node: Node, key: str) -> None:
        node.tokens.append(key)
        if self.reachable(node):
            self.token_change(key, +1)

    def withdraw_token(self, node: Node, key: str) -> None:
        if key in node.tokens:
            node.tokens.remove(key)
            if self.reachable(node):
                self.token_change(key, -1)

    def token_change(self, key: str, delta: int) -> None:
        before = self.tokens[key] > 0
        self.tokens[key] += delta
        after = self.tokens[key] > 0
        if before != after:
            for watch in self.watches:
                if watch.active and key_matches(watch.expr, key):
                    self.schedule_liveliness(watch, key, after)

    def schedule_liveliness(self, watch: Watch, key: str, alive: bool) -> None:
        lane = (-1, id(watch), key)
        t = max(self.sched.t + self.delays.draw(self.sched.rng), self.fifo.get(lane, 0.0))
        self.fifo[lane] = t
        merged = self.sched.rng.random() < self.delays.p_merge
        self.sched.at(t, lambda: self.tell(watch, key, alive, merged))

    def tell(self, watch: Watch, key: str, alive: bool, merged: bool) -> None:
        node = watch.node
        if not watch.active or not node.up or not node.connected:
            return
        if node.paused_until > self.sched.t:
            self.sched.at(node.paused_until, lambda: self.tell(watch, key, alive, merged))
            return
        state = self.tokens[key] > 0 if merged else alive
        if watch.told.get(key, False) == state:
            return
        watch.told[key] = state
        self.sched.note(f"{node.name} sees {key} {'up' if state else 'gone'}")
        watch.on_change(key, state)
        if node.wake is not None:
            node.wake()

    def watch(self, node: Node, expr: str, on_change: OnAliveChange) -> Watch:
        watch = Watch(node, expr, on_change)
        self.watches.append(watch)
        for key, n in sorted(self.tokens.items()):  # liveliness history: who is up already
            if n > 0 and key_matches(expr, key):
                self.schedule_liveliness(watch, key, True)
        return watch

    # faults
    def kill(self, node: Node) -> None:
        """The process dies: its tokens go, nothing more reaches it."""
        for key in list(node.tokens):
            self.withdraw_token(node, key)
        node.up = False
        self.sched.note(f"{node.name} killed")

    def disconnect(self, node: Node) -> None:
        """The router drops the session (lease missed): its tokens are seen gone; it keeps its declarations."""
        if node.connected and node.up:
            for key in node.tokens:
                self.token_change(key, -1)
            node.connected = False
            self.sched.note(f"{node.name} dropped by the router")
            for watch in self.watches_of(node):  # its session undeclares what it learned through the router
                for key in [k for k, up in watch.told.items() if up]:
                    watch.told[key] = False
                    watch.on_change(key, False)

    def reconnect(self, node: Node) -> None:
        if not node.connected and node.up and self.router_up:
            node.connected = True
            for key in node.tokens:
                self.token_change(key, +1)
            self.sched.note(f"{node.name} reconnected")
            for watch in self.watches_of(node):  # the router tells it the tokens up (liveliness history)
                for key, n in sorted(self.tokens.items()):
                    if n > 0 and key_matches(watch.expr, key):
                        self.schedule_liveliness(watch, key, True)

    def watches_of(self, node: Node) -> list[Watch]:
        return [w for w in self.watches if w.active and w.node is node]

    def restart_router(self, down_s: float) -> None:
        """Every session loses its router for ``down_s``: all tokens gone, what is in flight lost, then back."""
        self.epoch += 1
        for node in self.nodes:
            self.disconnect(node)
        self.router_up = False
        self.sched.note(f"router down for {down_s:.2f} s")

        def back() -> None:
            self.router_up = True
            for node in self.nodes:
                if node.up and node.paused_until <= self.sched.t:
                    self.reconnect(node)
        self.sched.after(down_s, back)


class _Publisher:
    def __init__(self, transport: "SimTransport", key: str):
        self.transport, self.key = transport, key

    def put(self, payload: bytes) -> None:
        self.transport.net.put(self.transport.node, id(self), self.key, bytes(payload))


class _Token:
    def __init__(self, transport: "SimTransport", key: str):
        self.transport, self.key = transport, key

    def undeclare(self) -> None:
        self.transport.net.withdraw_token(self.transport.node, self.key)


class _LatestServer:
    def __init__(self, transport: "SimTransport", key: str):
        self.transport, self.key = transport, key
        self.publisher = _Publisher(transport, key)

    def put(self, payload: bytes) -> None:
        self.transport.net.latest[self.key] = (self.transport.node, bytes(payload))
        self.publisher.put(payload)

    def close(self) -> None:
        self.transport.net.latest.pop(self.key, None)


class SimTransport:
    """The transport port of one node on the simulated network."""

    def __init__(self, net: SimNetwork, node: Node):
        self.net, self.node = net, node

    def publisher(self, key: str) -> _Publisher:
        return _Publisher(self, key)

    def subscribe(self, key_expr: str, on_message: OnMessage) -> Sub:
        sub = Sub(self.node, key_expr, on_message)
        self.net.subs.append(sub)
        return sub

    def declare_alive(self, key: str) -> _Token:
        self.net.declare_token(self.node, key)
        return _Token(self, key)

    def watch_alive(self, pattern: str, on_change: OnAliveChange) -> Watch:
        return self.net.watch(self.node, pattern, on_change)

    def serve_latest(self, key: str) -> _LatestServer:
        return _LatestServer(self, key)

    def fetch_latest(self, key: str, timeout: float) -> bytes | None:
        server = self.net.latest.get(key)
        if server is None or not self.net.reachable(server[0]) or not self.net.reachable(self.node):
            return None
        return server[1]
