"""Offline tools work on a real recording: replay, recover, eval, learn-offline and the plots.

One small real run (`spf up`, Pendulum, SAC-SPF, two actors) is recorded once (tests/recorded_run.py);
replays go over real Zenoh sessions on loopback, and every file is a real MCAP file.
"""
from __future__ import annotations

import collections
import json
import math
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from PIL import Image
from typer.testing import CliRunner

from services.offline import curves, evaluate, learn, plots, replay
from services.offline.evaluate import load_recorded_policy
from services.protocol import bus, codec, keys, messages
from services.recording import reader, recover
from tests.mcap_cuts import cut_inside_last_chunk, messages_in_complete_chunks
from tests.topology import free_port
from services.cli import app
from spf_core.analysis import evaluation_seed
from spf_core.checkpoint import load_checkpoint
from spf_core.inference import load_policy

from tests.recorded_run import REPO, RUN, RUN_STEPS, SHARED_RUN_GROUP, RecordedRun, record_run

pytestmark = pytest.mark.xdist_group(SHARED_RUN_GROUP)


def spf(*args: str):
    """Run an `spf` command in-process (the real app, no subprocess start-up cost)."""
    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def run(recorded_run) -> RecordedRun:
    return recorded_run


@pytest.fixture(scope="module")
def ofe_checkpoint(run, tmp_path_factory) -> tuple[Path, str]:
    """`spf learn-offline --aux ofe` on the SPF recording: (checkpoint, its console output)."""
    out = tmp_path_factory.mktemp("offline-ofe") / "ofe.pt"
    result = spf("learn-offline", run.mcap, "--aux", "ofe", "--updates", "30", "--log-every", "10", "--out", out)
    assert result.exit_code == 0, result.output
    return out, result.output


