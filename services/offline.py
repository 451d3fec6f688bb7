"""Offline tools over recorded runs: replay onto the bus, learn and evaluate from a recording, recover a torn file.

    replay(path, session, speed=None)            re-publish the msgpack channels, identical bytes, log-time order
    learn_offline(path, cfg, updates=1000)       rebuild the replay buffer from the transitions, train in-process
    evaluate_recorded(path, version="latest")    evaluate a policy version from its Weights message
    evaluate_checkpoint(path)                    evaluate a checkpoint's policy
    recover(broken, fixed)                       rewrite a file whose writer died into a valid MCAP
    learning_curves(paths), rollout_episode(...), recovered_states(...), dtft_comparison(...)
                                                 the data behind `services.plots`

A recording (see docs/wire.md, *Recording*) has one ``msgpack`` channel per Zenoh key with the payloads
exactly as received, ``<key>/json`` twins for plotting, and metadata ``spf.config`` whose entry
``resolved`` is the run's full ``RunConfig``. Everything here reads files linearly or through the MCAP
index, so a recording of any size streams through in bounded memory, except a file without summary,
whose messages must be sorted in memory (recover it first to avoid that).
"""
from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterable, Iterator

import numpy as np
import torch
import zenoh
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.summary import Summary
from mcap.writer import CompressionType, Writer

from spf_core.agent import Agent, Policy, RunningMeanStd, make_policy
from spf_core.buffers import ReplayBuffer
from spf_core.checkpoint import load_checkpoint, restore, save_checkpoint
from spf_core.config import RunConfig, deep_merge, parse_override
from spf_core.envs import EnvRunner, evaluate
from spf_core.fourier import discounted_dtft, recover_states
from spf_core.runtime import apply_threads

from . import bus, wire
from .policy_sync import load_weights
from .recorder import CONFIG_METADATA, DEFAULT_CHUNK_SIZE, JSON_SUFFIX, RECORDING_METADATA, inspect_mcap
from .settings import AgentRecipe

logger = logging.getLogger(__name__)

MSGPACK = "msgpack"
EVAL_SEED_OFFSET = 10_000  # the learner evaluates with env seeds seed + 10_000, ...; offline evaluation matches it


class RecordingError(ValueError):
    """A recording that cannot serve the request (no config, no such policy version, not an MCAP file)."""


# ---- reading recordings ---------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class RecordedMessage:
    """One recorded message: its channel topic (the Zenoh key), times in ns, and the payload bytes."""

    topic: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


@dataclass
class Recording:
    """What a recording is about: its run id, channels (topic -> encoding, count) and recorded config."""

    path: Path
    run: str
    complete: bool
    channels: dict[str, dict[str, Any]]
    config: dict[str, Any]

    @property
    def msgpack_topics(self) -> list[str]:
        """The wire channels (not the ``/json`` twins), sorted."""
        return sorted(t for t, c in self.channels.items() if c["message_encoding"] == MSGPACK)

    def run_config(self) -> RunConfig:
        """The resolved spf_core RunConfig the run trained with."""
        resolved = self.config.get("resolved")
        if not isinstance(resolved, dict):
            raise RecordingError(f"{self.path} has no resolved run config (metadata {CONFIG_METADATA}/resolved); "
                                 f"was it written by the spf recorder?")
        return RunConfig.model_validate(resolved)


