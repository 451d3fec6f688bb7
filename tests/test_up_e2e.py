"""End to end: `spf up` with 2 actors as real subprocesses over a real Zenoh router; the MCAP read back."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from services.offline.evaluate import evaluate_recorded
from services.protocol import codec, keys, messages
from services.recording.reader import open_recording
from spf_core.checkpoint import load_checkpoint

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("up-e2e")]  # its tests share one run (pytest -n)
STEPS = 2400


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("up")
    cmd = [sys.executable, "-m", "services.cli", "up", "--env", "Pendulum-v1", "--algo", "sac", "--aux", "spf",
           "--preset", "small", "--steps", str(STEPS), "--actors", "2", "--run-id", "e2e", "--out", str(run_dir),
           "--set", "train.warmup_steps=800", "--set", "train.eval_interval=1200", "--set", "train.eval_episodes=2",
           # gamma 0.97: 200-step Pendulum episodes then hold rows whose future is 95% inside the episode
           "--set", "aux.gamma=0.97", "--set", "sac.utd=0.5"]  # plumbing, not learning: half the updates
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    base = run_dir / "e2e"
    logs = {p.name: p.read_text() for p in (base / "logs").glob("*.log")}
    log_tails = str({k: v[-1500:] for k, v in logs.items()})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:] + log_tails
    mcaps = list(base.glob("*.mcap"))
    assert len(mcaps) == 1
    return base, mcaps[0], proc.stdout


def read_messages(path: Path, encoding: str | None = "msgpack"):
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if encoding is None or channel.message_encoding == encoding:
                yield channel, message


def test_every_transition_sent_was_received_exactly_once(run):
    base, mcap_path, _ = run
    state = load_checkpoint(base / "checkpoints" / "latest.pt")
    extra = state["extra"]
    assert extra["env_steps"] == STEPS
    per_actor = {actor: (received, next_seq) for actor, (_, received, next_seq) in extra["actors"].items()}
    assert set(per_actor) == {"0", "1"}
    seqs: dict[str, list[int]] = {"0": [], "1": []}
    rows: dict[str, int] = {"0": 0, "1": 0}
    for channel, message in read_messages(mcap_path):
        run_id, stream, who = keys.parse_key(channel.topic)
        if stream == "transitions":
            batch = codec.decode(message.data, messages.TransitionBatch, "e2e")
            seqs[who].append(batch.header.seq)
            rows[who] += batch.n
    for actor in ("0", "1"):
        assert sorted(seqs[actor]) == list(range(len(seqs[actor]))), f"gap or duplicate in actor {actor}'s seqs"
        assert per_actor[actor] == (rows[actor], len(seqs[actor]))  # the learner got what was sent, no more
    assert sum(rows.values()) == STEPS


def test_actors_policy_version_advanced(run):
    _, mcap_path, _ = run
    versions: dict[str, list[int]] = {"0": [], "1": []}
    warmup_rows = 0
    for channel, message in read_messages(mcap_path):
        _, stream, who = keys.parse_key(channel.topic)
        if stream == "transitions":
            batch = codec.decode(message.data, messages.TransitionBatch, "e2e")
            versions[who].append(batch.policy_version)
            warmup_rows += batch.n if batch.policy_version == -1 else 0
    # No weights exist before the learner has pre-trained on the global warm-up (800 steps), so at
    # least that many rows come from the random policy; an actor that starts late (a slow machine)
    # may join after it and correctly act with the current weights from its first batch.
    assert warmup_rows >= 800
    for actor, vs in versions.items():
        assert vs == sorted(vs), f"actor {actor} went back to older weights: {vs}"
        assert max(vs) > 5, f"actor {actor} never acted with learned weights: {sorted(set(vs))}"


def test_mcap_holds_every_stream_and_decodes(run):
    _, mcap_path, _ = run
    counts: dict[str, int] = {}
    for channel, message in read_messages(mcap_path, encoding=None):
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        if channel.message_encoding == "msgpack":
            msg_type = codec.message_type_for_key(channel.topic)
            assert msg_type is not None, channel.topic
            codec.decode(message.data, msg_type, "e2e")
    for topic in ("spf/e2e/transitions/0", "spf/e2e/transitions/1", "spf/e2e/weights", "spf/e2e/credits/0",
                  "spf/e2e/credits/1", "spf/e2e/metrics/learner", "spf/e2e/eval", "spf/e2e/control",
                  "spf/e2e/episodes/0", "spf/e2e/metrics/learner/json", "spf/e2e/eval/json"):
        assert counts.get(topic, 0) > 0, (topic, sorted(counts))
    assert counts["spf/e2e/eval"] == 2  # at 1200 and at 2400 env steps
    assert counts["spf/e2e/eval/json"] == counts["spf/e2e/eval"]


def test_inspect_prints_channels_counts_and_config(run):
    _, mcap_path, _ = run
    out = subprocess.run([sys.executable, "-m", "services.cli", "inspect", str(mcap_path)], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "spf/e2e/transitions/0" in out.stdout and "Pendulum-v1" in out.stdout


def test_online_evaluations_are_reproduced_offline_from_the_recorded_weights(run):
    """2400 steps are too few for SAC to beat random on Pendulum reliably (test_learning checks learning);
    what must hold is that each evaluation ran the recorded weights of its version on the evaluation seeds."""
    _, mcap_path, _ = run
    evals = [codec.decode(m.data, messages.Eval, "e2e") for c, m in read_messages(mcap_path)
             if c.topic == "spf/e2e/eval"]
    assert [e.env_steps for e in evals] == [1200, 2400]
    assert all(np.isfinite(e.returns).all() for e in evals)
    assert [e.lengths for e in evals] == [[200, 200], [200, 200]]  # Pendulum episodes are truncated at 200
    recording = open_recording(mcap_path)
    for e in evals:
        assert e.policy_version >= 1
        offline = evaluate_recorded(recording, e.policy_version, episodes=2)
        np.testing.assert_allclose(offline.returns, e.returns, rtol=1e-6)


def test_the_last_evaluation_the_last_weights_and_the_checkpoint_are_one_version(run):
    """The reported final return is of the policy the run ships: no update after the evaluated weights."""
    base, mcap_path, stdout = run
    decoded = [(c.topic, m.data) for c, m in read_messages(mcap_path) if c.topic in ("spf/e2e/eval", "spf/e2e/weights")]
    last_eval = [codec.decode(d, messages.Eval, "e2e") for t, d in decoded if t == "spf/e2e/eval"][-1]
    last_weights = [codec.decode(d, messages.Weights, "e2e") for t, d in decoded if t == "spf/e2e/weights"][-1]
    saved = load_checkpoint(base / "checkpoints" / "latest.pt")["extra"]
    assert last_eval.policy_version == last_weights.version == saved["version"]
    assert f"weights v{saved['version']}; checkpoint" in (base / "logs" / "learner.log").read_text()
    assert f"at 2,400 env steps, weights v{saved['version']}" in stdout  # spf up's closing lines


def test_learner_reports_how_well_spf_predicts_the_real_future(run, tmp_path):
    _, mcap_path, _ = run
    fits = [codec.decode(m.data, messages.Metrics, "e2e").values for c, m in read_messages(mcap_path)
            if c.topic == "spf/e2e/metrics/learner"]
    fits = [v for v in fits if "future_cos_edge" in v]
    assert fits, "no learner metrics message carried the prediction-vs-future fit"
    last = fits[-1]
    for name in ("future_cos_edge", "future_cos_mid", "future_cos_row0", "future_cos"):
        assert -1.0 <= last[name] <= 1.0, (name, last)
    assert last["future_mag_ratio"] > 0.0
    png = tmp_path / "fit.png"
    out = subprocess.run([sys.executable, "-m", "services.cli", "plot", "curves", str(mcap_path), "--metric",
                          "future_cos_edge", "-o", str(png)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert png.stat().st_size > 10_000
