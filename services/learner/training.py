"""A wire batch into the learner's `spf_core.trainer.Trainer`, named in the trace by its sender, seq and digest.

The trainer (shared with `spf local` and `spf reproduce`) owns the training state and its trace; what is the
wire's here is the digest: several batches may arrive at one arrival key and seq (a refused one moves no seq),
and the trace names the one that was taken.
"""
from __future__ import annotations

import hashlib

import numpy as np

from spf_core.trainer import Trainer
from services.protocol import messages


def store_batch(trainer: Trainer, msg: messages.TransitionBatch) -> None:
    trainer.store(msg, msg.header.sender, msg.header.seq, batch_digest(msg))


def batch_digest(msg: messages.TransitionBatch) -> str:
    """A short hash of what a batch holds (header and every field)."""
    h = hashlib.blake2b(digest_size=8)
    h.update(f"{msg.header.sender}/{msg.header.seq}/{msg.header.t!r}/{msg.policy_version}/{msg.first_step}".encode())
    for name in ("obs", "act", "rew", "next_obs", "terminated", "truncated", "episode", "logp"):
        values = getattr(msg, name)
        if values is not None:
            h.update(f"{name}{values.dtype.str}{values.shape}".encode())
            h.update(np.ascontiguousarray(values).tobytes())
    return h.hexdigest()
