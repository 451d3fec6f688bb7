"""The learner itself stops on a control stop (only the learner's identity may send one under auth)."""
from __future__ import annotations

import threading

from services.learner.process import Learner
from services.protocol import bus, wire
from services.settings import ServiceConfig
from tests.topology import free_port

RUN = "control"


def test_a_stop_on_control_ends_the_learner_loop(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = ServiceConfig(run_id=RUN, bus={"listen": [endpoint]}, learner={"checkpoint_dir": str(tmp_path)},
                        agent={"env": "Pendulum-v1", "aux": "raw", "steps": 1000})
    learner = Learner(cfg)
    result: list[int] = []

    def run() -> None:  # Learner.run without its signal handlers (those need the main thread)
        with bus.session_for(cfg.bus) as session:
            result.append(learner._run(session))

    loop = threading.Thread(target=run)
    sender = None
    try:
        loop.start()
        sender = bus.open_session(bus.BusConfig(connect=[endpoint]))
        publisher = bus.data_publisher(sender, wire.control_key(RUN))
        assert bus.wait_for_subscriber(publisher, 30)
        publisher.put(wire.encode(wire.Control(wire.Stamper(RUN, "operator")(), command="stop", reason="test")))
        loop.join(120)
        assert not loop.is_alive(), "the learner kept running after a stop on control"
        assert result == [0] and learner.env_steps == 0
    finally:
        learner.stop.set()
        loop.join(30)
        if sender is not None:
            sender.close()
