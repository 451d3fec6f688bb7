"""In-memory ports for driving the learner role without a bus (see services/learner/ports.py).

What the learner publishes goes through the real wire codec (encoded and decoded back), so a fake
run also checks that every message it sends would pass the actors' strict decoding.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from services.learner.ports import LearnerPorts
from services.protocol import codec, messages


class FakeInbox:
    def __init__(self) -> None:
        self.items: deque[tuple[str, bytes]] = deque()
        self.dropped = 0

    def put(self, key: str, payload: bytes) -> None:
        self.items.append((key, payload))

    def drain(self, max_items: int | None = None) -> list[tuple[str, bytes]]:
        n = len(self.items) if max_items is None else min(max_items, len(self.items))
        return [self.items.popleft() for _ in range(n)]

    def get(self, timeout: float | None = None) -> tuple[str, bytes] | None:
        return self.items.popleft() if self.items else None  # never waits: the test is the clock

    def qsize(self) -> int:
        return len(self.items)


class FakeOutbox:
    """Keeps what the learner said, per stream, as the decoded messages a subscriber would get."""

    def __init__(self, run: str) -> None:
        self.run = run
        self.stamps: dict[str, messages.Stamper] = {}
        self.weights_sent: list[messages.Weights] = []
        self.grants: dict[str, messages.Credits] = {}  # the latest grant per actor
        self.grant_log: list[messages.Credits] = []
        self.metrics_sent: list[dict[str, float]] = []
        self.trace_ops: list[list] = []
        self.evals: list[tuple] = []
        self.stops: list[str] = []
        self.config: dict | None = None

    def stamp(self, stream: str) -> messages.Header:
        if stream not in self.stamps:
            self.stamps[stream] = messages.Stamper(self.run, "learner")
        return self.stamps[stream]()

    def credit_header(self, actor: str) -> messages.Header:
        return self.stamp(f"credits/{actor}")

    def _echo(self, msg, kind: type):
        return codec.decode(codec.encode(msg), kind, self.run)

    def run_config(self, config: dict) -> None:
        self.config = config

    def weights(self, msg: messages.Weights) -> None:
        self.weights_sent.append(self._echo(msg, messages.Weights))

    def credits(self, grants: list[messages.Credits]) -> None:
        for msg in grants:
            self.grants[msg.actor] = self._echo(msg, messages.Credits)
            self.grant_log.append(self.grants[msg.actor])

    def metrics(self, values: dict[str, float]) -> None:
        echoed = self._echo(messages.Metrics(self.stamp("metrics"), values=values), messages.Metrics)
        self.metrics_sent.append(echoed.values)

    def eval(self, at: int, version: int, returns: list[float], lengths: list[int]) -> None:
        self.evals.append((at, version, returns, lengths))

    def trace(self, ops: list) -> None:
        self.trace_ops += ops

    def stop(self, reason: str) -> None:
        self.stops.append(reason)

    @property
    def version(self) -> int:
        return self.weights_sent[-1].version if self.weights_sent else -1


class NoActors:
    """Presence of actors that leave at once when told to stop."""

    def up(self) -> set[str]:
        return set()

    def wait_gone(self, keys, timeout: float) -> bool:
        return True


@dataclass
class FakeClock:
    t: float = 1000.0

    def __call__(self) -> float:
        return self.t


@dataclass
class FakeWorld:
    """The ports plus what the test keeps in hand: the inbox to put into, the outbox to read."""

    run: str
    inbox: FakeInbox = field(default_factory=FakeInbox)
    clock: FakeClock = field(default_factory=FakeClock)

    def __post_init__(self) -> None:
        self.out = FakeOutbox(self.run)
        self.ports = LearnerPorts(inbox=self.inbox, out=self.out, actors=NoActors(), clock=self.clock)


def rows(run: str, sender: str, seq: int, n: int, first_step: int = 0, version: int = 0, obs_dim: int = 3,
         act_dim: int = 1, logp: bool = False, seed: int = 0) -> messages.TransitionBatch:
    """``n`` plausible transitions of Pendulum's shapes (random values inside every bound)."""
    rng = np.random.default_rng([seed, seq])
    obs = rng.uniform(-1, 1, (n + 1, obs_dim)).astype(np.float32)
    return messages.TransitionBatch(messages.Header(run, sender, seq, 0.0), policy_version=version,
                                first_step=first_step, obs=obs[:-1], act=rng.uniform(-1, 1, (n, act_dim)),
                                rew=rng.uniform(-1, 0, n),
                                next_obs=obs[1:], terminated=np.zeros(n, bool), truncated=np.zeros(n, bool),
                                episode=np.zeros(n, np.int64), logp=rng.uniform(-2, 0, n) if logp else None)


class FakeActorOutbox:
    """Keeps an actor's batches (per stream), episodes and metrics; serves ``served`` as the latest weights."""

    def __init__(self) -> None:
        self.batches: dict[str, list[messages.TransitionBatch]] = {}
        self.episodes: list[messages.Episode] = []
        self.metrics_sent: list[dict[str, float]] = []
        self.served: bytes | None = None

    def transitions(self, msg: messages.TransitionBatch) -> None:
        self.batches.setdefault(msg.header.sender, []).append(msg)

    def episode(self, msg: messages.Episode) -> None:
        self.episodes.append(msg)

    def metrics(self, msg: messages.Metrics) -> None:
        self.metrics_sent.append(msg.values)

    def latest_weights(self, timeout: float) -> bytes | None:
        return self.served

    def sizes(self, stream: str) -> list[int]:
        return [b.n for b in self.batches.get(stream, [])]

    def seqs(self, stream: str) -> list[int]:
        return [b.header.seq for b in self.batches.get(stream, [])]
