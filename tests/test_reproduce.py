"""Exact reproduction: an asynchronous 2-actor run, re-run offline from its MCAP, ends with identical weights."""
import shutil
import subprocess
import sys

import pytest

from mcap.reader import make_reader

from services.exit_codes import ExitCode
from services.offline.reproduce import ReproduceError, read_recording, reproduce
from services.protocol import keys
from tests.recorded_run import RUN, RUN_STEPS, SHARED_RUN_GROUP, run_up

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group(SHARED_RUN_GROUP)]  # the shared recorded run


def spf(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_reproduce_gives_identical_final_weights(recorded_run):
    mcap, checkpoint = recorded_run.mcap, recorded_run.checkpoint
    out = spf("reproduce", str(mcap), "--checkpoint", str(checkpoint))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "identical" in out.stdout
    hashes = {line.split()[0]: line.split()[-1] for line in out.stdout.splitlines() if "sha256" in line}
    assert len(set(hashes.values())) == 1 and len(hashes) == 3, hashes


def test_reproduce_with_a_later_attempts_checkpoint_says_so_not_different(recorded_run, tmp_path):
    """A later attempt resumes the run from its end (1200 env steps) to 1500 and overwrites latest.pt; the
    first attempt's recording still reproduces, and the checkpoint is named as the other attempt's."""
    shutil.copytree(recorded_run.mcap.parent, tmp_path / RUN)
    later = run_up(RUN, tmp_path, 0, RUN_STEPS + 300, "--resume")
    assert later.returncode == 0, later.stdout[-2000:] + later.stderr[-2000:]
    first = tmp_path / RUN / recorded_run.mcap.name
    out = spf("reproduce", str(first), "--checkpoint", str(tmp_path / RUN / "checkpoints" / "latest.pt"))
    assert out.returncode == ExitCode.UNREADABLE_INPUT, out.stdout + out.stderr
    assert "the recording alone: identical" in out.stdout and "DIFFERENT" not in out.stdout
    said = " ".join(out.stderr.split())
    assert f"holds the run at {RUN_STEPS + 300:,} env steps, later than where" in said, said
    assert "another attempt's checkpoint" in said, said


def test_a_truncated_recording_is_reported_as_truncated_torn_or_recovered(recorded_run, tmp_path):
    mcap = recorded_run.mcap
    broken = tmp_path / "broken.mcap"
    shutil.copy(mcap, broken)
    with open(broken, "r+b") as f:  # a recorder killed mid-run: the tail and the footer are gone
        f.truncate(broken.stat().st_size // 2)
    fixed = tmp_path / "fixed.mcap"
    assert spf("recover", str(broken), "-o", str(fixed)).returncode == 0
    for path in (broken, fixed):  # the torn file is read up to its last complete chunk, like the recovered one
        with pytest.raises(ReproduceError, match="ends before the learner's final state hash.*truncated"):
            reproduce(path)
    out = spf("reproduce", str(broken))
    assert out.returncode == ExitCode.UNREADABLE_INPUT and "truncated" in out.stderr, out.stdout + out.stderr


def test_a_recording_missing_a_trace_message_in_the_middle_is_refused(recorded_run, tmp_path):
    mcap = recorded_run.mcap
    holed = tmp_path / "holed.mcap"
    drop_one_message(mcap, holed, topic=keys.trace_key(RUN), index=1)
    with pytest.raises(ReproduceError, match=r"misses trace messages \[1\]"):
        reproduce(holed)


def test_a_recording_missing_an_ingested_batch_is_refused(recorded_run, tmp_path):
    mcap = recorded_run.mcap
    holed = tmp_path / "holed.mcap"
    drop_one_message(mcap, holed, topic=keys.transitions_key(RUN, "0"), index=3)
    with pytest.raises(ReproduceError, match="seq 3 of actor 0 was ingested online but is not recorded"):
        reproduce(holed)


def drop_one_message(source, target, topic: str, index: int) -> None:
    """Copy a recording without the ``index``-th message (in log-time order) on ``topic``."""
    seen = copy_recording(source, target, skip=lambda t, i: t == topic and i == index)
    assert seen.get(topic, 0) > index, f"{topic} has only {seen.get(topic, 0)} messages"


def copy_recording(source, target, skip=lambda topic, i: False, after=lambda topic, i, data: []) -> dict[str, int]:
    """Copy a recording message by message (log-time order): ``skip(topic, i)`` drops the i-th message of a topic,
    ``after(topic, i, data)`` returns (topic, data) pairs to record right after it (on the topic's channel).
    Returns how many messages each topic had."""
    from mcap.writer import Writer

    with open(source, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        with open(target, "wb") as out:
            writer = Writer(out)
            writer.start()
            ids, by_topic = {}, {}
            for schema in summary.schemas.values():
                ids[("s", schema.id)] = writer.register_schema(schema.name, schema.encoding, schema.data)
            for channel in summary.channels.values():
                ids[channel.id] = by_topic[channel.topic] = writer.register_channel(
                    channel.topic, channel.message_encoding, ids.get(("s", channel.schema_id), 0),
                    dict(channel.metadata))
            for record in reader.iter_metadata():
                writer.add_metadata(record.name, dict(record.metadata))
            seen: dict[str, int] = {}
            for _, channel, message in reader.iter_messages(log_time_order=True):
                i = seen[channel.topic] = seen.get(channel.topic, -1) + 1
                if not skip(channel.topic, i):
                    writer.add_message(ids[channel.id], message.log_time, message.data, message.publish_time,
                                       message.sequence)
                for topic, data in after(channel.topic, i, message.data):
                    writer.add_message(by_topic[topic], message.log_time + 1, data, message.log_time + 1, 0)
            writer.finish()
    return {t: n + 1 for t, n in seen.items()}


def test_a_recording_with_refused_and_spoofed_batches_reproduces_identically(recorded_run, tmp_path):
    """What an attacked run's recording holds beside the genuine batches: a malformed payload, a second copy of a
    seq with other data (a duplicate the learner dropped), and actor 1 naming sender 0 in the header on its own key
    (refused as wrong sender). The recorder keeps them all; the replay takes each batch by the key it came on and
    the first valid copy, as the learner did, so the run reproduces to the same weights (a header-keyed, last-one-
    wins replay came out DIFFERENT, and the malformed payload crashed it)."""
    import msgpack

    mcap, checkpoint = recorded_run.mcap, recorded_run.checkpoint

    def attack(topic: str, i: int, data: bytes) -> list[tuple[str, bytes]]:
        if topic == keys.transitions_key(RUN, "0") and i == 3:
            genuine = msgpack.unpackb(data)
            other = dict(genuine, rew={**genuine["rew"], "data": bytes(len(genuine["rew"]["data"]))})
            spoof = dict(other, sender="0")
            return [(topic, b"\x00not msgpack"), (topic, msgpack.packb(other)),
                    (keys.transitions_key(RUN, "1"), msgpack.packb(spoof))]
        return []

    attacked = tmp_path / "attacked.mcap"
    copy_recording(mcap, attacked, after=attack)
    result = reproduce(attacked)
    assert result.identical, (result.final_hash, result.recorded_hash)
    out = spf("reproduce", str(attacked), "--checkpoint", str(checkpoint))
    assert out.returncode == 0 and "identical" in out.stdout, out.stdout + out.stderr


def test_distributed_ppo_assembles_epochs_from_two_actors_and_reproduces(tmp_path):
    proc = spf("up", "--env", "InvertedPendulum-v5", "--algo", "ppo", "--aux", "spf", "--steps", "1750",
               "--actors", "2", "--run-id", "ppo", "--out", str(tmp_path), "--set", "train.warmup_steps=1000",
               "--set", "train.pretrain_updates=20", "--set", "ppo.rollout_steps=250",
               "--set", "train.eval_interval=875", "--set", "train.eval_episodes=2")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    learner_log = (tmp_path / "ppo" / "logs" / "learner.log").read_text()
    assert "step budget reached at 1750 env steps, 3 updates" in learner_log  # (1750 - 1000) / 250 epochs
    assert "stale 0" in learner_log
    (mcap,) = (tmp_path / "ppo").glob("*.mcap")
    result = reproduce(mcap)
    assert result.identical, (result.final_hash, result.recorded_hash)
    ppo_ops = [op for trace in read_recording(mcap)[3] for op in trace.ops if op[0] == "ppo"]
    assert len(ppo_ops) == 3
    assert all({pair[0] for pair in op[1]} == {"0", "1"} for op in ppo_ops)  # each epoch holds both actors' data