def open_recording(path: str | Path) -> Recording:
    """Describe a recording (complete or torn) from its summary or a linear read."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"recording {path} does not exist")
    info = inspect_mcap(path)
    if not info["channels"] and not info["metadata"]:
        raise RecordingError(f"{path} holds no MCAP records; is it an MCAP file?")
    channels = {c["topic"]: c for c in info["channels"]}
    return Recording(path, _run_id(info, channels), info["complete"], channels, info["config"])


def _run_id(info: dict[str, Any], channels: dict[str, Any]) -> str:
    """The run id from metadata ``spf.recording``, else from the config, else from the first spf key."""
    run = info["metadata"].get(RECORDING_METADATA, {}).get("run") or info["config"].get("run_id")
    if isinstance(run, str) and run:
        return run
    for topic in channels:
        try:
            return wire.parse_key(topic.removesuffix(JSON_SUFFIX))[0]
        except ValueError:
            continue
    raise RecordingError(f"{info['path']}: cannot tell the run id (no {RECORDING_METADATA} metadata, no spf keys)")


def iter_messages(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[RecordedMessage]:
    """The messages on ``topics`` (all when None) in log-time order; equal log times keep file order.

    A complete file streams through its chunk index; a torn one (no summary) is read linearly up to its
    last complete chunk and sorted in memory, with a stable sort so ties still keep file order.
    """
    wanted = None if topics is None else set(topics)
    with open(path, "rb") as stream:
        reader, summary = _indexed_reader(stream)
        if summary is not None:
            selected = None if wanted is None else sorted(wanted)
            for _, channel, message in reader.iter_messages(topics=selected, log_time_order=True):
                yield _recorded(channel.topic, message)
            return
        stream.seek(0)
        channels: dict[int, str] = {}
        salvaged: list[RecordedMessage] = []
        for record in salvage_records(stream, SalvageState()):
            if isinstance(record, Channel):
                channels[record.id] = record.topic
            elif isinstance(record, Message) and record.channel_id in channels:
                topic = channels[record.channel_id]
                if wanted is None or topic in wanted:
                    salvaged.append(_recorded(topic, record))
    yield from sorted(salvaged, key=lambda m: m.log_time)


def _recorded(topic: str, message: Message) -> RecordedMessage:
    return RecordedMessage(topic, message.log_time, message.publish_time, message.sequence, bytes(message.data))


def _indexed_reader(stream: BinaryIO) -> tuple[Any, Summary | None]:
    """A seeking reader and its summary when the file has a usable chunk index, else (None, None)."""
    try:
        reader = make_reader(stream)
        summary = reader.get_summary()
    except Exception as error:  # noqa: BLE001 - a torn file fails in many ways (no footer, bad offsets)
        logger.info("no usable MCAP summary (%s: %s); reading linearly", type(error).__name__, error)
        return None, None
    if summary is None or not summary.chunk_indexes:
        return None, None
    return reader, summary


def decoded(recording: Recording, messages: Iterable[RecordedMessage], expected_type: type[wire.M],
            rejects: wire.RejectCounter | None = None) -> Iterator[tuple[RecordedMessage, wire.M]]:
    """Strictly decode ``messages`` as ``expected_type`` of the recording's run; bad ones are counted, skipped."""
    rejects = rejects or wire.RejectCounter(logger)
    for message in messages:
        msg = rejects.decode(message.topic, message.data, expected_type, recording.run)
        if msg is not None:
            yield message, msg


def topics_of_stream(recording: Recording, stream: str) -> list[str]:
    """The recording's msgpack topics of one stream (``transitions``, ``weights``, ``eval`` ...)."""
    out = []
    for topic in recording.msgpack_topics:
        try:
            if wire.parse_key(topic)[1] == stream:
                out.append(topic)
        except ValueError:
            continue
    return out


# ---- replay --------------------------------------------------------------------------------------------------
@dataclass
class ReplayStats:
    """What a replay put on the bus."""

    sent: int = 0
    per_topic: Counter = field(default_factory=Counter)
    seconds: float = 0.0
    interrupted: bool = False
    unmatched: list[str] = field(default_factory=list)  # topics no subscriber matched within the wait


def parse_speed(text: str) -> float | None:
    """``"max"`` -> None (as fast as possible); ``"2"`` -> 2.0 (twice the recorded pace)."""
    if text.strip().lower() == "max":
        return None
    try:
        speed = float(text)
    except ValueError:
        raise ValueError(f"speed {text!r} must be a positive number (1.0 = recorded pace) or 'max'") from None
    if not math.isfinite(speed) or speed <= 0:
        raise ValueError(f"speed {text!r} must be a positive number (1.0 = recorded pace) or 'max'")
    return speed


def select_topics(recording: Recording, patterns: Iterable[str] = ()) -> list[str]:
    """The msgpack topics matching any Zenoh key-expression pattern (all when there is none).

    A pattern that does not start with ``spf/`` is relative to the run: ``transitions/*`` means
    ``spf/<run>/transitions/*``.
    """
    topics = recording.msgpack_topics
    patterns = [p if p.startswith(wire.KEY_ROOT + "/") else f"{wire.run_prefix(recording.run)}/{p}" for p in patterns]
    if not patterns:
        return topics
    try:
        exprs = [zenoh.KeyExpr(p) for p in patterns]
    except zenoh.ZError as error:
        raise ValueError(f"bad topic pattern in {patterns}: {error} (use Zenoh key expressions such as "
                         f"'spf/<run>/transitions/*' or 'weights')") from None
    return [t for t in topics if any(e.intersects(zenoh.KeyExpr(t)) for e in exprs)]


