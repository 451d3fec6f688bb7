"""The learner itself stops on a control stop (only the learner's identity may send one under auth)."""
from __future__ import annotations

import threading

from services.learner.process import zenoh_ports
from services.learner.role import Learner
from services.protocol import bus, codec, keys, messages
from services.settings import ServiceConfig
from spf_core.prediction_quality import FUTURE_TAIL, horizon_for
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
            with zenoh_ports(session, learner) as ports:
                result.append(learner.run(ports))

    loop = threading.Thread(target=run)
    sender = None
    try:
        loop.start()
        sender = bus.open_session(bus.BusConfig(connect=[endpoint]))
        publisher = bus.data_publisher(sender, keys.control_key(RUN))
        assert bus.wait_for_subscriber(publisher, 30)
        stop = messages.Control(messages.Stamper(RUN, "operator")(), command="stop", reason="test")
        publisher.put(codec.encode(stop))
        loop.join(120)
        assert not loop.is_alive(), "the learner kept running after a stop on control"
        assert result == [0] and learner.env_steps == 0
    finally:
        learner.stop.set()
        loop.join(30)
        if sender is not None:
            sender.close()


def test_the_future_fit_says_why_it_is_missing_on_time_limited_short_episodes(tmp_path, caplog):
    """Pendulum's 200-step episodes end by time limit before the 299 steps a state needs at gamma 0.99:
    the learner reports that (metrics and one log line) instead of staying silent."""
    import logging

    import numpy as np

    cfg = ServiceConfig(run_id=RUN, learner={"checkpoint_dir": str(tmp_path)},
                        agent={"env": "Pendulum-v1", "aux": "spf", "steps": 1000})
    learner = Learner(cfg)
    n = 200
    truncated = np.zeros(n, bool)
    truncated[-1] = True
    for stream in ("0", "1"):
        learner.future_fit.recent.add(stream, np.zeros((n, 3), np.float32), np.zeros((n, 1), np.float32),
                                    np.ones((n, 3), np.float32), np.zeros(n, bool), truncated, np.zeros(n, np.int64))
    with caplog.at_level(logging.INFO, logger="spf.learner"):
        learner.future_fit.measure(learner.agent)
        learner.future_fit.measure(learner.agent)
    assert learner.future_fit.values == {"future_needs_steps": 299.0, "future_longest_episode": 200.0,
                                         "future_fits_gamma": 0.985}
    assert horizon_for(0.985, FUTURE_TAIL) <= 200 < horizon_for(0.986, FUTURE_TAIL)  # the largest that fits
    said = [r.getMessage() for r in caplog.records if "spf vs future not measured" in r.getMessage()]
    assert len(said) == 1 and "needs 299 steps" in said[0] and "longest episode so far has 200" in said[0], said
    assert "measurable with episodes of 299 steps or more" in said[0] and "--set aux.gamma=0.985" in said[0]
    # a terminated episode counts whole, however short: then the metric is there
    learner.future_fit.recent.add("2", np.zeros((50, 3), np.float32), np.zeros((50, 1), np.float32),
                                np.ones((50, 3), np.float32), np.arange(50) == 49, np.zeros(50, bool),
                                np.zeros(50, np.int64))
    learner.future_fit.measure(learner.agent)
    assert "future_cos_edge" in learner.future_fit.values and "future_needs_steps" not in learner.future_fit.values


def test_an_interrupted_learner_adds_no_evaluation_off_the_grid(tmp_path):
    cfg = ServiceConfig(run_id=RUN, learner={"checkpoint_dir": str(tmp_path)},
                        agent={"env": "Pendulum-v1", "aux": "raw", "steps": 10_000,
                               "overrides": {"train": {"eval_interval": 2000}}})
    learner = Learner(cfg)
    learner.schedule.pretrained, learner.ledger.env_steps = True, 1234
    learner.stop.set()
    learner.finish_evals(final=not learner.stop.is_set())  # what finish() asks for after an interrupt
    assert not learner.evaluator.ready and not learner.evaluator.pending  # (an evaluation would need the bus)
    # the budget's end does evaluate
    learner.evaluator.schedule(learner.env_steps, learner.schedule.pretrained, final=True)
    assert learner.evaluator.ready
