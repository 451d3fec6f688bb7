"""Checkpoints: the whole agent (and optionally its replay buffer), written atomically, read safely.

Files are loaded with `torch.load(weights_only=True)`: only tensors and plain containers are
accepted, so a checkpoint from an untrusted source cannot run code when it is opened.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import torch

from .agent import Agent
from .buffers import ReplayBuffer


def save_checkpoint(path: str | Path, agent: Agent, buffer: ReplayBuffer | None = None,
                    extra: dict[str, Any] | None = None) -> Path:
    """Write to a temporary file and rename, so a crash never leaves a half-written checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {"agent": agent.state_dict_full(), "extra": extra or {}}
    if buffer is not None:
        state["replay"] = buffer.state_dict()
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())  # the bytes are on disk before the name points at them
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """The checkpoint's dict; refuses anything that needs unpickling of arbitrary objects."""
    try:
        return torch.load(Path(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError and others; name the file either way
        raise ValueError(f"refusing checkpoint {path}: not a plain tensor checkpoint ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''})") from exc


def restore(agent: Agent, state: dict[str, Any], buffer: ReplayBuffer | None = None) -> dict[str, Any]:
    """Load a checkpoint dict into an agent (and buffer); returns its `extra` dict."""
    agent.load_state_dict_full(state["agent"])
    if buffer is not None and "replay" in state:
        buffer.load_state_dict(state["replay"])
    return state.get("extra", {})


def state_hash(agent: Agent) -> str:
    """sha256 over every tensor of the agent's state dict (names, dtypes, shapes, bytes), in name order."""
    digest = hashlib.sha256()
    for name, tensor in sorted(agent.state_dict().items()):
        t = tensor.detach().cpu().contiguous()
        digest.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        digest.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return digest.hexdigest()
