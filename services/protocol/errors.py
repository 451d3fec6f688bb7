"""Why a message was refused: one exception for every breach of the wire format, with a ``kind``.

Receivers count refusals per kind (``RejectCounter``) and put the counts on the metrics stream, so
the kinds are a fixed, documented vocabulary (``docs/wire.md``) rather than free text. Key parsing,
field checks and decoding all raise it, so this module sits below all of them.
"""

from __future__ import annotations

REJECT_KINDS = ("malformed", "truncated", "version", "run", "shape", "nonfinite", "too_large", "key", "out_of_range")
"""Why a message was refused. ``key``: the key (or liveliness token) is not a concrete spf key of this
run, e.g. it carries a wildcard chunk such as ``$*``; ``out_of_range``: finite values outside the
bounds the receiver accepts (the learner's observation, reward and action bounds)."""


class WireError(ValueError):
    """A payload (or a message being built) that breaks the wire format.

    ``kind`` is one of ``REJECT_KINDS``; ``reason`` says what exactly is wrong.
    """

    def __init__(self, kind: str, reason: str):
        if kind not in REJECT_KINDS:
            raise ValueError(f"unknown rejection kind {kind!r}; expected one of {REJECT_KINDS}")
        super().__init__(f"{kind}: {reason}")
        self.kind = kind
        self.reason = reason
