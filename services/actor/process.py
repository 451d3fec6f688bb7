"""The actor process: the actor role (`role.py`) wired to a Zenoh session.

This shell owns what needs the bus: the subscriptions to the actor's credits, the weights, the
control key and the learner's liveliness; a liveliness token per env stream; and the publishers of
the outbox. The role does everything else, so tests drive it with fakes (`tests/test_actor_role.py`).
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Iterator

from services.protocol import bus, codec, keys, messages
from services.settings import ServiceConfig
from services.signals import stop_on_signals

from .ports import ActorPorts
from .role import Actor


def run_actor(cfg: ServiceConfig) -> int:
    actor = Actor(cfg)
    stop_on_signals(actor.on_stop_signal)  # docker stop / Ctrl-C: finish the step, leave cleanly
    with bus.session_for(cfg.bus) as session:
        with zenoh_ports(session, actor) as ports:
            return actor.run(ports)


class ZenohActorOutbox:
    """Publishers for each env stream's transitions and episodes and the actor's metrics."""

    def __init__(self, session, run: str, actor_id: str, streams: list[str]):
        self.session, self.run = session, run
        self._transitions = {s: bus.data_publisher(session, keys.transitions_key(run, s)) for s in streams}
        self._episodes = {s: bus.data_publisher(session, keys.episodes_key(run, s)) for s in streams}
        self._metrics = bus.data_publisher(session, keys.metrics_key(run, keys.actor_service(actor_id)))

    def transitions(self, msg: messages.TransitionBatch) -> None:
        self._transitions[msg.header.sender].put(codec.encode(msg))

    def episode(self, msg: messages.Episode) -> None:
        self._episodes[msg.header.sender].put(codec.encode(msg))

    def metrics(self, msg: messages.Metrics) -> None:
        self._metrics.put(codec.encode(msg))

    def latest_weights(self, timeout: float) -> bytes | None:
        return bus.fetch_latest(self.session, keys.weights_key(self.run), timeout=timeout)


@contextmanager
def zenoh_ports(session, actor: Actor) -> Iterator[ActorPorts]:
    """The actor's ports on ``session``, its callbacks subscribed and its tokens declared; all undone on the way out."""
    run, streams = actor.run_id, [lane.id for lane in actor.lanes]
    subs = [bus.subscribe(session, keys.credits_key(run, s), actor.on_credits) for s in streams]
    subs += [bus.subscribe(session, keys.weights_key(run), actor.on_weights),
             bus.subscribe(session, keys.control_key(run), actor.on_control),
             bus.watch_alive(session, keys.alive_key(run, *keys.LEARNER), actor.on_learner_alive)]
    tokens = [bus.declare_alive(session, keys.alive_key(run, keys.ACTOR_ROLE, s)) for s in streams]
    try:
        yield ActorPorts(out=ZenohActorOutbox(session, run, actor.id, streams), clock=time.monotonic)
    finally:
        for token in tokens:
            token.undeclare()
        for sub in subs:
            sub.undeclare()
