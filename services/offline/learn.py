"""Learn from a recording in-process (`spf learn-offline`): rebuild the replay buffer from the recorded
transitions, checked as the learner checks them, and train a fresh agent on it without stepping an env."""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable


from spf_core.agent import Agent, make_agent
from spf_core.buffers import ReplayBuffer
from spf_core.checkpoint import save_checkpoint
from spf_core.config import RunConfig, deep_merge, parse_override
from spf_core.envs import clip_action
from spf_core.families import family
from spf_core.runtime import apply_threads
from services.protocol import keys, messages, refusals
from services.recording.format import CONFIG_METADATA
from services.recording.reader import Recording, RecordingError, decoded, iter_messages, topics_of_stream
from services.settings import AgentRecipe

logger = logging.getLogger(__name__)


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

    by_actor: dict[str, list[messages.TransitionBatch]]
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
    rejects = refusals.RejectCounter(logger)
    out = RecordedTransitions({})
    next_seq: dict[str, int] = {}
    recorded = iter_messages(recording.path, topics_of_stream(recording, "transitions"))
    for message, msg in decoded(recording, recorded, messages.TransitionBatch, rejects):
        actor = keys.parse_key(message.topic)[2]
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
            buffer.add(m.obs, clip_action(m.act), m.rew, m.next_obs, m.terminated, m.truncated, m.episode,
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
    SAC's ``rl_step`` (one aux + one SAC update), or only ``aux_step`` with ``aux_only`` (the only thing
    PPO, an on-policy method, can learn from old data). Every ``log_every`` updates (and at the last) the
    metrics go to ``on_log`` and the history. Raises FloatingPointError as soon as a loss is not finite.
    """
    if family(cfg.algo).on_policy and not aux_only:
        raise ValueError(f"algo {cfg.algo} is on-policy: learning offline can only train its encoder (use --aux-only)")
    apply_threads(cfg.train)
    transitions = load_transitions(recording)
    buffer = build_replay_buffer(transitions)
    agent = make_agent(cfg, buffer.obs.shape[1], buffer.act.shape[1])
    agent.observe(buffer.obs[: len(buffer)])  # PPO's observation statistics; a no-op otherwise
    agent.env_steps.fill_(len(buffer))
    started = time.monotonic()
    history: list[tuple[int, dict[str, float]]] = []
    step = agent.aux_step if aux_only else agent.rl_step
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