def recorded_wire_messages(path: Path) -> dict[str, list[bytes]]:
    """Every msgpack payload per key, in file order, read with the plain mcap reader."""
    out: dict[str, list[bytes]] = collections.defaultdict(list)
    with open(path, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            if channel.message_encoding == "msgpack":
                out[channel.topic].append(bytes(message.data))
    return out


# ---- replay ---------------------------------------------------------------------------------------------
def test_replay_delivers_every_wire_message_in_order_with_identical_bytes(run):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    received: dict[str, list[bytes]] = collections.defaultdict(list)
    lock = threading.Lock()

    def on_message(key: str, payload: bytes) -> None:
        with lock:
            received[key].append(payload)

    expected = recorded_wire_messages(run.mcap)
    total = sum(map(len, expected.values()))
    session = bus.open_session(bus.BusConfig(listen=[endpoint]))
    try:
        subscriber = bus.subscribe(session, keys.run_wildcard(RUN), on_message)
        done = subprocess.run([sys.executable, "-m", "services.cli", "replay", str(run.mcap), "--speed", "max",
                               "--connect", endpoint, "--wait-subscriber"],
                              cwd=REPO, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stdout + done.stderr
        deadline = time.monotonic() + 10
        while sum(map(len, received.values())) < total and time.monotonic() < deadline:
            time.sleep(0.05)
        subscriber.undeclare()
    finally:
        session.close()
    assert set(received) == set(expected), "replay must cover exactly the msgpack channels (no /json twins)"
    for key, payloads in expected.items():
        assert received[key] == payloads, f"{key}: {len(received[key])} of {len(payloads)} messages, or reordered"
    assert f"replayed {total} messages" in done.stderr + done.stdout


def test_replay_keeps_recorded_pace_and_only_selected_topics(run):
    recording = reader.open_recording(run.mcap)
    topics = replay.select_topics(recording, ["weights", "eval"])
    assert topics == [keys.eval_key(RUN), keys.weights_key(RUN)]
    log_times = [m.log_time for m in reader.iter_messages(run.mcap, topics)]
    assert log_times == sorted(log_times)
    speed = 20.0
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    received = collections.Counter()
    listener = bus.open_session(bus.BusConfig(listen=[endpoint]))
    sender = bus.open_session(bus.BusConfig(connect=[endpoint], listen=["tcp/127.0.0.1:0"]))
    try:
        subscriber = bus.subscribe(listener, keys.run_wildcard(RUN), lambda key, _: received.update([key]))
        stats = replay.replay(recording, sender, speed=speed, topics=topics, wait_subscriber_s=5.0)
        deadline = time.monotonic() + 5
        while sum(received.values()) < stats.sent and time.monotonic() < deadline:
            time.sleep(0.02)
        subscriber.undeclare()
    finally:
        sender.close()
        listener.close()
    span_s = (log_times[-1] - log_times[0]) / 1e9
    assert stats.sent == len(log_times) and not stats.unmatched
    assert stats.seconds >= 0.9 * span_s / speed, (stats.seconds, span_s)
    assert received == collections.Counter({t: recording.channels[t].count for t in topics})


# ---- recover --------------------------------------------------------------------------------------------
def test_recover_keeps_every_message_of_the_complete_chunks(run, tmp_path):
    broken = tmp_path / "broken.mcap"
    cut, torn_chunk_start = cut_inside_last_chunk(run.mcap, broken)
    with open(broken, "rb") as stream, pytest.raises(Exception):
        make_reader(stream).get_summary()  # a torn file has no footer: the indexed reader refuses it
    fixed = tmp_path / "fixed.mcap"
    result = spf("recover", broken, "-o", fixed)
    assert result.exit_code == 0, result.output
    expected = messages_in_complete_chunks(run.mcap, cut)
    with open(fixed, "rb") as stream:
        indexed = make_reader(stream)
        summary = indexed.get_summary()
        assert summary is not None and summary.statistics.message_count == expected
        metadata = {m.name: dict(m.metadata) for m in indexed.iter_metadata()}
        decoded = 0
        for _, channel, message in indexed.iter_messages(log_time_order=False):
            if channel.message_encoding == "msgpack":
                codec.decode(message.data, codec.message_type_for_key(channel.topic), RUN)
            else:
                json.loads(message.data)
            decoded += 1
    assert decoded == expected
    assert "resolved" in metadata["spf.config"] and metadata["spf.recording"]["run"] == RUN
    assert f"recovered {expected} messages" in result.output
    kept = torn_chunk_start  # everything before the torn chunk (the last whole chunk's indexes included)
    assert f"{kept} of {cut} bytes kept, {cut - kept} bytes lost at the tail" in result.output
    torn = [(m.topic, m.data) for m in reader.iter_messages(broken)]
    assert torn == [(m.topic, m.data) for m in reader.iter_messages(fixed)], "torn and recovered files must agree"


def test_recover_of_a_complete_file_loses_nothing(run, tmp_path):
    report = recover.recover(run.mcap, tmp_path / "copy.mcap")
    assert report.input_complete and report.bytes_lost == 0
    assert report.messages == reader.open_recording(run.mcap).inspection.message_count


# ---- eval -----------------------------------------------------------------------------------------------
def test_eval_of_the_latest_recorded_version_prints_a_finite_mean(run):
    result = spf("eval", run.mcap, "--version", "latest", "--episodes", "2")
    assert result.exit_code == 0, result.output
    mean = float(re.search(r"mean (-?[\d.]+)", result.output).group(1))
    assert math.isfinite(mean) and "over 2 episodes" in result.output


def test_recorded_latest_weights_act_exactly_like_the_final_checkpoint(run):
    recorded = evaluate.evaluate_recorded(reader.open_recording(run.mcap), "latest", episodes=2)
    checkpoint = evaluate.evaluate_checkpoint(run.checkpoint, episodes=2)
    assert recorded.returns == checkpoint.returns


def plain_env_returns(policy, episodes: int) -> list[float]:
    """What a user writes: gym.make, reset on the evaluation seeds, step with the policy's actions."""
    env, returns = policy.make_env(), []
    for i in range(episodes):
        obs, _ = env.reset(seed=evaluation_seed(policy.cfg) + i)
        done, ret = False, 0.0
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy.act(obs))
            ret, done = ret + float(reward), terminated or truncated
        returns.append(ret)
    return returns


def test_a_checkpoint_acts_from_python_on_the_plain_env_and_scores_what_spf_eval_reports(run):
    result = spf("eval", "--checkpoint", run.checkpoint, "--episodes", "2")
    assert result.exit_code == 0, result.output
    reported = float(re.search(r"mean (-?[\d.]+)", result.output).group(1))
    policy = load_policy(run.checkpoint)
    assert policy.env_id == "Pendulum-v1" and policy.action_space.high[0] == 2.0  # not the agents' [-1, 1]
    assert np.mean(plain_env_returns(policy, 2)) == pytest.approx(reported, abs=0.006)  # printed to 2 decimals
    obs = np.array([1.0, 0.0, 0.5], np.float32)
    recorded = load_recorded_policy(run.mcap, "latest")  # the same final weights, from the recording
    assert np.array_equal(recorded.act(obs), policy.act(obs)) and policy.predict(obs)[0].shape == (1,)
    sampled = np.stack([policy.act(obs, deterministic=False) for _ in range(20)])
    assert np.all(np.abs(sampled) <= 2.0) and np.ptp(sampled) > 0  # samples spread inside the env's bounds


def test_eval_names_the_missing_version(run):
    result = CliRunner().invoke(app, ["eval", str(run.mcap), "--version", "99999"])
    assert result.exit_code == 1 and "no weights version 99999" in result.output


# ---- learn-offline -------------------------------------------------------------------------------------
def test_replay_buffer_holds_every_recorded_transition(run):
    recording = reader.open_recording(run.mcap)
    rows = sum(codec.decode(m.data, messages.TransitionBatch, RUN).n
               for m in reader.iter_messages(run.mcap, reader.topics_of_stream(recording, "transitions")))
    buffer = learn.build_replay_buffer(learn.load_transitions(recording))
    assert len(buffer) == rows == RUN_STEPS
    assert np.abs(buffer.act[: len(buffer)]).max() <= 1.0


def test_learn_offline_trains_another_aux_kind_from_the_spf_recording(ofe_checkpoint):
    path, output = ofe_checkpoint
    state = load_checkpoint(path)
    cfg = json.loads(state["agent"]["config"])
    assert cfg["aux"]["kind"] == "ofe" and cfg["algo"] == "sac" and cfg["train"]["env_id"] == "Pendulum-v1"
    assert int(state["agent"]["modules"]["rl_updates"]) == 30
    losses = [float(v) for v in re.findall(r"_loss=(\S+)", output)]
    assert len(losses) >= 3 * 4 and all(math.isfinite(v) for v in losses), output


# ---- plots ----------------------------------------------------------------------------------------------
def png_size(path: Path) -> tuple[int, int]:
    with Image.open(path) as image:
        image.verify()
    with Image.open(path) as image:
        return image.size


def expected_pixels(fig) -> tuple[int, int]:
    width, height = fig.get_size_inches() * plots.DPI
    return round(width), round(height)


def test_plot_curves_draws_one_line_per_variant_with_a_seed_band(run, tmp_path, tmp_path_factory):
    copy = tmp_path / "copy.mcap"
    shutil.copy(run.mcap, copy)
    (same_run,) = curves.learning_curves([run.mcap, copy])
    assert same_run.runs == 1  # two files of one run id are one run (a restarted recorder), not two seeds
    second_seed = record_run(tmp_path_factory, RUN + "-s1", seed=1).mcap
    out = tmp_path / "curves.png"
    result = spf("plot", "curves", run.mcap, second_seed, "-o", out, "--label-by", "aux")
    assert result.exit_code == 0, result.output
    assert png_size(out) == (700, 450)
    fig = plots.plot_curves([run.mcap, second_seed], tmp_path / "again.png")
    (ax,) = fig.axes
    assert [line.get_label() for line in ax.lines] == ["SAC-SPF (2 runs)"]
    assert len(ax.collections) == 1, "two runs of a variant get a min-max band"
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["SAC-SPF (2 runs)"]
    assert ax.get_xlabel() == "environment steps" and ax.get_ylabel() == "evaluation return"
    assert ax.get_title() == "Pendulum-v1"
    steps = ax.lines[0].get_xdata()
    assert steps[-1] == RUN_STEPS


def test_seeds_are_averaged_on_a_common_step_grid():
    a = curves.RunCurve(Path("a"), "SAC-SPF", "T", np.array([0, 100, 200]), np.array([0.0, 10.0, 20.0]))
    b = curves.RunCurve(Path("b"), "SAC-SPF", "T", np.array([50, 150]), np.array([30.0, 40.0]))
    curve = curves.aggregate_seeds([a, b])
    assert curve.steps.tolist() == [0, 50, 100, 150, 200]
    assert curve.mean.tolist() == [0.0, 17.5, 22.5, 27.5, 20.0]  # a run counts only inside its own range
    assert curve.low.tolist() == [0.0, 5.0, 10.0, 15.0, 20.0]
    assert curve.high.tolist() == [0.0, 30.0, 35.0, 40.0, 20.0]
    assert curve.runs == 2


def test_plot_recovered_draws_true_and_five_recoveries_per_dimension(run, tmp_path):
    out = tmp_path / "recovered.png"
    result = spf("plot", "recovered", "--checkpoint", run.checkpoint, "--episode-steps", "60", "--dims", "0", "2",
                 "-o", out)
    assert result.exit_code == 0, result.output
    fig = plots.plot_recovered(run.checkpoint, tmp_path / "again.png", episode_steps=60, dims=[0, 2])
    assert png_size(out) == expected_pixels(fig) == (1000, 480)
    assert len(fig.axes) == 2 and all(len(ax.lines) == 6 for ax in fig.axes)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert labels == ["true $s_t$"] + [f"from $t-{k}$" for k in range(1, 6)]
    assert [ax.get_ylabel() for ax in fig.axes] == ["$s_t[0]$", "$s_t[2]$"]
    true, first = fig.axes[0].lines[0].get_ydata(), fig.axes[0].lines[1].get_ydata()
    assert len(true) == 61 and np.isnan(first[0]) and np.isfinite(first[1:]).all()


def test_plot_dtft_compares_true_and_predicted_magnitudes(run, tmp_path):
    out = tmp_path / "dtft.png"
    result = spf("plot", "dtft", "--checkpoint", run.checkpoint, "-o", out)
    assert result.exit_code == 0, result.output
    fig = plots.plot_dtft(run.checkpoint, tmp_path / "again.png")
    assert png_size(out) == expected_pixels(fig) == (1000, 640)
    assert len(fig.axes) == 3, "Pendulum has 3 state dimensions, all drawn by default"
    for ax in fig.axes:
        assert len(ax.lines) == 2
        assert [t.get_text() for t in ax.get_legend().get_texts()][1] == "predicted $F(s_t, a_t)$"
        assert len(ax.lines[0].get_xdata()) == 32 // 2 + 1  # K rows for the small preset's L = 32


def test_plot_recovered_refuses_an_agent_without_spf(ofe_checkpoint, tmp_path):
    path, _ = ofe_checkpoint
    result = CliRunner().invoke(app, ["plot", "recovered", "--checkpoint", str(path), "-o", str(tmp_path / "x.png")])
    assert result.exit_code == 1 and "needs an SPF agent" in result.output and "sac-ofe" in result.output


def test_replay_of_a_torn_recording_says_it_ends_early(run, tmp_path):
    broken = tmp_path / "broken.mcap"
    cut_inside_last_chunk(run.mcap, broken)
    done = subprocess.run([sys.executable, "-m", "services.cli", "replay", str(broken), "--speed", "max"],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "ends early" in done.stderr and "spf recover" in done.stderr, done.stderr
