"""Researcher tools: a fail-fast launcher, `spf sweep` (resumable, report), TensorBoard/CSV export, `spf video`.

One small real sweep (InvertedPendulum, SAC-raw and SAC-OFE, one seed, one actor each, live TensorBoard) is
run once for the module through `spf sweep`, killed with all its processes (SIGKILL, as a machine stop does)
while its second run trains, and run again: the finished run is skipped, the killed one resumes from its
last checkpoint. The report, the exports and a
video of the recorded policy are then checked against what the recordings hold.
"""
from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.protocol import codec, keys, messages
from services.recording import reader
from services.experiments.sweep_plan import DONE_MARKER, parse_seeds, run_id_for
from services.experiments.sweep_progress import SweepBoard
from services.launcher import last_error_line
from spf_core.checkpoint import load_checkpoint

ENV = "InvertedPendulum-v5"
STEPS = 1600
SWEEP_ARGS = ["--env", ENV, "--algo", "sac", "--aux", "raw,ofe", "--seeds", "0", "--steps", str(STEPS),
              "--preset", "small", "--actors", "1", "--parallel", "1", "--checkpoint-every", "100",
              "--progress-every", "2",
              "--set", "train.warmup_steps=400", "--set", "train.pretrain_updates=50", "--set", "sac.utd=0.5",
              "--set", "train.eval_interval=400", "--set", "train.eval_episodes=2"]
RAW, OFE = run_id_for(ENV, "sac", "raw", 0), run_id_for(ENV, "sac", "ofe", 0)
pytestmark = pytest.mark.xdist_group("sweep")  # most of its tests share the one sweep (pytest -n: one worker)


def sweep_args(out: Path) -> list[str]:
    """The test sweep's flags: in ``out``, with live TensorBoard files in <out>/tensorboard/<run>/."""
    return [*SWEEP_ARGS, "--out", str(out), "--tensorboard", str(out / "tensorboard")]


