"""Counting refusals: a receiver drops what it cannot accept and keeps going, but never silently.

A peer can send garbage, or thousands of fake ids, at any rate; so refusals are counted per kind and
per sender (the id the key names, since a peer writes its own header) and logged once per sender and
kind, and the counts go on the metrics stream. The number of senders counted by name is bounded, so
a flood of fake ids costs a fixed amount of memory.
"""

from __future__ import annotations

import logging
import threading

from . import codec, keys
from .errors import REJECT_KINDS, WireError

MAX_REJECT_SENDERS = 256  # senders counted by name; the rest share one bucket, so 5,000 fake ids cost nothing


class RejectCounter:
    """Counts refused messages per kind and per sender (thread-safe); logs the first of each (sender, kind).

    The sender is the id the key names (not the header, which a peer writes). One log line per sender
    and kind keeps a flood from flooding the log; ``counts()`` and ``by_sender()`` feed the metrics
    stream so the rest stay visible. Senders beyond ``MAX_REJECT_SENDERS`` share the ``other`` bucket.
    """

    def __init__(self, logger: logging.Logger | None = None):
        self._logger = logger or logging.getLogger(__name__)
        self._lock = threading.Lock()
        self._counts = dict.fromkeys(REJECT_KINDS, 0)
        self._senders: dict[str, int] = {}
        self._logged: set[tuple[str, str]] = set()

    def count(self, error: WireError, key: str) -> None:
        """Record one refusal of a message received on ``key``."""
        sender = keys.sender_of_key(key)
        with self._lock:
            self._counts[error.kind] += 1
            if sender not in self._senders and len(self._senders) >= MAX_REJECT_SENDERS:
                sender = "other"
            self._senders[sender] = self._senders.get(sender, 0) + 1
            first = (sender, error.kind) not in self._logged
            if first:
                self._logged.add((sender, error.kind))
        if first:
            self._logger.warning("refused a message from %r on %.160s (%s); further %r refusals from it are only "
                                 "counted", sender, key, error, error.kind)

    def decode(self, key: str, payload: bytes, expected_type: type[codec.M], run: str | None) -> codec.M | None:
        """:func:`codec.decode`, counting and returning None instead of raising on a bad key or payload."""
        try:
            keys.parse_key(key)
            return codec.decode(payload, expected_type, run)
        except WireError as error:
            self.count(error, key)
            return None

    def counts(self) -> dict[str, int]:
        """Refusals so far, per kind (every kind present, zeros included)."""
        with self._lock:
            return dict(self._counts)

    def by_sender(self) -> dict[str, int]:
        """Refusals so far, per sender id named by the key (``?``: the key named none)."""
        with self._lock:
            return dict(self._senders)

    @property
    def total(self) -> int:
        """Refusals so far, all kinds together."""
        with self._lock:
            return sum(self._counts.values())