def replay(recording: Recording, session: zenoh.Session, *, speed: float | None = 1.0, topics: list[str] | None = None,
           wait_subscriber_s: float | None = None, on_sent: Callable[[int], None] | None = None,
           stop: threading.Event | None = None) -> ReplayStats:
    """Re-publish the recording's msgpack messages on their own keys, identical bytes, in log-time order.

    ``speed``: 1.0 keeps the recorded pace (log-time deltas / speed); None sends as fast as the bus takes
    them. Publishers are RELIABLE + BLOCK, one per key, declared before the first put.
    ``wait_subscriber_s``: wait up to that long (all keys together) for a subscriber to match every key,
    since a publisher's first puts go nowhere until one does; None does not wait. The pacing clock starts
    after that wait. ``on_sent(n)`` is called after each put; ``stop`` ends the replay early.
    """
    topics = recording.msgpack_topics if topics is None else topics
    stop = stop or threading.Event()
    stats = ReplayStats()
    publishers = {topic: bus.data_publisher(session, topic) for topic in topics}
    started = time.monotonic()
    try:
        if wait_subscriber_s is not None:
            stats.unmatched = _wait_for_subscribers(publishers, wait_subscriber_s)
            started = time.monotonic()
        first_log_time: int | None = None
        for message in iter_messages(recording.path, topics):
            first_log_time = message.log_time if first_log_time is None else first_log_time
            due = started + (message.log_time - first_log_time) / 1e9 / speed if speed is not None else 0.0
            if stop.is_set() or _wait_until(due, stop):
                stats.interrupted = True
                break
            publishers[message.topic].put(message.data)
            stats.sent += 1
            stats.per_topic[message.topic] += 1
            if on_sent is not None:
                on_sent(1)
    finally:
        stats.seconds = time.monotonic() - started
        for publisher in publishers.values():
            publisher.undeclare()
    return stats


def _wait_for_subscribers(publishers: dict[str, zenoh.Publisher], timeout: float) -> list[str]:
    """Wait until every publisher has a matching subscriber, ``timeout`` s in all; return the keys without one."""
    deadline = time.monotonic() + timeout
    unmatched = []
    for topic, publisher in publishers.items():
        if not bus.wait_for_subscriber(publisher, max(deadline - time.monotonic(), 0.0)):
            logger.warning("replay: no subscriber matched %s within %.1f s; its messages may go nowhere", topic, timeout)
            unmatched.append(topic)
    return unmatched


def _wait_until(deadline: float, stop: threading.Event) -> bool:
    """Sleep until the monotonic ``deadline``; True if ``stop`` was set meanwhile."""
    delay = deadline - time.monotonic()
    return delay > 0 and stop.wait(delay)


# ---- offline learning ------------------------------------------------------------------------------------------
def offline_config(recording: Recording, *, algo: str | None = None, aux: str | None = None,
                   preset: str | None = None, sets: Iterable[str] = ()) -> RunConfig:
    """The recorded resolved RunConfig with the user's changes: another algo/aux kind, a preset, ``k=v`` sets.

    ``algo``/``aux`` alone replace just those fields and keep every recorded size. A ``preset`` re-resolves
    the recorded recipe (task, ablations, overrides, seed) with that preset, as ``spf up`` would have.
    ``sets`` (``section.field=value``) come last.
    """
    if preset is None:
        layers = recording.run_config().model_dump(mode="json")
        layers["algo"] = algo or layers["algo"]
        layers["aux"]["kind"] = aux or layers["aux"]["kind"]
    else:
        layers = _recorded_recipe(recording, algo=algo, aux=aux, preset=preset).resolve().model_dump(mode="json")
    for text in sets:
        layers = deep_merge(layers, parse_override(text))
    return RunConfig.model_validate(layers)


def _recorded_recipe(recording: Recording, **changes: str | None) -> AgentRecipe:
    recipe = recording.config.get("agent")
    if not isinstance(recipe, dict):
        raise RecordingError(f"{recording.path} has no agent recipe (metadata {CONFIG_METADATA}/agent); "
                             f"change sizes with --set instead of --preset")
    return AgentRecipe.model_validate(recipe).model_copy(update={k: v for k, v in changes.items() if v is not None})


@dataclass
class RecordedTransitions:
    """The transition batches of a recording, per actor in arrival order, duplicates dropped."""

    by_actor: dict[str, list[wire.TransitionBatch]]
    duplicates: int = 0
    wrong_sender: int = 0
    rejected: int = 0

    @property
    def rows(self) -> int:
        return sum(m.n for batches in self.by_actor.values() for m in batches)

    def dims(self) -> tuple[int, int]:
        for batches in self.by_actor.values():
            if batches:
                return batches[0].obs.shape[1], batches[0].act.shape[1]
        raise RecordingError("the recording holds no transitions")


