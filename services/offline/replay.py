"""Replay a recording onto the bus (`spf replay`): same keys, identical bytes, log-time order, paced or not."""
from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Iterable

import zenoh

from services.protocol import bus, keys
from services.recording.reader import Recording, iter_messages

logger = logging.getLogger(__name__)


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
    patterns = [p if p.startswith(keys.KEY_ROOT + "/") else f"{keys.run_prefix(recording.run)}/{p}" for p in patterns]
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
            logger.warning("replay: no subscriber matched %s within %.1f s; its messages may go nowhere",
                           topic, timeout)
            unmatched.append(topic)
    return unmatched


def _wait_until(deadline: float, stop: threading.Event) -> bool:
    """Sleep until the monotonic ``deadline``; True if ``stop`` was set meanwhile."""
    delay = deadline - time.monotonic()
    return delay > 0 and stop.wait(delay)
