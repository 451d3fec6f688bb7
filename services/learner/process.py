"""The learner process: the learner role (`role.py`) wired to a Zenoh session.

This shell owns what needs the bus: the transitions inbox, the actors' liveliness, the control
subscriber, the learner's own liveliness token and the publishers; the role does everything else
through its ports, so tests drive it with fakes (`tests/test_learner_role.py`).
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Iterator

from services.protocol import bus, keys
from services.settings import ServiceConfig
from services.signals import stop_on_signals

from .outbox import Outbox
from .ports import LearnerPorts
from .role import Learner


def run_learner(cfg: ServiceConfig) -> int:
    learner = Learner(cfg)
    stop_on_signals(learner.stop.set)
    with bus.session_for(cfg.bus) as session:
        with zenoh_ports(session, learner) as ports:
            return learner.run(ports)


@contextmanager
def zenoh_ports(session, learner: Learner) -> Iterator[LearnerPorts]:
    """The learner's ports on ``session``, its callbacks subscribed, all closed on the way out."""
    run = learner.run_id
    inbox = bus.Inbox(session, keys.transitions_wildcard(run), capacity=8192)
    actors = bus.Presence(session, keys.alive_wildcard(run, keys.ACTOR_ROLE), learner.intake.on_alive)
    control = bus.subscribe(session, keys.control_key(run), learner.on_control)
    token = bus.declare_alive(session, keys.alive_key(run, *keys.LEARNER))
    out = Outbox(session, run)
    try:
        yield LearnerPorts(inbox=inbox, out=out, actors=actors, clock=time.monotonic)
    finally:
        inbox.close()
        control.undeclare()
        actors.close()
        out.close()
        token.undeclare()