def spf_process(*args: str, timeout: float = 120, **kwargs) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPF_")}
    return subprocess.run([sys.executable, "-m", "services.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env, **kwargs)


# ---- a launcher that fails fast and says why ------------------------------------------------------------------
def test_unknown_env_id_names_the_closest_registered_ids_and_starts_nothing(tmp_path):
    proc = spf_process("up", "--env", "Hoper-v5", "--out", tmp_path / "runs", "--run-id", "typo")
    assert proc.returncode == 2
    assert "unknown env id 'Hoper-v5'; closest registered ids: Hopper-v5" in proc.stderr
    assert "nothing was started" in proc.stderr
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("command", [["up"], ["local", "--steps", "10"], ["learner"], ["actor"]])
def test_a_discrete_action_space_is_refused_before_anything_starts(command, tmp_path):
    proc = spf_process(*command, "--env", "CartPole-v1", cwd=tmp_path)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "CartPole-v1 has a Discrete action space; spf needs continuous (Box) actions" in proc.stderr
    assert list(tmp_path.iterdir()) == []  # no run folder, no log, no recording


def test_last_error_line_is_the_exception_of_the_traceback(tmp_path):
    log = tmp_path / "learner.log"
    log.write_text("2026-01-01 00:00:00 spf.learner INFO learner: run r\nTraceback (most recent call last):\n"
                   '  File "x.py", line 1, in <module>\nValueError: refusing checkpoint latest.pt: not a plain tensor\n'
                   "2026-01-01 00:00:01 spf.learner INFO shutting down\n")
    assert last_error_line(log) == "ValueError: refusing checkpoint latest.pt: not a plain tensor"
    log.write_text("a\n2026 spf.actor ERROR actor 0: no learner granted credit\nb\n")
    assert last_error_line(log) == "2026 spf.actor ERROR actor 0: no learner granted credit"


@pytest.mark.slow
def test_up_prints_a_failed_services_reason_beside_its_exit_code(tmp_path):
    """The learner dies after router, recorder and actor started (a corrupt checkpoint to resume from)."""
    checkpoint = tmp_path / "broken" / "checkpoints" / "latest.pt"
    checkpoint.parent.mkdir(parents=True)
    checkpoint.write_bytes(b"not a checkpoint")
    proc = spf_process("up", "--env", "Pendulum-v1", "--algo", "sac", "--aux", "raw", "--steps", "600", "--actors", "1",
                       "--run-id", "broken", "--out", tmp_path, "--resume", timeout=180)
    assert proc.returncode == 1
    out = " ".join(proc.stdout.split())  # rich wraps long lines
    assert "learner exited 1: ValueError: refusing checkpoint" in out, proc.stdout
    assert "services failed: {'learner': 1};" in out  # the others were stopped cleanly, not failed


def test_seeds_are_numbers_and_ranges():
    assert parse_seeds("0-2") == [0, 1, 2]
    assert parse_seeds("0,3,5-6") == [0, 3, 5, 6]
    with pytest.raises(ValueError, match="--seeds"):
        parse_seeds("2-0")


def test_sweep_eta_is_the_slowest_running_run_plus_the_pending_steps_in_parallel():
    board = SweepBoard({"a": 1000, "b": 1000, "c": 1000})
    for run, start in (("a", 0), ("b", 500)):  # both at 10 steps/s
        progress = board.runs[run]
        progress.status, progress.env_steps = "running", start + 100
        progress.samples.extend([(0.0, start), (10.0, start + 100)])
    assert board.runs["a"].eta_s() == pytest.approx(90.0)
    assert board.eta_s(parallel=2) == pytest.approx(90.0 + 1000 / (10.0 * 2))
    board.runs["b"].samples.clear()
    assert board.eta_s(parallel=2) is None  # a run without a rate yet: no estimate


def test_the_sweep_table_reads_a_run_s_rate_while_metrics_arrive_on_another_thread():
    """Zenoh's callback thread records samples while the live table computes rates: once this raised
    "deque mutated during iteration" in the table and ended a sweep after an hour of runs."""
    board = SweepBoard({"a": 10**9})
    progress, stop, errors = board.runs["a"], threading.Event(), []

    def metrics() -> None:
        steps = 0
        while not stop.is_set():
            steps += 1
            progress.record(steps)

    feeder = threading.Thread(target=metrics)
    feeder.start()
    try:
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            try:
                progress.sps()
            except RuntimeError as exc:
                errors.append(exc)
                break
    finally:
        stop.set()
        feeder.join()
    assert not errors, errors
    assert progress.env_steps > 0 and len(progress.samples) == progress.samples.maxlen


# ---- spf sweep: resumable, through the real system ----------------------------------------------------------------
def evals_in(mcap: Path) -> list[tuple[int, list[float]]]:
    """Evaluations readable so far from a recording (a file still being written is read up to its last chunk)."""
    try:
        recording = reader.open_recording(mcap)
    except ValueError:
        return []
    recorded = reader.iter_messages(mcap, reader.topics_of_stream(recording, "eval"))
    return [(msg.env_steps, list(msg.returns)) for _, msg in reader.decoded(recording, recorded, messages.Eval)]


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (children first found through /proc's parent links), deepest last."""
    parents: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found, todo = [], [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def kill_like_a_machine_stop(proc: subprocess.Popen) -> None:
    """SIGKILL to the sweep and every process under it at once: nobody gets to checkpoint or close a file."""
    for pid in [proc.pid, *descendants(proc.pid)]:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "sweep"
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPF_")}
    first_log = out.parent / "first.log"
    with open(first_log, "w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "services.cli", "sweep", *sweep_args(out)],
                                stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    ckpt = out / OFE / "checkpoints" / "latest.pt"
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:  # kill mid-run once the second run checkpointed
            ofe_evaluated = any(evals_in(p) for p in (out / OFE).glob("*.mcap"))
            if (out / RAW / DONE_MARKER).exists() and ckpt.exists() and ofe_evaluated:
                break
            time.sleep(0.5)
        assert proc.poll() is None, "the sweep ended before it could be killed: " + first_log.read_text()[-3000:]
        kill_like_a_machine_stop(proc)
        first_code = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    killed_at = load_checkpoint(ckpt)["extra"]["env_steps"]
    raw_files = sorted((out / RAW).glob("*.mcap"))
    second = spf_process("sweep", *sweep_args(out), timeout=400)
    return {"out": out, "first_code": first_code, "first_log": first_log.read_text(), "killed_at": killed_at,
            "raw_files_before": raw_files, "second": second}


def final_learner_metrics(mcap: Path) -> dict:
    recording = reader.open_recording(mcap)
    topics = [t for t in reader.topics_of_stream(recording, "metrics") if t.endswith("/learner")]
    values = [msg.values for _, msg in reader.decoded(recording, reader.iter_messages(mcap, topics), messages.Metrics)]
    return values[-1]


@pytest.mark.slow
def test_a_sweep_killed_with_all_its_processes_resumes_its_run_and_skips_the_finished_one(sweep):
    """SIGKILL to every process of the sweep mid-run (a machine stop): the next sweep resumes the run
    from its last checkpoint (checkpoint_every 100 updates) to exactly its budget, with no seq gap or
    duplicate in the resumed attempt, and leaves the finished run alone."""
    out, second = sweep["out"], sweep["second"]
    assert sweep["first_code"] == -signal.SIGKILL, sweep["first_log"][-3000:]
    assert 0 < sweep["killed_at"] < STEPS  # the killed learner had checkpointed mid-run
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-2000:]
    assert f"resume {OFE}" in second.stdout and f"start {RAW}" not in second.stdout
    assert sorted((out / RAW).glob("*.mcap")) == sweep["raw_files_before"]  # the finished run was not touched
    attempts = sorted((out / OFE).glob("*.mcap"))
    assert len(attempts) == 2  # one recording per attempt (the first one cut off by the kill)
    assert "learner: resumed" in (out / OFE / "logs" / "learner.log").read_text()
    resumed = final_learner_metrics(attempts[-1])
    assert resumed["env_steps"] == STEPS and resumed["gaps"] == 0 and resumed["duplicates"] == 0, resumed
    for run in (RAW, OFE):
        assert load_checkpoint(out / run / "checkpoints" / "latest.pt")["extra"]["env_steps"] == STEPS
        assert (out / run / DONE_MARKER).exists()
    assert not (out / RAW / "checkpoints" / RAW).exists()  # runs/<run>/checkpoints/latest.pt, no run-id subfolder


@pytest.mark.slow
def test_a_sweep_without_a_terminal_prints_progress_lines_and_resumed_logs_keep_the_first_attempt(sweep):
    lines = [line for line in sweep["first_log"].splitlines() if " updates/s eval " in line]
    assert any(line.startswith(OFE) and "/1,600 (" in line and "ETA" in line for line in lines), \
        sweep["first_log"][-3000:]
    learner_log = (sweep["out"] / OFE / "logs" / "learner.log").read_text()
    assert learner_log.count("==== spf: start learner") == 2, learner_log[:2000]  # the killed attempt's log is kept
    assert "learner: resumed" in learner_log.split("==== spf: start learner")[2]


@pytest.mark.slow
def test_reproducing_the_second_file_of_a_resumed_run_says_why_it_cannot(sweep):
    second_file = sorted((sweep["out"] / OFE).glob("*.mcap"))[-1]
    out = spf_process("reproduce", second_file)
    assert out.returncode == 6, out.stdout + out.stderr[-2000:]
    assert "resumed from a checkpoint" in out.stderr and "Traceback" not in out.stderr, out.stderr[-2000:]


def test_spf_up_progress_line_has_steps_rate_and_eta():
    from services.launcher import Dashboard

    board = Dashboard()
    board.learner.update(env_steps=1000, updates_per_s=12.5)
    board.samples = [(0.0, 0), (10.0, 1000)]
    board.eval_return, board.eval_steps = 312.4, 1000
    assert board.progress_line(5000) == ("env steps 1,000/5,000 (20.0%)  100.0 steps/s  12.5 updates/s  "
                                         "eval 312.4 @ 1,000  ETA 40s")


@pytest.mark.slow
def test_sweep_status_tells_done_runs_and_the_code_they_ran(sweep):
    status = spf_process("sweep", "status", sweep["out"])
    assert status.returncode == 0, status.stderr
    assert "2/2 done" in status.stdout and status.stdout.count("done") >= 3, status.stdout
    assert f"{STEPS:,}/{STEPS:,}" in status.stdout


@pytest.mark.slow
def test_a_sweep_resumed_with_other_code_is_refused_naming_both(sweep, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(sweep["out"], out)
    spec = json.loads((out / "sweep.json").read_text())
    spec["code"].update(commit="0" * 40, dirty=False, diff_sha256=None)
    (out / "sweep.json").write_text(json.dumps(spec))
    (out / OFE / DONE_MARKER).unlink()  # a run left to resume
    refused = spf_process("sweep", *sweep_args(out))
    assert refused.returncode == 2 and "started with code 000000000000, this is" in refused.stderr, refused.stderr
    assert "--allow-code-change" in refused.stderr
    report = spf_process("sweep", "report", out, "-o", out / "report")  # the unfinished run is no variant result
    assert report.returncode == 0, report.stderr
    with open(out / "report" / "results.csv") as f:
        assert {row["variant"] for row in csv.DictReader(f)} == {"SAC-RAW"}
    assert f"| {OFE} |" in report.stdout and "(in progress: not in the variant table)" in report.stdout


@pytest.mark.slow
def test_the_sweep_report_is_made_from_the_recordings(sweep):
    out = sweep["out"]
    report = spf_process("sweep", "report", out, "-o", out / "report")
    assert report.returncode == 0, report.stderr
    dest = out / "report"
    with open(dest / "results.csv") as f:
        variants = {row["variant"]: row for row in csv.DictReader(f)}
    assert set(variants) == {"SAC-RAW", "SAC-OFE"}
    with open(dest / "runs.csv") as f:
        runs = {row["run"]: row for row in csv.DictReader(f)}
    assert runs[OFE]["files"] == "2" and runs[RAW]["files"] == "1"
    for run, label in ((RAW, "SAC-RAW"), (OFE, "SAC-OFE")):
        evals = sorted(e for p in (out / run).glob("*.mcap") for e in evals_in(p))
        assert evals[-1][0] == STEPS
        by_step = {}  # a step evaluated before a kill and again after the resume: the later file's counts
        for path in sorted((out / run).glob("*.mcap")):  # <run>-<start time>.mcap: in start order
            by_step.update((step, np.mean(returns)) for step, returns in evals_in(path))
        final = np.mean([by_step[step] for step in sorted(by_step)[-3:]])  # the last 3 evaluations
        assert float(runs[run]["final_return"]) == pytest.approx(final, abs=1e-3)
        assert float(variants[label]["final_return_mean"]) == pytest.approx(final, abs=1e-3)
        ci_low, ci_high = float(variants[label]["mean_ci_low"]), float(variants[label]["mean_ci_high"])
        assert ci_low == ci_high == pytest.approx(final, abs=1e-3)
        assert float(runs[run]["wall_s"]) > 0
        with open(dest / "curves" / f"{run}.csv") as f:
            curve = [(int(row["env_steps"]), float(row["mean_return"])) for row in csv.DictReader(f)]
        assert [s for s, _ in curve] == sorted({s for s, _ in evals})
    markdown = (dest / "results.md").read_text()
    assert "| InvertedPendulum-v5 | SAC-OFE | 1 |" in markdown and "![learning curves](curves.png)" in markdown
    assert "IQM [95% CI]" in markdown and "| InvertedPendulum-v5 | SAC-OFE | SAC-RAW |" not in markdown, markdown
    assert "No probability of improvement for SAC-OFE, SAC-RAW: one run each" in markdown  # not 1.00 [1.00, 1.00]
    assert (dest / "curves.png").stat().st_size > 10_000 and not (dest / "improvement.png").exists()
    assert (out / "results.md").exists()  # the sweep itself wrote one at the end


# ---- TensorBoard and CSV --------------------------------------------------------------------------------------------
def recorded_scalars(mcaps: list[Path]) -> dict[str, list[tuple[int | None, float]]]:
    """What the recordings say, decoded here with the wire module: learner metrics (stepped by their own
    env_steps), evaluation means and episode returns (unstepped: actors know only their own steps)."""
    out: dict[str, list] = {}
    for mcap in mcaps:
        recording = reader.open_recording(mcap)
        for message in reader.iter_messages(mcap, recording.msgpack_topics):
            _, stream, who = keys.parse_key(message.topic)
            if stream == "metrics" and who == "learner":
                values = codec.decode(message.data, messages.Metrics, recording.run).values
                for name in ("critic_loss", "rl_updates", "env_steps"):
                    if name in values:
                        out.setdefault(f"learner/{name}", []).append((int(values["env_steps"]), values[name]))
            elif stream == "eval":
                msg = codec.decode(message.data, messages.Eval, recording.run)
                out.setdefault("eval/mean_return", []).append((msg.env_steps, float(np.mean(msg.returns))))
            elif stream == "episodes":
                msg = codec.decode(message.data, messages.Episode, recording.run)
                out.setdefault(f"episodes/{who}/return", []).append((None, msg.ret))
    return out


def tensorboard_scalars(logdir: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of the event files in ``logdir``, read with TensorBoard's own reader."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def assert_same_scalars(tb: dict, recorded: dict, *, unstepped_order_free: bool = False) -> None:
    for tag, expected in recorded.items():
        got = tb[tag]
        assert len(got) == len(expected), tag
        if expected[0][0] is None:  # episodes: compare the values (TensorBoard stores float32)
            values, want = [v for _, v in got], [v for _, v in expected]
            if unstepped_order_free:
                values, want = sorted(values), sorted(want)
            np.testing.assert_allclose(values, want, rtol=1e-6, atol=1e-4, err_msg=tag)
        else:
            assert [s for s, _ in got] == [s for s, _ in expected], tag
            np.testing.assert_allclose([v for _, v in got], [v for _, v in expected], rtol=1e-6, atol=1e-4, err_msg=tag)


@pytest.mark.slow
def test_export_tensorboard_holds_every_recorded_scalar_at_its_global_step(sweep, tmp_path):
    mcaps = sorted((sweep["out"] / OFE).glob("*.mcap"))  # two files of one run: merged
    proc = spf_process("export", "tensorboard", *mcaps, "--out", tmp_path)
    assert proc.returncode == 0, proc.stderr
    tb = tensorboard_scalars(tmp_path / OFE)
    assert {"learner/critic_loss", "actor-0/steps_per_s", "episodes/0/return", "eval/mean_return"} <= set(tb)
    assert_same_scalars(tb, recorded_scalars(mcaps))
    steps = [s for s, _ in tb["actor-0/steps_per_s"]]
    assert steps == sorted(steps) and steps[-1] <= STEPS  # actors are stepped by the learner's global count


@pytest.mark.slow
def test_up_tensorboard_writes_the_same_scalars_live_from_the_bus(sweep):
    out = sweep["out"]
    tb = tensorboard_scalars(out / "tensorboard" / RAW)
    assert_same_scalars(tb, recorded_scalars(sorted((out / RAW).glob("*.mcap"))), unstepped_order_free=True)


@pytest.mark.slow
def test_export_csv_has_one_table_per_service(sweep, tmp_path):
    mcaps = sorted((sweep["out"] / RAW).glob("*.mcap"))
    proc = spf_process("export", "csv", *mcaps, "-o", tmp_path)
    assert proc.returncode == 0, proc.stderr
    folder = tmp_path / RAW
    assert {p.name for p in folder.iterdir()} == {"learner.csv", "actor-0.csv", "episodes-0.csv", "eval.csv"}
    recorded = recorded_scalars(mcaps)
    for name, column, tag in (("eval.csv", "mean_return", "eval/mean_return"),
                              ("learner.csv", "critic_loss", "learner/critic_loss")):
        with open(folder / name) as f:
            rows = [(int(r["global_env_steps"]), float(r[column])) for r in csv.DictReader(f) if r[column]]
        assert [s for s, _ in rows] == [s for s, _ in recorded[tag]], tag
        np.testing.assert_allclose([v for _, v in rows], [v for _, v in recorded[tag]], rtol=1e-12, err_msg=tag)
    with open(folder / "episodes-0.csv") as f:  # one actor: the global step an episode ended at is the actor's own
        episodes = [(int(r["global_env_steps"]), int(float(r["actor_env_steps"]))) for r in csv.DictReader(f)]
    assert len(episodes) > 3 and all(g == local for g, local in episodes), episodes


# ---- videos ------------------------------------------------------------------------------------------------------
def render_or_skip(*args) -> subprocess.CompletedProcess:
    """Run `spf video`; without offscreen GL or imageio-ffmpeg, skip locally but fail under CI."""
    proc = spf_process("video", *args, timeout=300)
    missing = proc.returncode != 0 and ("offscreen rendering failed" in proc.stderr or "imageio-ffmpeg" in proc.stderr)
    if missing and not os.environ.get("CI"):
        pytest.skip(f"no offscreen rendering here ({proc.stderr.strip()}); run bash scripts/setup.sh --video")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def video_frames(path: Path) -> list[np.ndarray]:
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    width, height = meta["size"]
    return [np.frombuffer(frame, np.uint8).reshape(height, width, 3) for frame in reader]


def test_video_of_a_checkpoint_has_one_frame_per_step_and_is_not_blank(tmp_path):
    from spf_core.agent import make_agent
    from spf_core.checkpoint import save_checkpoint
    from spf_core.config import make_config
    from spf_core.envs import env_dims

    cfg = make_config("HalfCheetah-v5", "sac", "raw", "small", (), {})
    save_checkpoint(tmp_path / "cheetah.pt", make_agent(cfg, *env_dims("HalfCheetah-v5"), device="cpu"))
    proc = render_or_skip("--checkpoint", tmp_path / "cheetah.pt", "--episodes", "2", "--max-steps", "4",
                          "--width", "160", "--height", "128", "-o", tmp_path / "cheetah.mp4",
                          "--still", tmp_path / "still.png")
    assert "10 frames" in proc.stdout  # HalfCheetah never terminates: 2 x (reset + 4 steps)
    frames = video_frames(tmp_path / "cheetah.mp4")
    assert len(frames) == 10 and frames[0].shape == (128, 160, 3)
    for frame in frames:
        assert frame.std() > 10  # a rendered scene, not a blank frame
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 0.5  # the cheetah moved, the caption changed
    caption = frames[0][:12].astype(int)
    assert (caption < 40).mean() > 0.5 and (caption > 200).any()  # white text on the dark band
    assert (tmp_path / "still.png").stat().st_size > 1000


@pytest.mark.slow
def test_video_of_a_recorded_policy_version(sweep, tmp_path):
    (mcap,) = (sweep["out"] / RAW).glob("*.mcap")
    proc = render_or_skip(mcap, "--version", "latest", "--episodes", "1", "--max-steps", "3", "--width", "96",
                          "--height", "96", "-o", tmp_path / "raw.mp4")
    frames = video_frames(tmp_path / "raw.mp4")
    assert 2 <= len(frames) <= 4 and f"{len(frames)} frames" in proc.stdout


def test_a_variant_with_its_own_ablation_is_its_own_run():
    from services.experiments.sweep_plan import SweepSpec, plan, recipe

    spec = SweepSpec(env="Hopper-v5", algos=["sac"], auxes=["spf", "spf+mse"], seeds=[0])
    runs = plan(spec)
    assert [r.run_id for r in runs] == ["Hopper-v5-sac-spf-s0", "Hopper-v5-sac-spf-mse-s0"]
    assert "ablations" not in recipe(spec, runs[0])["agent"]
    assert recipe(spec, runs[1])["agent"]["ablations"] == ["mse"]


def test_a_run_starts_from_the_recipe_file_the_sweep_validated(tmp_path):
    """One translation: the recipe `validate` checks is written as the config file `spf up --config` reads,
    the checkpoint interval included (no environment variable beside it)."""
    from services.experiments.sweep import up_command
    from services.experiments.sweep_plan import SweepSpec, plan, recipe, write_recipe
    from services.settings import load_settings

    spec = SweepSpec(env="Hopper-v5", algos=["sac"], auxes=["ofe"], seeds=[3], steps=5000, preset="cpu",
                     sets=["sac.utd=0.5"], checkpoint_every=250)
    (run,) = plan(spec)
    path = write_recipe(tmp_path, spec, run)
    command = up_command(spec, path, tmp_path, "tcp/127.0.0.1:1", resume=False)
    assert command[:3] == ["up", "--config", str(path)] and "--set" not in command and "--env" not in command
    ran, validated = load_settings(str(path)), load_settings(None, recipe(spec, run))
    assert ran == validated
    assert ran.learner.checkpoint_every == 250 and ran.run_id == run.run_id
    resolved = ran.agent.resolve()
    resolved_fields = (resolved.aux.kind, resolved.train.seed, resolved.train.total_steps, resolved.sac.utd)
    assert resolved_fields == ("ofe", 3, 5000, 0.5)


@pytest.mark.slow
def test_a_report_gathers_a_sweep_and_an_earlier_report_whose_recordings_are_gone(sweep, tmp_path):
    """A run whose recordings were lost counts through the earlier report's runs.csv and curve; a run that has
    recordings is taken from them, even when an earlier report has it too. (In-process: `spf sweep report`
    is the same call, and the recordings test above runs the command.)"""
    from services.experiments.sweep_report import write_report

    out = tmp_path / "sweep"
    shutil.copytree(sweep["out"], out, ignore=shutil.ignore_patterns("tensorboard"))
    write_report(out, tmp_path / "first")
    with open(tmp_path / "first" / "runs.csv") as f:
        before = {row["run"]: row for row in csv.DictReader(f)}
    shutil.rmtree(out / RAW)  # the machine that held SAC-raw's recordings is gone
    with open(tmp_path / "first" / "curves" / f"{OFE}.csv", "a") as f:
        f.write("99999,0,-1.0,-1.0,-1.0,1\n")  # the report's copy of OFE is not what its recordings say
    gathered = write_report([tmp_path / "first", out], tmp_path / "both")
    with open(tmp_path / "both" / "runs.csv") as f:
        runs = {row["run"]: row for row in csv.DictReader(f)}
    assert set(runs) == {RAW, OFE}
    assert runs[RAW]["final_return"] == before[RAW]["final_return"] and runs[RAW]["files"] == ""
    assert runs[RAW]["wall_s"] == before[RAW]["wall_s"] and runs[RAW]["finished"] == "yes"
    assert runs[OFE]["final_return"] == before[OFE]["final_return"] and runs[OFE]["files"] == "2"
    assert {s.variant for s in gathered.summaries} == {"SAC-RAW", "SAC-OFE"}
    assert "an earlier report in `first` (1 runs whose recordings are gone)" in gathered.markdown.read_text()
    in_either_order = write_report([out, tmp_path / "first"], tmp_path / "again")  # recordings first, report after
    assert {r.run: r.final_return for r in in_either_order.results} == {r.run: r.final_return for r in gathered.results}
    with pytest.raises(ValueError, match=f"run {OFE} is in both"):
        write_report([tmp_path / "first", tmp_path / "both"], tmp_path / "x")


def test_a_report_made_from_an_earlier_report_alone_scores_each_run_from_its_curve(tmp_path):
    """runs.csv and curves/<run>.csv are a report's whole record of a run: a later report reads them back, scores
    every run again from its curve (the mean of its last 3 evaluations) and leaves an unfinished run out."""
    from services.experiments.sweep_report import write_report

    finals = {("raw", 0): [1.0, 2.0, 3.0, 9.0], ("raw", 1): [0.0, 4.0, 5.0, 6.0], ("ofe", 0): [1.0, 1.0, 1.0, 1.0]}
    rows = ["run,env,variant,seed,final_env_steps,final_return,wall_s,files,code,finished"]
    (tmp_path / "curves").mkdir()
    for (aux, seed), returns in [*finals.items(), (("ofe", 1), [7.0])]:
        run = run_id_for("Hopper-v5", "sac", aux, seed)
        done = "no" if (aux, seed) == ("ofe", 1) else "yes"
        rows.append(f"{run},Hopper-v5,SAC-{aux.upper()},{seed},,,{'60.0' if seed == 0 else ''},,e0a9c0bd070e,{done}")
        (tmp_path / "curves" / f"{run}.csv").write_text(
            "env_steps,policy_version,mean_return,min_return,max_return,episodes\n"
            + "".join(f"{10_000 * (i + 1)},{i},{r},{r},{r},10\n" for i, r in enumerate(returns)))
    (tmp_path / "runs.csv").write_text("\n".join(rows) + "\n")
    report = write_report(tmp_path, tmp_path / "out")
    by_variant = {s.variant: s for s in report.summaries}
    assert by_variant["SAC-RAW"].finals == [pytest.approx(14 / 3), 5.0] and by_variant["SAC-RAW"].runs == 2
    assert by_variant["SAC-OFE"].finals == [1.0]  # seed 1 is unfinished: not a variant result
    with open(tmp_path / "out" / "runs.csv") as f:
        written = {row["run"]: row for row in csv.DictReader(f)}
    raw1 = written[run_id_for("Hopper-v5", "sac", "raw", 1)]
    assert (raw1["final_return"], raw1["wall_s"], raw1["code"]) == ("5.000", "", "e0a9c0bd070e")
    assert written[run_id_for("Hopper-v5", "sac", "ofe", 1)]["finished"] == "no"
    assert (tmp_path / "out" / "curves.png").stat().st_size > 10_000


def test_a_report_folder_without_a_column_it_needs_is_refused_naming_the_file(tmp_path):
    from services.experiments.sweep_report import write_report

    (tmp_path / "runs.csv").write_text("run,env,variant,seed\nHopper-v5-sac-raw-s0,Hopper-v5,SAC-RAW,0\n")
    with pytest.raises(ValueError, match=r"runs\.csv lacks the column\(s\) final_env_steps, final_return"):
        write_report(tmp_path, tmp_path / "out")
    (tmp_path / "runs.csv").write_text("run,env,variant,seed,final_env_steps,final_return,wall_s,files,code,finished\n"
                                       "Hopper-v5-sac-raw-s0,Hopper-v5,SAC-RAW,zero,200000,1.0,,,,yes\n")
    with pytest.raises(ValueError, match="line 2 \\(run 'Hopper-v5-sac-raw-s0'\\): cannot read .*sac-raw-s0.csv"):
        write_report(tmp_path, tmp_path / "out")


def test_a_step_evaluated_before_a_kill_and_after_the_resume_counts_once_the_later_one():
    from services.experiments.sweep_report import EvalPoint, merge_evals

    def point(step, ret):
        return EvalPoint(step, 0, ret, ret, ret, 10)

    first, second = [point(10, 1.0), point(20, 2.0)], [point(20, 5.0), point(30, 3.0)]
    assert [(p.env_steps, p.mean_return) for p in merge_evals([first, second])] == [(10, 1.0), (20, 5.0), (30, 3.0)]


def test_an_evaluation_an_interrupt_made_off_the_grid_is_neither_scored_nor_drawn(tmp_path):
    """Code before e0a9c0b's successor evaluated at every stop: such an evaluation (180,240 below) must not push
    a scheduled one out of the last 3, or where a run was interrupted would change its score. Its curve CSV keeps
    it; a later report, reading the eval_interval column back, scores the run the same."""
    from services.experiments.sweep_report import EvalPoint, RunResult, variant_curves, write_report, write_runs_csv
    from services.experiments.sweep_report import write_curve

    steps_returns = [(170_000, 1.0), (180_000, 2.0), (180_240, 100.0), (190_000, 3.0), (200_000, 4.0)]
    run = RunResult(run_id_for("Hopper-v5", "sac", "spf", 0), "Hopper-v5", "SAC-SPF", 0, [],
                    [EvalPoint(s, i, r, r, r, 10) for i, (s, r) in enumerate(steps_returns)], 60.0, ["e0a9c0bd070e"],
                    eval_interval=10_000)
    assert run.final_return == pytest.approx(3.0)
    assert 180_240 not in variant_curves([run])[0].steps.tolist()
    write_runs_csv(tmp_path / "runs.csv", [run])
    write_curve(tmp_path / "curves" / f"{run.run}.csv", run)
    assert "180240," in (tmp_path / "curves" / f"{run.run}.csv").read_text()
    again = write_report(tmp_path, tmp_path / "out")
    assert again.summaries[0].finals == [pytest.approx(3.0)]
    assert "the IQM trims no seed, so it equals the mean" in again.markdown.read_text()  # one seed: say so
    off_budget = RunResult(run.run, "Hopper-v5", "SAC-SPF", 0, [], run.evals[:3], None, eval_interval=10_000)
    assert off_budget.final_return == pytest.approx(103 / 3)  # the last evaluation (the final one at the budget) counts


def test_a_runs_mean_over_the_run_is_the_area_under_its_scheduled_curve_over_its_span(tmp_path):
    """How fast a run learned: trapezoids over env steps (a lost evaluation, 30k below, is interpolated, not a
    zero), off-grid evaluations left out; the report's tables and results.csv carry it per run and per variant."""
    from services.experiments.sweep_report import EvalPoint, RunResult, write_curve, write_report, write_runs_csv

    steps_returns = [(10_000, 0.0), (20_000, 100.0), (25_123, 9999.0), (40_000, 400.0)]
    run = RunResult(run_id_for("Hopper-v5", "sac", "raw", 0), "Hopper-v5", "SAC-RAW", 0, [],
                    [EvalPoint(s, i, r, r, r, 10) for i, (s, r) in enumerate(steps_returns)], 60.0,
                    eval_interval=10_000)
    assert run.mean_over_run == pytest.approx((50.0 * 10_000 + 250.0 * 20_000) / 30_000)
    one = RunResult(run.run, "Hopper-v5", "SAC-RAW", 0, [], run.evals[1:2], None, eval_interval=10_000)
    assert one.mean_over_run == 100.0  # one evaluation spans no steps: its return
    write_runs_csv(tmp_path / "runs.csv", [run])
    write_curve(tmp_path / "curves" / f"{run.run}.csv", run)
    report = write_report(tmp_path, tmp_path / "out")
    assert report.summaries[0].over_run == [pytest.approx(5500 / 30)]
    with open(tmp_path / "out" / "results.csv") as f:
        assert next(csv.DictReader(f))["mean_over_run"] == "183.333"
    assert "| 166.7 | 183.3 |" in report.markdown.read_text()  # the run's final return, then its mean over the run


def write_report_folder(folder: Path, curves: dict[tuple[str, int], list[tuple[int, float]]]) -> Path:
    """An earlier report's folder (runs.csv with a 10k grid, curves/<run>.csv) holding these (aux, seed) curves."""
    rows = ["run,env,variant,seed,final_env_steps,final_return,wall_s,files,code,finished,eval_interval"]
    (folder / "curves").mkdir(parents=True)
    for (aux, seed), points in curves.items():
        run = run_id_for("Hopper-v5", "sac", aux, seed)
        rows.append(f"{run},Hopper-v5,SAC-{aux.upper()},{seed},,,,,e0a9c0bd070e,yes,10000")
        (folder / "curves" / f"{run}.csv").write_text(
            "env_steps,policy_version,mean_return,min_return,max_return,episodes\n"
            + "".join(f"{s},{i},{r},{r},{r},10\n" for i, (s, r) in enumerate(points)))
    (folder / "runs.csv").write_text("\n".join(rows) + "\n")
    return folder


def test_the_report_flags_each_run_whose_curve_lacks_scheduled_evaluations(tmp_path):
    """A lost recording leaves a gap in the 10k grid (40k and 70k below): runs.csv's missing_evals and a sentence
    of results.md name it, from the curve alone; an off-grid evaluation inside the gap (45,123) does not fill it."""
    from services.experiments.sweep_report import write_report

    gappy = [(s, 1.0) for s in range(10_000, 100_001, 10_000) if s not in (40_000, 70_000)] + [(45_123, 5.0)]
    whole = [(s, 2.0) for s in range(10_000, 100_001, 10_000)]
    folder = write_report_folder(tmp_path / "in", {("raw", 0): sorted(gappy), ("raw", 1): whole})
    report = write_report(folder, tmp_path / "out")
    with open(report.runs_csv) as f:
        missing = {row["run"]: row["missing_evals"] for row in csv.DictReader(f)}
    raw0, raw1 = run_id_for("Hopper-v5", "sac", "raw", 0), run_id_for("Hopper-v5", "sac", "raw", 1)
    assert missing == {raw0: "40000 70000", raw1: ""}
    markdown = report.markdown.read_text()
    assert "Scheduled evaluations missing from a run's curve" in markdown
    assert f"{raw0} at 40,000 and 70,000." in markdown and f"{raw1} at" not in markdown
    assert "| 70,000-100,000 | 1.5 [1.0, 2.0] | 0: 1.0 (3 of 4 evaluations), 1: 2.0 |" in markdown  # 70k is lost


def test_the_report_names_every_final_return_the_off_grid_rule_changed(tmp_path):
    """Two runs whose last 3 would take in an off-grid evaluation, and one whose off-grid evaluation is too early
    to change its score: the sentence counts two and gives each change, counted -> scheduled."""
    from services.experiments.sweep_report import write_report

    grid = [(s, 10.0 * s / 10_000) for s in range(10_000, 100_001, 10_000)]  # 10, 20, ..., 100
    folder = write_report_folder(tmp_path / "in", {("spf", 0): sorted(grid + [(95_500, 0.0)]),
                                                   ("spf", 1): sorted(grid + [(81_000, 1000.0)]),
                                                   ("spf", 2): sorted(grid + [(15_000, -50.0)])})
    markdown = write_report(folder, tmp_path / "out").markdown.read_text()
    spf0, spf1 = run_id_for("Hopper-v5", "sac", "spf", 0), run_id_for("Hopper-v5", "sac", "spf", 1)
    # scheduled, each scores (80 + 90 + 100) / 3 = 90; counted, spf0's last 3 are 90k, 95.5k and 100k:
    # (90 + 0 + 100) / 3, spf1's 81k, 90k and 100k: (1000 + 90 + 100) / 3; spf2's 15k is not among its last 3
    assert ("Leaving the off-grid evaluations out changed 2 final returns (every evaluation of the curve counted -> "
            f"scheduled ones only): {spf0} 63.3 -> 90.0; {spf1} 396.7 -> 90.0.") in markdown
    assert run_id_for("Hopper-v5", "sac", "spf", 2) + " " not in markdown.split("changed 2 final returns")[1]


def test_the_report_gives_a_late_window_mean_and_the_seeds_a_difference_would_need(tmp_path):
    """The late window of a 100k run is its scheduled evaluations from 70k on (70k, 80k, 90k, 100k; the
    off-grid one at 75,500 is not one): per seed their mean, per variant the seeds' mean with its interval (the
    min-max at 3 seeds); and the seeds per variant a difference of that size needs at 80% power, from the normal
    approximation n = 2 (z_0.975 + z_0.8)^2 sd^2 / delta^2 with the pooled SD."""
    from statistics import NormalDist

    from services.experiments import stats
    from services.experiments.sweep_report import write_report

    early = [(s, 0.0) for s in range(10_000, 60_001, 10_000)]
    late = {("raw", 0): [100.0, 200.0, 300.0, 400.0], ("raw", 1): [150.0] * 4, ("raw", 2): [200.0] * 4,
            ("spf", 0): [250.0] * 4, ("spf", 1): [300.0] * 4, ("spf", 2): [400.0, 400.0, 400.0, 200.0]}
    curves = {key: early + list(zip(range(70_000, 100_001, 10_000), returns)) + [(75_500, 9999.0)]
              for key, returns in late.items()}
    folder = write_report_folder(tmp_path / "in", {k: sorted(v) for k, v in curves.items()})
    report = write_report(folder, tmp_path / "out")
    markdown = report.markdown.read_text()
    raw, spf = [250.0, 150.0, 200.0], [250.0, 300.0, 350.0]  # each seed's mean of its 4 late evaluations
    assert ("| Hopper-v5 | SAC-RAW | 3 | 70,000-100,000 | 200.0 [150.0, 250.0] | "
            "0: 250.0, 1: 150.0, 2: 200.0 |") in markdown
    assert ("| Hopper-v5 | SAC-SPF | 3 | 70,000-100,000 | 300.0 [250.0, 350.0] | "
            "0: 250.0, 1: 300.0, 2: 350.0 |") in markdown
    sd = np.sqrt((np.var(raw, ddof=1) + np.var(spf, ddof=1)) / 2)
    z = NormalDist().inv_cdf(0.975) + NormalDist().inv_cdf(0.8)
    seeds = int(np.ceil(2 * z ** 2 * sd ** 2 / (np.mean(spf) - np.mean(raw)) ** 2))
    assert (sd, seeds) == (50.0, 4) and stats.seeds_for_power(spf, raw).seeds == seeds  # 2 * 7.85 * 50^2 / 100^2 = 3.9
    assert "| Hopper-v5 | SAC-SPF | SAC-RAW | late-window mean | +100.0 | 50.0 | 4 |" in markdown
    assert "| Hopper-v5 | SAC-SPF | SAC-RAW | final return |" in markdown
    assert "n = 2 (z_0.975 + z_0.8)^2 sd^2 / (X - Y)^2" in markdown


def test_sweep_names_are_folder_names_in_the_user_data_folder(monkeypatch, tmp_path):
    from services.experiments.sweep_plan import sweep_folder

    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path))
    assert sweep_folder("hopper-0.2m") == tmp_path / "spf" / "sweeps" / "hopper-0.2m"
    for bad in ("../up", ".hidden", "a/b", "", "x" * 65):
        with pytest.raises(ValueError, match="invalid sweep name"):
            sweep_folder(bad)


def test_video_of_a_classic_control_task_renders_through_pygame(tmp_path):
    """Pendulum-v1 has no MuJoCo scene: gymnasium draws it with pygame, which the video extra brings."""
    from spf_core.agent import make_agent
    from spf_core.checkpoint import save_checkpoint
    from spf_core.config import make_config

    agent = make_agent(make_config("Pendulum-v1", "sac", "raw", "small"), 3, 1, device="cpu")
    save_checkpoint(tmp_path / "pendulum.pt", agent)
    proc = render_or_skip("--checkpoint", tmp_path / "pendulum.pt", "--episodes", "1", "--max-steps", "3",
                          "-o", tmp_path / "pendulum.mp4")
    frames = video_frames(tmp_path / "pendulum.mp4")
    assert "4 frames" in proc.stdout and len(frames) == 4
    assert all(frame.std() > 10 for frame in frames)