def load_transitions(recording: Recording) -> RecordedTransitions:
    """Every TransitionBatch, checked as the learner checks them: sender = key's actor, seq not repeated."""
    rejects = wire.RejectCounter(logger)
    out = RecordedTransitions({})
    next_seq: dict[str, int] = {}
    messages = iter_messages(recording.path, topics_of_stream(recording, "transitions"))
    for message, msg in decoded(recording, messages, wire.TransitionBatch, rejects):
        actor = wire.parse_key(message.topic)[2]
        if msg.header.sender != actor:
            out.wrong_sender += 1
            continue
        if msg.header.seq < next_seq.get(actor, 0):  # a resend after a restart: the learner drops it too
            out.duplicates += 1
            continue
        next_seq[actor] = msg.header.seq + 1
        out.by_actor.setdefault(actor, []).append(msg)
    out.rejected = rejects.total
    return out


def build_replay_buffer(transitions: RecordedTransitions, capacity: int | None = None) -> ReplayBuffer:
    """A ReplayBuffer holding every recorded transition (capacity defaults to all of them).

    Each actor is its own stream (index = order of first appearance, as the learner numbers them), so
    episode links never cross actors; actions are clipped to [-1, 1] because that is what the env saw.
    """
    obs_dim, act_dim = transitions.dims()
    buffer = ReplayBuffer(capacity or max(transitions.rows, 1), obs_dim, act_dim)
    for stream, batches in enumerate(transitions.by_actor.values()):
        for m in batches:
            buffer.add(m.obs, np.clip(m.act, -1.0, 1.0), m.rew, m.next_obs, m.terminated, m.truncated, m.episode,
                       stream=stream)
    return buffer


@dataclass
class OfflineResult:
    """The trained agent, its buffer and the loss history (update index, metrics)."""

    agent: Agent
    buffer: ReplayBuffer
    history: list[tuple[int, dict[str, float]]]
    seconds: float


def learn_offline(recording: Recording, cfg: RunConfig, updates: int, *, aux_only: bool = False,
                  pretrain_updates: int = 0, log_every: int = 100,
                  on_log: Callable[[int, dict[str, float]], None] | None = None) -> OfflineResult:
    """Train a fresh agent of ``cfg`` on the recording's transitions, in-process, no env stepping.

    ``pretrain_updates`` aux updates first (the paper's encoder pre-training), then ``updates`` updates:
    SAC's ``sac_step`` (one aux + one SAC update), or only ``aux_step`` with ``aux_only`` (the only thing
    PPO, an on-policy method, can learn from old data). Every ``log_every`` updates (and at the last) the
    metrics go to ``on_log`` and the history. Raises FloatingPointError as soon as a loss is not finite.
    """
    if cfg.algo != "sac" and not aux_only:
        raise ValueError(f"algo {cfg.algo} is on-policy: learning offline can only train its encoder (use --aux-only)")
    apply_threads(cfg.train)
    transitions = load_transitions(recording)
    buffer = build_replay_buffer(transitions)
    agent = Agent(cfg, buffer.obs.shape[1], buffer.act.shape[1])
    agent.observe(buffer.obs[: len(buffer)])  # PPO's observation statistics; a no-op otherwise
    agent.env_steps.fill_(len(buffer))
    started = time.monotonic()
    history: list[tuple[int, dict[str, float]]] = []
    step = agent.aux_step if aux_only else agent.sac_step
    agent.pretrain(buffer, pretrain_updates)
    for i in range(1, updates + 1):
        metrics = step(buffer)
        _require_finite(metrics, i)
        if i % max(log_every, 1) == 0 or i == updates:
            history.append((i, metrics))
            if on_log is not None:
                on_log(i, metrics)
    return OfflineResult(agent, buffer, history, time.monotonic() - started)


def _require_finite(metrics: dict[str, float], update: int) -> None:
    bad = {k: v for k, v in metrics.items() if not math.isfinite(v)}
    if bad:
        raise FloatingPointError(f"update {update}: non-finite {bad}; lower the learning rates or check the data")


def save_offline_checkpoint(result: OfflineResult, path: str | Path, recording: Recording) -> Path:
    """Save the agent (not the buffer: it is the recording) with where it came from."""
    extra = {"offline_source": str(recording.path), "offline_run": recording.run,
             "offline_updates": result.history[-1][0] if result.history else 0, "env_steps": len(result.buffer)}
    return save_checkpoint(path, result.agent, extra=extra)


# ---- evaluation ----------------------------------------------------------------------------------------------
@dataclass
class EvalSummary:
    """Deterministic-policy returns and lengths of some episodes, with their statistics."""

    returns: list[float]
    lengths: list[int]
    source: str

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))

    @property
    def min(self) -> float:
        return float(np.min(self.returns))

    @property
    def max(self) -> float:
        return float(np.max(self.returns))


