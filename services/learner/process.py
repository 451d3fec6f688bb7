"""The learner process: the learner role (`role.py`) wired to a Zenoh session.

This shell owns what needs the bus: the transitions inbox, the actors' liveliness, the control
subscriber, the learner's own liveliness token and the publishers; the role does everything else
through its ports, so tests drive it with fakes (`tests/test_learner_role.py`).
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Callable, Iterator

from services.protocol import bus, keys
from services.protocol.transport import Presence, Transport
from services.settings import ServiceConfig
from services.signals import stop_on_signals

from .outbox import Outbox
from .ports import LearnerPorts, TransitionInbox
from .role import Learner


def run_learner(cfg: ServiceConfig) -> int:
    learner = Learner(cfg)
    stop_on_signals(learner.stop.set)
    with bus.session_for(cfg.bus) as session, zenoh_ports(session, learner) as ports:
        return learner.run(ports)


def zenoh_ports(session, learner: Learner):
    """The learner's ports on a Zenoh session: a queue-backed inbox, the real clock."""
    inbox = bus.Inbox(session, keys.transitions_wildcard(learner.run_id), capacity=8192)
    return transport_ports(bus.ZenohTransport(session), learner, inbox, time.monotonic)


@contextmanager
def transport_ports(transport: Transport, learner: Learner, inbox: TransitionInbox, clock: Callable[[], float],
                    presence: type[Presence] = Presence) -> Iterator[LearnerPorts]:
    """The learner's ports on ``transport`` (``inbox`` already subscribed to the transitions), its callbacks
    subscribed, all closed on the way out. The simulator builds the same ports on its in-memory network (with a
    `Presence` that does not wait in real time)."""
    run = learner.run_id
    actors = presence(transport, keys.alive_wildcard(run, keys.ACTOR_ROLE), learner.intake.on_alive)
    control = transport.subscribe(keys.control_key(run), learner.on_control)
    token = transport.declare_alive(keys.alive_key(run, *keys.LEARNER))
    out = Outbox(transport, run)
    try:
        yield LearnerPorts(inbox=inbox, out=out, actors=actors, clock=clock)
    finally:
        inbox.close()
        control.undeclare()
        actors.close()
        out.close()
        token.undeclare()
