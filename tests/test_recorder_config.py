"""The recorder writes the learner's run config into the recording, whatever its own config says."""
from __future__ import annotations

import pytest

from services.protocol import bus, codec, errors, keys, messages
from services.recording.reader import open_recording
from services.recording.writer import Recorder
from services.settings import ServiceConfig
from tests.test_recorder import sessions  # noqa: F401 - the fixture: a recorder side and a sender side
from tests.topology import wait_until

RUN = "rec-config"


def test_the_learners_config_replaces_the_recorders_own_in_the_recording(tmp_path, sessions):
    recorder_side, sender_side = sessions
    own = ServiceConfig(run_id=RUN).recorded()  # defaults: HalfCheetah-v5, spf
    learners = ServiceConfig(run_id=RUN, agent={"env": "Pendulum-v1", "aux": "raw", "steps": 500}).recorded()
    path = tmp_path / f"{RUN}.mcap"
    recorder = Recorder(bus.ZenohTransport(recorder_side), RUN, path, own)
    publisher = bus.data_publisher(sender_side, keys.config_key(RUN))
    assert bus.wait_for_subscriber(publisher, 5.0)
    publisher.put(codec.encode(messages.RunConfigMessage(messages.Stamper(RUN, "learner")(), config=learners)))
    assert wait_until(lambda: recorder.counts().get(keys.config_key(RUN), 0) == 1, 10)
    recorder.close()
    recording = open_recording(path)
    assert recording.config["config_source"] == "learner"
    rc = recording.run_config()
    assert (rc.train.env_id, rc.aux.kind, rc.train.total_steps) == ("Pendulum-v1", "raw", 500)


def test_a_run_config_message_must_hold_json_data_and_the_resolved_config():
    stamp = messages.Stamper(RUN, "learner")
    with pytest.raises(errors.WireError):
        messages.RunConfigMessage(stamp(), config={"no": "resolved"})
    with pytest.raises(errors.WireError):
        messages.RunConfigMessage(stamp(), config={"resolved": {"x": float("nan")}})
    msg = messages.RunConfigMessage(stamp(), config={"resolved": {"train": {"env_id": "Pendulum-v1"}}, "run_id": RUN})
    assert codec.decode(codec.encode(msg), messages.RunConfigMessage, RUN).config == msg.config