def find_weights(recording: Recording, version: int | str = "latest") -> wire.Weights:
    """The recorded Weights message of ``version`` (an int, or ``"latest"`` for the highest)."""
    wanted = None if version == "latest" else int(version)
    best: wire.Weights | None = None
    seen: list[int] = []
    for _, msg in decoded(recording, iter_messages(recording.path, topics_of_stream(recording, "weights")), wire.Weights):
        seen.append(msg.version)
        if wanted is not None and msg.version == wanted:
            return msg
        if wanted is None and (best is None or msg.version >= best.version):
            best = msg
    if best is None:
        have = f"versions {min(seen)}..{max(seen)}" if seen else "no weights"
        raise RecordingError(f"{recording.path} has no weights version {version} (it holds {have})")
    return best


def policy_from_recording(recording: Recording, version: int | str = "latest") -> tuple[Policy, RunConfig, wire.Weights]:
    """A policy loaded with a recorded Weights message, built from the recorded run config."""
    cfg = recording.run_config()
    msg = find_weights(recording, version)
    policy = make_policy(cfg, msg.obs_dim, msg.act_dim)
    load_weights(policy, msg, msg.obs_dim, msg.act_dim)
    return policy.eval(), cfg, msg


def agent_from_checkpoint(path: str | Path, device: str = "cpu") -> tuple[Agent, dict[str, Any]]:
    """An Agent restored from a checkpoint (built from the config the checkpoint carries), and its extra dict."""
    state = load_checkpoint(path)
    saved = state["agent"]
    cfg = RunConfig.model_validate_json(saved["config"])
    agent = Agent(cfg, int(saved["obs_dim"]), int(saved["act_dim"]), device=device)
    extra = restore(agent, state)
    return agent.eval(), extra


def deterministic(policy: Policy) -> Callable[[np.ndarray], tuple[np.ndarray, float]]:
    """The act function of ``spf_core.envs``: the policy's mean action, no exploration."""
    return lambda obs: (policy.act(obs, deterministic=True)[0], 0.0)


def evaluate_policy(policy: Policy, env_id: str, episodes: int, seed: int, source: str) -> EvalSummary:
    """Returns of ``episodes`` deterministic episodes on env seeds seed, seed+1, ..."""
    returns, lengths = evaluate(deterministic(policy), env_id, episodes, seed)
    return EvalSummary(returns, lengths, source)


def evaluate_recorded(recording: Recording, version: int | str = "latest", episodes: int = 10,
                      seed: int | None = None) -> EvalSummary:
    """Evaluate a recorded policy version; ``seed`` defaults to the learner's evaluation seeds."""
    policy, cfg, msg = policy_from_recording(recording, version)
    seed = cfg.train.seed + EVAL_SEED_OFFSET if seed is None else seed
    source = f"{recording.path} weights v{msg.version} ({msg.algo}-{msg.aux}, {msg.env_steps} env steps)"
    return evaluate_policy(policy, cfg.train.env_id, episodes, seed, source)


def evaluate_checkpoint(path: str | Path, episodes: int = 10, seed: int | None = None) -> EvalSummary:
    """Evaluate a checkpoint's policy; ``seed`` defaults to the learner's evaluation seeds."""
    agent, _ = agent_from_checkpoint(path)
    cfg = agent.cfg
    seed = cfg.train.seed + EVAL_SEED_OFFSET if seed is None else seed
    source = f"{path} ({cfg.algo}-{cfg.aux.kind}, {int(agent.rl_updates)} updates)"
    return evaluate_policy(agent.policy, cfg.train.env_id, episodes, seed, source)


# ---- recovery of a torn file --------------------------------------------------------------------------------------
@dataclass
class SalvageState:
    """How far a linear read got: the end offset of the last record read whole, chunks, why it stopped."""

    good_end: int = 0
    chunks: int = 0
    complete: bool = False  # the footer was reached: nothing was torn
    stop_reason: str = ""


_KEPT_RECORDS = (Header, Schema, Channel, Metadata, Message, Attachment)


