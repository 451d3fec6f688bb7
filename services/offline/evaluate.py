"""Evaluate a recorded policy version or a checkpoint (`spf eval`), on the learner's evaluation seeds."""
from __future__ import annotations

from pathlib import Path

from spf_core.agent import Policy, make_policy
from spf_core.analysis import EvalSummary, agent_from_checkpoint, evaluate_policy
from spf_core.config import RunConfig
from spf_core.inference import TrainedPolicy
from services.protocol import messages
from services.protocol.policy_sync import load_weights
from services.recording.reader import Recording, RecordingError, decoded, iter_messages, topics_of_stream


def find_weights(recording: Recording, version: int | str = "latest") -> messages.Weights:
    """The recorded Weights message of ``version`` (an int, or ``"latest"`` for the highest)."""
    wanted = None if version == "latest" else int(version)
    best: messages.Weights | None = None
    seen: list[int] = []
    weights = iter_messages(recording.path, topics_of_stream(recording, "weights"))
    for _, msg in decoded(recording, weights, messages.Weights):
        seen.append(msg.version)
        if wanted is not None and msg.version == wanted:
            return msg
        if wanted is None and (best is None or msg.version >= best.version):
            best = msg
    if best is None:
        have = f"versions {min(seen)}..{max(seen)}" if seen else "no weights"
        raise RecordingError(f"{recording.path} has no weights version {version} (it holds {have})")
    return best


def policy_from_recording(recording: Recording,
                          version: int | str = "latest") -> tuple[Policy, RunConfig, messages.Weights]:
    """A policy loaded with a recorded Weights message, built from the recorded run config."""
    cfg = recording.run_config()
    msg = find_weights(recording, version)
    policy = make_policy(cfg, msg.obs_dim, msg.act_dim)
    load_weights(policy, msg, msg.obs_dim, msg.act_dim)
    return policy.eval(), cfg, msg


def load_recorded_policy(path: str | Path, version: int | str = "latest", seed: int = 0) -> TrainedPolicy:
    """A recorded weights version (default the latest) acting in the env's own action space, as
    `spf_core.inference.load_policy` loads a checkpoint's."""
    from services.recording.reader import open_recording

    policy, cfg, _ = policy_from_recording(open_recording(path), version)
    return TrainedPolicy(policy, cfg, seed)


def evaluate_recorded(recording: Recording, version: int | str = "latest", episodes: int = 10,
                      seed: int | None = None) -> EvalSummary:
    """Evaluate a recorded policy version; ``seed`` defaults to the learner's evaluation seeds."""
    policy, cfg, msg = policy_from_recording(recording, version)
    source = f"{recording.path} weights v{msg.version} ({msg.algo}-{msg.aux}, {msg.env_steps} env steps)"
    return evaluate_policy(policy, cfg, episodes, seed, source)


def evaluate_checkpoint(path: str | Path, episodes: int = 10, seed: int | None = None) -> EvalSummary:
    """Evaluate a checkpoint's policy; ``seed`` defaults to the learner's evaluation seeds."""
    agent, _ = agent_from_checkpoint(path)
    cfg = agent.cfg
    source = f"{path} ({cfg.algo}-{cfg.aux.kind}, {int(agent.rl_updates)} updates)"
    return evaluate_policy(agent.policy, cfg, episodes, seed, source)
