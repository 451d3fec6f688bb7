"""The recorder writes what the bus carried, byte for byte, into one readable MCAP file."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from services.protocol import bus, codec, keys, messages
from services.recording.format import CONFIG_METADATA
from services.recording.reader import RecordingError, format_inspection, inspect_mcap
from services.recording.writer import Recorder, RecorderError
from tests.mcap_cuts import cut_inside_last_chunk, messages_in_complete_chunks
from tests.topology import free_port, wait_until

RUN = "rec-test"
CONFIG = {"run": RUN, "algo": "sac", "seed": 3, "sac": {"batch_size": 256, "gamma": 0.99}}


@pytest.fixture
def lone_session():
    session = bus.open_session(bus.BusConfig(listen=[f"tcp/127.0.0.1:{free_port()}"]))
    yield session
    session.close()


@pytest.fixture
def sessions():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    recorder_side = bus.open_session(bus.BusConfig(listen=[endpoint]))
    sender_side = bus.open_session(bus.BusConfig(connect=[endpoint]))
    yield recorder_side, sender_side
    sender_side.close()
    recorder_side.close()


def transition_payload(stamp: messages.Stamper, first_step: int, n: int = 64) -> bytes:
    rng = np.random.default_rng(first_step)
    return codec.encode(messages.TransitionBatch(
        stamp(), policy_version=1, first_step=first_step, obs=rng.normal(size=(n, 5)), act=rng.normal(size=(n, 2)),
        rew=rng.normal(size=n), next_obs=rng.normal(size=(n, 5)), terminated=np.zeros(n, bool),
        truncated=np.zeros(n, bool), episode=np.zeros(n, np.int64)))


def publish_all(session, streams: dict[str, list[bytes]]) -> None:
    """Put every payload of every key, waiting first for the recorder to match each publisher."""
    publishers = {key: bus.data_publisher(session, key) for key in streams}
    for publisher in publishers.values():
        assert bus.wait_for_subscriber(publisher, timeout=5.0)
    for key, payloads in streams.items():
        for payload in payloads:
            publishers[key].put(payload)


def recorded_stream(tmp_path, sessions, **recorder_options):
    """Record transitions, metrics, an episode and one malformed payload; return (path, sent)."""
    recorder_side, sender_side = sessions
    actor, learner = messages.Stamper(RUN, "actor-0"), messages.Stamper(RUN, "learner")
    sent = {
        keys.transitions_key(RUN, "actor-0"): [transition_payload(actor, 64 * i) for i in range(50)],
        keys.metrics_key(RUN, "learner"): [
            codec.encode(messages.Metrics(learner(), values={"loss": 0.5 / (i + 1), "updates": i})) for i in range(5)],
        keys.episodes_key(RUN, "actor-0"): [codec.encode(messages.Episode(
            messages.Stamper(RUN, "actor-0")(), ret=-3.5, length=1000, policy_version=1, env_steps=1000))],
        keys.metrics_key(RUN, "broken"): [b"\xc1 definitely not msgpack"],
    }
    path = tmp_path / "logs" / f"{RUN}.mcap"
    recorder = Recorder(bus.ZenohTransport(recorder_side), RUN, path, CONFIG, **recorder_options)
    publish_all(sender_side, sent)
    total = sum(len(p) for p in sent.values())
    assert wait_until(lambda: sum(recorder.counts().get(key, 0) for key in sent) == total)
    counts = recorder.counts()
    rejects = recorder.rejects.counts()
    recorder.close()
    return path, sent, counts, rejects


def test_recording_keeps_one_channel_per_key_with_identical_bytes(tmp_path, sessions):
    path, sent, counts, rejects = recorded_stream(tmp_path, sessions)
    assert {key: counts[key] for key in sent} == {key: len(p) for key, p in sent.items()}
    assert rejects["malformed"] == 1
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        received: dict[str, list[bytes]] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding == "msgpack":
                assert schema is None and channel.schema_id == 0
                received.setdefault(channel.topic, []).append(message.data)
        summary = reader.get_summary()
        metadata = {record.name: record.metadata for record in reader.iter_metadata()}
    assert received == sent
    assert sorted(c.topic for c in summary.channels.values() if c.message_encoding == "msgpack") == sorted(sent)
    assert json.loads(metadata[CONFIG_METADATA]["sac"]) == CONFIG["sac"]
    assert metadata[CONFIG_METADATA]["algo"] == '"sac"'


def test_publish_time_is_the_header_time_and_log_time_the_receive_time(tmp_path, sessions):
    path, sent, _, _ = recorded_stream(tmp_path, sessions)
    with open(path, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(topics=[keys.transitions_key(RUN, "actor-0")]):
            batch = codec.decode(message.data, messages.TransitionBatch, RUN)
            assert message.publish_time == int(batch.header.t * 1e9)
            assert message.sequence == batch.header.seq
            assert 0 <= message.log_time - message.publish_time < 10e9


def test_scalar_streams_also_get_a_json_channel_with_a_schema(tmp_path, sessions):
    path, _, counts, _ = recorded_stream(tmp_path, sessions)
    json_topic = keys.metrics_key(RUN, "learner") + "/json"
    with open(path, "rb") as stream:
        decoded = [(schema, channel, json.loads(message.data))
                   for schema, channel, message in make_reader(stream).iter_messages(topics=[json_topic])]
    assert len(decoded) == 5 == counts[json_topic]
    schema, channel, first = decoded[0]
    assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
    assert json.loads(schema.data)["properties"]["values"]["type"] == "object"
    assert first["values"] == {"loss": 0.5, "updates": 0} and first["sender"] == "learner"
    assert keys.metrics_key(RUN, "broken") + "/json" not in counts


def test_inspect_mcap_reports_channels_counts_span_and_config(tmp_path, sessions):
    path, sent, _, _ = recorded_stream(tmp_path, sessions)
    info = inspect_mcap(path)
    counts = {c.topic: c.count for c in info.channels}
    assert info.complete
    for key, payloads in sent.items():
        assert counts[key] == len(payloads)
    assert counts[keys.episodes_key(RUN, "actor-0") + "/json"] == 1
    assert info.message_count == sum(counts.values())
    assert info.config == CONFIG
    assert 0 <= info.duration_s < 10 and info.end_ns >= info.start_ns > 0
    report = format_inspection(info)
    assert keys.transitions_key(RUN, "actor-0") in report and "50" in report and "complete" in report


def test_inspect_mcap_reads_the_complete_chunks_of_a_file_torn_inside_a_chunk(tmp_path, sessions):
    path, sent, _, _ = recorded_stream(tmp_path, sessions, chunk_size=16 * 1024)  # several chunks
    torn = tmp_path / "torn.mcap"
    cut, _ = cut_inside_last_chunk(path, torn)
    topic = keys.transitions_key(RUN, "actor-0")
    expected = messages_in_complete_chunks(path, cut, topic)
    assert 0 < expected < len(sent[topic])  # the cut lost the torn chunk's messages, and only those
    info = inspect_mcap(torn)
    assert not info.complete
    assert info.config == CONFIG
    assert {c.topic: c.count for c in info.channels}[topic] == expected


def test_inspect_mcap_of_a_file_without_summary_still_counts_everything(tmp_path, sessions):
    path, sent, _, _ = recorded_stream(tmp_path, sessions)
    torn = tmp_path / "torn.mcap"
    shutil.copy(path, torn)
    with open(torn, "r+b") as stream:
        stream.truncate(os.path.getsize(torn) - 200)  # the footer and part of the summary: no chunk lost
    info = inspect_mcap(torn)
    assert not info.complete
    assert {c.topic: c.count for c in info.channels}[keys.transitions_key(RUN, "actor-0")] == 50


def test_inspect_mcap_refuses_a_file_that_is_not_mcap(tmp_path):
    other = tmp_path / "other.mcap"
    other.write_bytes(b"PK\x03\x04 not an mcap file")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        inspect_mcap(other)


RECORDER_PROCESS = """
import sys
from services.protocol import bus
from services.recording.writer import Recorder
session = bus.open_session(bus.BusConfig(listen=[sys.argv[1]]))
recorder = Recorder(bus.ZenohTransport(session), sys.argv[2], sys.argv[3], {"seed": 1}, chunk_size=int(sys.argv[4]),
                    flush_interval_s=float(sys.argv[5]))