def salvage_records(stream: BinaryIO, state: SalvageState) -> Iterator[Header | Schema | Channel | Metadata |
                                                                         Message | Attachment]:
    """The data-section records of an MCAP stream, read linearly, up to the first one that is not whole.

    A chunk's records come out only once the whole chunk has been read and its CRC checked, so a torn
    chunk contributes nothing. The summary section (after DataEnd) repeats what came before and is skipped.
    """
    in_summary = False
    try:
        for record in StreamReader(stream, skip_magic=False, emit_chunks=True).records:
            if isinstance(record, Chunk):
                inner = breakup_chunk(record, validate_crc=True)
                state.chunks += 1
                state.good_end = stream.tell()
                yield from inner
                continue
            state.good_end = stream.tell()
            if isinstance(record, DataEnd):
                in_summary = True
            elif isinstance(record, Footer):
                state.complete = True
            elif not in_summary and isinstance(record, _KEPT_RECORDS):
                yield record
        state.good_end = stream.tell()  # past the closing magic
    except Exception as error:  # noqa: BLE001 - a torn tail fails in the reader, in struct, or in zstd
        state.stop_reason = f"{type(error).__name__}: {error}" if str(error) else type(error).__name__


@dataclass
class RecoveryReport:
    """What ``recover`` kept: messages per topic, chunks, and how many bytes at the tail were lost."""

    source: Path
    output: Path
    per_topic: Counter
    chunks: int
    file_bytes: int
    good_bytes: int
    input_complete: bool
    stop_reason: str

    @property
    def messages(self) -> int:
        return sum(self.per_topic.values())

    @property
    def bytes_lost(self) -> int:
        return self.file_bytes - self.good_bytes


def default_recovered_path(broken: str | Path) -> Path:
    """``run.mcap`` -> ``run.recovered.mcap`` next to it."""
    broken = Path(broken)
    return broken.with_name(broken.stem + ".recovered.mcap")


def recover(broken: str | Path, fixed: str | Path | None = None) -> RecoveryReport:
    """Rewrite ``broken`` (a file whose writer was killed) into a valid, indexed MCAP file ``fixed``.

    Keeps the header's profile, every schema, channel, metadata and attachment, and every message of every
    complete chunk, in file order with their times and sequence numbers. Records after the first torn
    one are lost (the report says how many bytes). Raises RecordingError if nothing could be read.
    """
    broken, fixed = Path(broken), Path(fixed) if fixed is not None else default_recovered_path(broken)
    if fixed.resolve() == broken.resolve():
        raise RecordingError(f"refusing to overwrite {broken} in place; choose another output with -o")
    state = SalvageState()
    per_topic: Counter = Counter()
    fixed.parent.mkdir(parents=True, exist_ok=True)
    tmp = fixed.with_name(fixed.name + ".tmp")  # renamed when complete: a failed recovery leaves no half file
    try:
        with open(broken, "rb") as source, open(tmp, "wb") as sink:
            copier = _RecordCopier(Writer(sink, chunk_size=DEFAULT_CHUNK_SIZE, compression=CompressionType.ZSTD))
            for record in salvage_records(source, state):
                topic = copier.copy(record)
                if topic is not None:
                    per_topic[topic] += 1
            if not copier.started:
                raise RecordingError(f"{broken} is not a readable MCAP file ({state.stop_reason or 'no header'})")
            copier.finish()
        tmp.replace(fixed)
    finally:
        tmp.unlink(missing_ok=True)
    return RecoveryReport(broken, fixed, per_topic, state.chunks, broken.stat().st_size, state.good_end,
                          state.complete, state.stop_reason)


