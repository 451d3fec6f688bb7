"""The actor process: the actor role (`role.py`) wired to a Zenoh session.

This shell owns what needs the bus: the subscriptions to the actor's credits, the weights, the
control key and the learner's liveliness; a liveliness token per env stream; and the publishers of
the outbox. The role does everything else, so tests drive it with fakes (`tests/test_actor_role.py`).
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Callable, Iterator

from services.protocol import bus, codec, keys, messages
from services.protocol.transport import Transport
from services.settings import ServiceConfig
from services.signals import stop_on_signals

from .ports import ActorPorts
from .role import Actor


def run_actor(cfg: ServiceConfig) -> int:
    actor = Actor(cfg)
    stop_on_signals(actor.on_stop_signal)  # docker stop / Ctrl-C: finish the step, leave cleanly
    with bus.session_for(cfg.bus) as session:
        with transport_ports(bus.ZenohTransport(session), actor, time.monotonic) as ports:
            return actor.run(ports)


class TransportActorOutbox:
    """Publishers for each env stream's transitions and episodes and the actor's metrics (on any `Transport`)."""

    def __init__(self, transport: Transport, run: str, actor_id: str, streams: list[str]):
        self.transport, self.run = transport, run
        self._transitions = {s: transport.publisher(keys.transitions_key(run, s)) for s in streams}
        self._episodes = {s: transport.publisher(keys.episodes_key(run, s)) for s in streams}
        self._metrics = transport.publisher(keys.metrics_key(run, keys.actor_service(actor_id)))

    def transitions(self, msg: messages.TransitionBatch) -> None:
        self._transitions[msg.header.sender].put(codec.encode(msg))

    def episode(self, msg: messages.Episode) -> None:
        self._episodes[msg.header.sender].put(codec.encode(msg))

    def metrics(self, msg: messages.Metrics) -> None:
        self._metrics.put(codec.encode(msg))

    def latest_weights(self, timeout: float) -> bytes | None:
        return self.transport.fetch_latest(keys.weights_key(self.run), timeout=timeout)


@contextmanager
def transport_ports(transport: Transport, actor: Actor, clock: Callable[[], float]) -> Iterator[ActorPorts]:
    """The actor's ports on ``transport``, its callbacks subscribed and its tokens declared; all undone on the way
    out. The simulator builds the same ports on its in-memory network."""
    run, streams = actor.run_id, [lane.id for lane in actor.lanes]
    subs = [transport.subscribe(keys.credits_key(run, s), actor.on_credits) for s in streams]
    subs += [transport.subscribe(keys.weights_key(run), actor.on_weights),
             transport.subscribe(keys.control_key(run), actor.on_control),
             transport.watch_alive(keys.alive_key(run, *keys.LEARNER), actor.on_learner_alive)]
    tokens = [transport.declare_alive(keys.alive_key(run, keys.ACTOR_ROLE, s)) for s in streams]
    try:
        yield ActorPorts(out=TransportActorOutbox(transport, run, actor.id, streams), clock=clock)
    finally:
        for token in tokens:
            token.undeclare()
        for sub in subs:
            sub.undeclare()