print("ready", flush=True)
for line in sys.stdin:  # "count": how many messages the writer has taken so far
    print(sum(recorder.counts().values()), flush=True)
"""


class RecorderProcess:
    """A Recorder in a child process that a test can SIGKILL, and ask how many messages it has written."""

    def __init__(self, tmp_path, chunk_size: int, flush_interval_s: float):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.path = tmp_path / "killed.mcap"
        self.process = subprocess.Popen(
            [sys.executable, "-c", RECORDER_PROCESS, self.endpoint, RUN, str(self.path), str(chunk_size),
             str(flush_interval_s)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.process.stdout.readline().strip() == "ready"

    def written(self) -> int:
        self.process.stdin.write("count\n")
        self.process.stdin.flush()
        return int(self.process.stdout.readline())

    def kill(self) -> None:
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(10)


def complete_messages_on_disk(path) -> int:
    """What a reader gets from the file as it is on disk now (complete chunks only)."""
    try:
        return inspect_mcap(path).message_count
    except (OSError, RecordingError):
        return 0


def test_killed_recorder_loses_at_most_the_chunk_in_progress(tmp_path):
    message_bytes = len(transition_payload(messages.Stamper(RUN, "x"), 0))
    chunk_size = 4 * message_bytes  # a chunk is cut after about 4 messages; no time-based cut
    recorder = RecorderProcess(tmp_path, chunk_size, flush_interval_s=3600.0)
    try:
        sender = bus.open_session(bus.BusConfig(connect=[recorder.endpoint]))
        actor = messages.Stamper(RUN, "actor-0")
        sent = [transition_payload(actor, 64 * i) for i in range(22)]
        publish_all(sender, {keys.transitions_key(RUN, "actor-0"): sent})
        assert wait_until(lambda: recorder.written() == len(sent), 30)
        sender.close()
    finally:
        recorder.kill()
    with open(recorder.path, "rb") as stream:
        with pytest.raises(McapError):
            make_reader(stream).get_summary()
    info = inspect_mcap(recorder.path)
    assert not info.complete and info.config == {"seed": 1}
    kept = {c.topic: c.count for c in info.channels}.get(keys.transitions_key(RUN, "actor-0"), 0)
    lost = len(sent) - kept
    assert kept >= len(sent) - 5, f"only {kept} of {len(sent)} kept: more than the chunk in progress was lost"
    assert lost > 0, "nothing was in progress: the test did not kill the writer mid-chunk"


def test_killed_recorder_keeps_what_its_timed_flush_wrote(tmp_path):
    recorder = RecorderProcess(tmp_path, chunk_size=256 * 1024, flush_interval_s=0.2)
    try:
        sender = bus.open_session(bus.BusConfig(connect=[recorder.endpoint]))
        actor = messages.Stamper(RUN, "actor-0")
        sent = [transition_payload(actor, 64 * i) for i in range(20)]
        publish_all(sender, {keys.transitions_key(RUN, "actor-0"): sent})
        # One chunk holds them all: only the flush interval puts them on disk before the kill.
        assert wait_until(lambda: complete_messages_on_disk(recorder.path) == len(sent), 30)
        sender.close()
    finally:
        recorder.kill()
    info = inspect_mcap(recorder.path)
    assert {c.topic: c.count for c in info.channels} == {keys.transitions_key(RUN, "actor-0"): 20}


def test_unwritable_directory_raises_a_clear_recorder_error(tmp_path, lone_session):
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("a file where the log directory should be")
    with pytest.raises(RecorderError, match="cannot create MCAP file .*writable"):
        Recorder(bus.ZenohTransport(lone_session), RUN, blocker / "run.mcap", CONFIG)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/dev/full (a full disk) is Linux's")
def test_full_disk_raises_a_clear_recorder_error(lone_session):
    assert os.path.exists("/dev/full"), "Linux without /dev/full: cannot simulate a full disk"
    with pytest.raises(RecorderError, match="No space left"):
        Recorder(bus.ZenohTransport(lone_session), RUN, "/dev/full", CONFIG)


@pytest.mark.slow
def test_two_runs_on_one_router_each_record_only_their_own_keys(tmp_path):
    """Runs A and B share one real router; B's sender also puts on ``spf/*/transitions/0`` and ``spf/**``, which
    Zenoh hands to every subscriber they intersect, A's ``spf/A/**`` included. Each MCAP holds only its run's keys;
    the wildcard puts are counted as not this run's (before, A's file held both as channels)."""
    from tests.topology import Topology

    topo = Topology(tmp_path, "two-runs", {})
    topo.start_router()
    sessions = []
    try:
        recorders, sent = {}, {}
        for run in ("run-a", "run-b"):
            recorder_side, sender_side = topo.session(), topo.session()
            sessions += [recorder_side, sender_side]
            recorders[run] = Recorder(bus.ZenohTransport(recorder_side), run, tmp_path / f"{run}.mcap", {"run": run})
            stamp = messages.Stamper(run, "0")
            sent[run] = {keys.transitions_key(run, "0"): [transition_payload(stamp, 64 * i) for i in range(5)],
                         keys.metrics_key(run, "learner"): [codec.encode(messages.Metrics(
                             messages.Stamper(run, "learner")(), values={"updates": 1}))]}
            publish_all(sender_side, sent[run])
        stray = messages.Stamper("run-b", "0")
        strays = {"spf/*/transitions/0": [transition_payload(stray, 0)], "spf/**": [b"\x01"]}
        publish_all(sessions[-1], strays)
        for run, recorder in recorders.items():
            total = sum(len(p) for p in sent[run].values())
            assert wait_until(lambda: sum(recorder.counts().get(k, 0) for k in sent[run]) == total
                              and recorder.foreign.total + sum(recorder.counts().get(k, 0) for k in strays) == 2)
            recorder.close()
    finally:
        for session in sessions:
            session.close()
        topo.stop()
    for run in ("run-a", "run-b"):
        with open(tmp_path / f"{run}.mcap", "rb") as stream:
            topics = {channel.topic for _, channel, _ in make_reader(stream).iter_messages()}
        assert {t.removesuffix("/json") for t in topics} == set(sent[run]), topics
        assert recorders[run].foreign.total == 2