class _RecordCopier:
    """Writes salvaged records into a fresh MCAP writer, renumbering schema and channel ids as it registers them."""

    def __init__(self, writer: Writer):
        self.writer = writer
        self.started = False
        self._schemas: dict[int, int] = {0: 0}
        self._channels: dict[int, tuple[int, str]] = {}

    def copy(self, record: Any) -> str | None:
        """Copy one record; returns the topic when it was a message."""
        if isinstance(record, Header):
            self.writer.start(profile=record.profile, library="spf-recover")
            self.started = True
            return None
        if not self.started:  # a file always starts with its header; anything else first is not an MCAP we wrote
            raise RecordingError(f"MCAP data before the header ({type(record).__name__})")
        if isinstance(record, Schema) and record.id not in self._schemas:
            self._schemas[record.id] = self.writer.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel) and record.id not in self._channels:
            new_id = self.writer.register_channel(record.topic, record.message_encoding,
                                                  self._schemas.get(record.schema_id, 0), dict(record.metadata))
            self._channels[record.id] = (new_id, record.topic)
        elif isinstance(record, Metadata):
            self.writer.add_metadata(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            self.writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
        elif isinstance(record, Message) and record.channel_id in self._channels:
            new_id, topic = self._channels[record.channel_id]
            self.writer.add_message(new_id, record.log_time, record.data, record.publish_time, record.sequence)
            return topic
        return None

    def finish(self) -> None:
        self.writer.finish()


# ---- learning curves --------------------------------------------------------------------------------------------
@dataclass
class RunCurve:
    """One run's evaluation history: mean deterministic return at each global env step."""

    path: Path
    label: str
    env_id: str
    steps: np.ndarray
    returns: np.ndarray


@dataclass
class VariantCurve:
    """Several runs (seeds) of one variant on one task, on a common step grid: mean and min-max band."""

    label: str
    env_id: str
    steps: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    runs: int


LABEL_FIELDS = ("variant", "algo", "aux", "run", "env")


def variant_label(recording: Recording, label_by: str = "variant") -> str:
    """The legend label of a run: ``SAC-SPF`` (variant, with ablations), ``SPF`` (aux), ``SAC`` (algo), the run
    id, the env id, or ``field=value`` for any dotted field of the resolved config (e.g. ``encoder.block``)."""
    cfg = recording.run_config()
    if label_by == "variant":
        ablations = recording.config.get("agent", {}).get("ablations") or []
        base = f"{cfg.algo}-{cfg.aux.kind}".upper()
        return f"{base} ({', '.join(ablations)})" if ablations else base
    if label_by == "algo":
        return cfg.algo.upper()
    if label_by == "aux":
        return cfg.aux.kind.upper()
    if label_by == "run":
        return recording.run
    if label_by == "env":
        return cfg.train.env_id
    value: Any = cfg.model_dump(mode="json")
    for part in label_by.split("."):
        if not isinstance(value, dict) or part not in value:
            raise ValueError(f"--label-by {label_by!r}: use one of {', '.join(LABEL_FIELDS)} or a dotted config "
                             f"field such as aux.kind or encoder.block")
        value = value[part]
    return f"{label_by}={json.dumps(value) if not isinstance(value, str) else value}"


def run_curve(recording: Recording, label_by: str = "variant") -> RunCurve:
    """The run's Eval messages as (env steps, mean return), sorted by steps; a repeated step keeps the last."""
    by_step: dict[int, float] = {}
    for _, msg in decoded(recording, iter_messages(recording.path, topics_of_stream(recording, "eval")), wire.Eval):
        if msg.returns:
            by_step[msg.env_steps] = float(np.mean(msg.returns))
    steps = np.array(sorted(by_step), dtype=np.int64)
    returns = np.array([by_step[s] for s in steps], dtype=np.float64)
    return RunCurve(recording.path, variant_label(recording, label_by), recording.run_config().train.env_id, steps,
                    returns)


def aggregate_seeds(runs: list[RunCurve]) -> VariantCurve:
    """Mean, min and max over runs at every step any of them evaluated; a run only counts inside its own range."""
    grid = np.unique(np.concatenate([r.steps for r in runs]))
    stacked = np.stack([np.interp(grid, r.steps, r.returns, left=np.nan, right=np.nan) for r in runs])
    return VariantCurve(runs[0].label, runs[0].env_id, grid, np.nanmean(stacked, axis=0), np.nanmin(stacked, axis=0),
                        np.nanmax(stacked, axis=0), len(runs))


def merge_run_files(curves: list[RunCurve]) -> RunCurve:
    """One run recorded in several files (a restarted recorder opens a new one): union of its evaluations."""
    by_step: dict[int, float] = {}
    for curve in sorted(curves, key=lambda c: c.path.stat().st_mtime):
        by_step.update(zip(curve.steps.tolist(), curve.returns.tolist()))
    steps = np.array(sorted(by_step), dtype=np.int64)
    return RunCurve(curves[0].path, curves[0].label, curves[0].env_id, steps,
                    np.array([by_step[s] for s in steps], dtype=np.float64))


def learning_curves(paths: Iterable[str | Path], label_by: str = "variant") -> list[VariantCurve]:
    """One curve per (task, label), runs with the same label averaged as seeds; runs without evals are skipped.

    Files of the same run id are one run, not seeds: their evaluations are merged first.
    """
    by_run: dict[str, list[RunCurve]] = {}
    for path in dict.fromkeys(Path(p).resolve() for p in paths):  # a file named twice is still one run
        recording = open_recording(path)
        by_run.setdefault(recording.run, []).append(run_curve(recording, label_by))
    groups: dict[tuple[str, str], list[RunCurve]] = {}
    for run, files in by_run.items():
        curve = merge_run_files(files)
        if len(curve.steps) == 0:
            logger.warning("run %s has no evaluations; left out of the curves", run)
            continue
        groups.setdefault((curve.env_id, curve.label), []).append(curve)
    if not groups:
        raise RecordingError("none of the recordings holds an evaluation (spf/<run>/eval)")
    return [aggregate_seeds(runs) for _, runs in sorted(groups.items())]


# ---- SPF visualisation -----------------------------------------------------------------------------------------
@dataclass
class EpisodeTrace:
    """One deterministic episode: states s_0..s_T ([T+1, D], the last is the final observation), actions [T, A]."""

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray


def rollout_episode(agent: Agent, env_id: str, max_steps: int, seed: int) -> EpisodeTrace:
    """Step ``env_id`` with the agent's deterministic policy until the episode ends or ``max_steps``."""
    runner = EnvRunner(env_id, seed)
    act = deterministic(agent.policy)
    states, actions, rewards = [runner.obs], [], []
    try:
        for _ in range(max_steps):
            step = runner.step(act)
            states.append(step.next_obs)
            actions.append(np.clip(step.act, -1.0, 1.0))
            rewards.append(step.rew)
            if step.terminated or step.truncated:
                break
    finally:
        runner.close()
    return EpisodeTrace(np.stack(states), np.stack(actions), np.asarray(rewards, np.float32))


def require_fourier_agent(agent: Agent) -> None:
    """Recovery needs a predictor of the state sequence's DTFT, i.e. aux kind spf."""
    if agent.cfg.aux.kind != "spf":
        raise ValueError(f"this plot needs an SPF agent (aux.kind=spf); the checkpoint's agent is "
                         f"{agent.cfg.algo}-{agent.cfg.aux.kind}")


@torch.no_grad()
def aux_signal_space(agent: Agent, states: np.ndarray) -> np.ndarray:
    """States as the auxiliary task sees them: normalised when the agent normalises observations (PPO)."""
    if not isinstance(agent.obs_norm, RunningMeanStd):
        return np.asarray(states, np.float64)
    x = torch.as_tensor(np.asarray(states, np.float32), device=agent.device)
    return agent.obs_norm(x).double().cpu().numpy()


@torch.no_grad()
def predicted_spectra(agent: Agent, obs: np.ndarray, act: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The SPF prediction (Re, Im), each [N, K, D], at (obs[i], act[i]), with the aux networks in eval mode."""
    require_fourier_agent(agent)
    was_training = agent.aux.training
    agent.aux.eval()
    try:
        x = torch.as_tensor(aux_signal_space(agent, obs), dtype=torch.float32, device=agent.device)
        a = torch.as_tensor(np.asarray(act, np.float32), device=agent.device)
        re, im = agent.aux.predict(x, a)
    finally:
        agent.aux.train(was_training)
    return re.double().cpu().numpy(), im.double().cpu().numpy()


def recovered_states(agent: Agent, episode: EpisodeTrace, ks: Iterable[int] = range(1, 6)) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """(true states, {k: estimates}) in the aux's signal space, each [T+1, D].

    Row t of estimate k recovers s_t from the prediction at (s_{t-k}, a_{t-k}) by the inverse DTFT
    (element k-1 of ``fourier.recover_states``); rows t < k have no such prediction and are NaN.
    """
    L, gamma = agent.cfg.aux.L, agent.cfg.aux.gamma
    re, im = predicted_spectra(agent, episode.states[:-1], episode.actions)
    sequences = np.stack([recover_states(re[i], im[i], gamma, L) for i in range(len(re))])  # [T, L, D]
    true = aux_signal_space(agent, episode.states)
    out: dict[int, np.ndarray] = {}
    for k in ks:
        if not 1 <= k <= L:
            raise ValueError(f"k={k} must be within 1..L={L}")
        estimate = np.full_like(true, np.nan)
        estimate[k:] = sequences[: len(true) - k, k - 1]
        out[k] = estimate
    return true, out


@dataclass
class SpectrumComparison:
    """True discounted DTFT of s_{t+1..t+W} vs the prediction at (s_t, a_t), each complex [K, D]."""

    t: int
    window: int
    true: np.ndarray
    predicted: np.ndarray
    L: int
    gamma: float


def dtft_comparison(agent: Agent, episode: EpisodeTrace, window: int = 200) -> SpectrumComparison:
    """Compare at the step t whose future states s_{t+1..} are the episode's last ``window`` states.

    An episode shorter than ``window`` + 1 states uses t = 0 (all of it).
    """
    L, gamma = agent.cfg.aux.L, agent.cfg.aux.gamma
    t = max(len(episode.states) - 1 - window, 0)
    states = aux_signal_space(agent, episode.states)
    true = discounted_dtft(states[t + 1:], gamma, L)
    re, im = predicted_spectra(agent, episode.states[t:t + 1], episode.actions[t:t + 1])
    return SpectrumComparison(t, len(states) - 1 - t, true, re[0] + 1j * im[0], L, gamma)

