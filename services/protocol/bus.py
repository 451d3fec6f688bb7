"""The Zenoh bus: sessions from config, reliable publishers, subscribers, liveliness, late-join.

Every data publisher uses RELIABLE delivery and CongestionControl.BLOCK: Zenoh's default, DROP,
silently lost about two thirds of small messages under load here. BLOCK turns a slow consumer
into back-pressure on the sender instead, which credits (see docs/wire.md) keep bounded; a put
that cannot progress for 5 s makes Zenoh close the link, so no consumer may stall for that long.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
import time
from typing import Callable, Iterator, Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from services.signals import stop_on_signals

logger = logging.getLogger(__name__)

from services.protocol.transport import OnAliveChange, OnMessage, Presence  # noqa: F401 (Presence: the shells' import)


class BusError(RuntimeError):
    """The bus could not be set up (bad config, unreachable endpoint, refused credentials)."""


class BusConfig(BaseModel):
    """How one process joins the Zenoh bus."""

    model_config = ConfigDict(extra="forbid")

    mode: Literal["peer", "client", "router"] = Field(
        "peer", description="Zenoh role: peer (direct links), client (all traffic via a router) or router.")
    connect: list[str] = Field(
        default_factory=list, description="Endpoints to connect to, e.g. tcp/127.0.0.1:7447.")
    listen: list[str] = Field(
        default_factory=list,
        description="Endpoints to listen on, e.g. tcp/127.0.0.1:7447; empty keeps Zenoh's default for the mode.")
    multicast_scouting: bool = Field(
        False, description="Find peers by UDP multicast; off so that a lab LAN does not auto-join other runs.")
    config_file: str | None = Field(
        None, description="Zenoh JSON5 config file (auth, ACL, TLS); fields set here explicitly override it.")
    connect_timeout_s: float = Field(
        60.0, ge=0, description="Client mode: keep retrying the router this long at start (services may start first).")
    user: str | None = Field(None, description="Zenoh usrpwd authentication user name (needs password).")
    password: str | None = Field(None, description="Zenoh usrpwd authentication password (needs user).")
    tls_root_ca: str | None = Field(
        None, description="TLS (tls/ endpoints): the CA certificate (PEM) the other side's certificate must chain to.")
    tls_certificate: str | None = Field(
        None, description="TLS: this process's certificate (PEM): presented when it listens, and under mutual TLS "
                          "when it connects (needs tls_private_key).")
    tls_private_key: str | None = Field(None, description="TLS: the private key (PEM) of tls_certificate.")
    tls_mtls: bool = Field(
        False, description="Mutual TLS: a listener refuses clients without a certificate signed by tls_root_ca; "
                           "a client presents tls_certificate.")

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints_look_like_locators(cls, endpoints: list[str]) -> list[str]:
        for endpoint in endpoints:
            protocol, _, address = endpoint.partition("/")
            if not protocol or not address:
                raise ValueError(f"endpoint {endpoint!r} should look like tcp/127.0.0.1:7447")
        return endpoints

    @model_validator(mode="after")
    def _user_and_password_together(self) -> "BusConfig":
        if (self.user is None) != (self.password is None):
            raise ValueError("set both user and password for Zenoh usrpwd authentication, or neither")
        if (self.tls_certificate is None) != (self.tls_private_key is None):
            raise ValueError("set both tls_certificate and tls_private_key, or neither")
        if self.tls_mtls and self.tls_certificate is None:
            raise ValueError("tls_mtls needs tls_certificate and tls_private_key (the certificate this side presents)")
        return self


def zenoh_config(cfg: BusConfig) -> zenoh.Config:
    """The ``zenoh.Config`` for ``cfg``: the config file (if any) with the fields applied on top.

    With a config file only the fields set explicitly override it; without one every field
    applies (an empty ``listen`` still leaves Zenoh's default). Values go in as JSON5 text.
    """
    config = _load_base_config(cfg.config_file)
    for key, value in _config_overrides(cfg).items():
        try:
            config.insert_json5(key, json.dumps(value))
        except zenoh.ZError as error:
            raise BusError(f"invalid Zenoh setting {key}={value!r}: {error}") from None
    return config


def _load_base_config(config_file: str | None) -> zenoh.Config:
    if config_file is None:
        return zenoh.Config()
    try:
        return zenoh.Config.from_file(config_file)
    except (zenoh.ZError, OSError) as error:
        raise BusError(f"cannot load Zenoh config file {config_file}: {error}") from None


def _config_overrides(cfg: BusConfig) -> dict[str, object]:
    explicit = cfg.model_fields_set if cfg.config_file else set(BusConfig.model_fields)
    overrides: dict[str, object] = {}
    if "mode" in explicit:
        overrides["mode"] = cfg.mode
    if "connect" in explicit and (cfg.connect or cfg.config_file):
        overrides["connect/endpoints"] = cfg.connect
    if "listen" in explicit and (cfg.listen or cfg.config_file):
        overrides["listen/endpoints"] = cfg.listen
    if "multicast_scouting" in explicit:
        overrides["scouting/multicast/enabled"] = cfg.multicast_scouting
    if cfg.mode == "client" and "connect_timeout_s" in explicit:
        overrides["connect/timeout_ms"] = int(cfg.connect_timeout_s * 1000)
    if cfg.user is not None:
        overrides["transport/auth/usrpwd/user"] = cfg.user
        overrides["transport/auth/usrpwd/password"] = cfg.password
    overrides.update(_tls_overrides(cfg))
    return overrides


def _tls_overrides(cfg: BusConfig) -> dict[str, object]:
    """Zenoh's TLS link settings (transport/link/tls) from the tls_* fields: the same certificate serves
    listening and, under mutual TLS, connecting, since a peer does both."""
    tls: dict[str, object] = {}
    if cfg.tls_root_ca is not None:
        tls["root_ca_certificate"] = cfg.tls_root_ca
    if cfg.tls_certificate is not None:
        tls.update(listen_certificate=cfg.tls_certificate, listen_private_key=cfg.tls_private_key,
                   connect_certificate=cfg.tls_certificate, connect_private_key=cfg.tls_private_key)
    if cfg.tls_mtls:
        tls["enable_mtls"] = True
    return {f"transport/link/tls/{k}": v for k, v in tls.items()}


def open_session(cfg: BusConfig) -> zenoh.Session:
    """Open a Zenoh session for ``cfg``; raise :class:`BusError` naming the endpoints on failure."""
    try:
        return zenoh.open(zenoh_config(cfg))
    except zenoh.ZError as error:
        raise BusError(
            f"cannot open Zenoh session (mode={cfg.mode}, connect={cfg.connect}, listen={cfg.listen}): "
            f"{str(error).rstrip('.')}. "
            f"Is the router/peer up, the endpoint free, and are the credentials right?"
        ) from None


@contextlib.contextmanager
def session_for(cfg: BusConfig) -> Iterator[zenoh.Session]:
    """`open_session`, closed on the way out whatever happens."""
    session = open_session(cfg)
    try:
        yield session
    finally:
        session.close()


def data_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher on ``key`` with RELIABLE delivery and BLOCK congestion control (never drops)."""
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )


def wait_for_subscriber(publisher: zenoh.Publisher, timeout: float) -> bool:
    """Wait until some subscriber matches ``publisher``; True if one did within ``timeout`` s.

    A publisher's first puts go nowhere until a subscriber matches. Note that
    ``publisher.matching_status`` is a MatchingStatus object, always truthy: test ``.matching``.
    """
    return _wait_matching(publisher, timeout)


def _wait_matching(entity: zenoh.Publisher | zenoh.Querier, timeout: float) -> bool:
    matched = threading.Event()

    def on_status(status: zenoh.MatchingStatus) -> None:
        if status.matching:
            matched.set()

    listener = entity.declare_matching_listener(on_status)
    try:
        return entity.matching_status.matching or matched.wait(timeout)
    finally:
        listener.undeclare()


def subscribe(session: zenoh.Session, key_expr: str, on_message: OnMessage) -> zenoh.Subscriber:
    """Call ``on_message(key, payload)`` for every sample put on ``key_expr``.

    ``on_message`` runs on Zenoh's callback thread: it must return quickly (a slow callback
    back-pressures every BLOCK publisher feeding this session). An exception it raises is logged
    and swallowed, so one bad message cannot kill the subscription. Keep the returned subscriber
    and undeclare it when done.
    """

    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        key = str(sample.key_expr)
        try:
            on_message(key, sample.payload.to_bytes())
        except Exception:
            logger.exception("subscriber callback for %s failed on %s", key_expr, key)

    return session.declare_subscriber(key_expr, on_sample)


class Inbox:
    """A subscriber whose (key, payload) pairs wait in a bounded queue for a consumer thread.

    When the queue is full the Zenoh callback waits up to ``full_wait_s`` (brief back-pressure
    absorbs a spike), then drops the message and counts it in ``dropped``. It never waits
    forever: a blocked receive thread stalls every subscription of the session and, after 5 s,
    makes Zenoh close the sender's link. Seq numbers make any drop visible to the consumer.
    """

    def __init__(self, session: zenoh.Session, key_expr: str, capacity: int = 4096, full_wait_s: float = 1.0):
        self.key_expr = key_expr
        self._queue: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=capacity)
        self._full_wait_s = full_wait_s
        self._drop_lock = threading.Lock()
        self._dropped = 0
        self._subscriber = subscribe(session, key_expr, self._on_message)

    def _on_message(self, key: str, payload: bytes) -> None:
        try:
            self._queue.put((key, payload), timeout=self._full_wait_s)
        except queue.Full:
            with self._drop_lock:
                self._dropped += 1
                first = self._dropped == 1
            if first:
                logger.warning("inbox for %s full for %.1f s: dropping (first drop on %s); consumer too slow",
                               self.key_expr, self._full_wait_s, key)

    def get(self, timeout: float | None = None) -> tuple[str, bytes] | None:
        """The next (key, payload), waiting up to ``timeout`` s (None: forever); None on timeout."""
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def drain(self, max_items: int | None = None) -> list[tuple[str, bytes]]:
        """Everything queued right now (at most ``max_items``), without waiting."""
        items: list[tuple[str, bytes]] = []
        while max_items is None or len(items) < max_items:
            try:
                items.append(self._queue.get_nowait())
            except queue.Empty:
                break
        return items

    def qsize(self) -> int:
        """Messages waiting (approximate, as for any concurrent queue)."""
        return self._queue.qsize()

    @property
    def dropped(self) -> int:
        """Messages dropped because the queue stayed full."""
        return self._dropped

    def close(self) -> None:
        """Stop receiving; what is queued stays readable."""
        self._subscriber.undeclare()

    def __enter__(self) -> "Inbox":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def declare_alive(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare a liveliness token on ``key`` (e.g. ``keys.alive_key``).

    Keep the returned token referenced: dropping it undeclares it at once (unlike callback
    subscribers, which live on in the background). It vanishes when the session closes or dies.
    """
    return session.liveliness().declare_token(key)


def watch_alive(session: zenoh.Session, pattern: str, on_change: OnAliveChange) -> zenoh.Subscriber:
    """Call ``on_change(key, alive)`` when a token matching ``pattern`` appears or disappears.

    Tokens that already exist are reported at once (liveliness history), so a late watcher sees
    who is up. Runs on Zenoh's callback thread: keep it quick.
    """

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            on_change(key, sample.kind == zenoh.SampleKind.PUT)
        except Exception:
            logger.exception("liveliness callback for %s failed on %s", pattern, key)

    return session.liveliness().declare_subscriber(pattern, on_sample, history=True)


class LatestValue:
    """Publishes payloads on one key and answers queries on it with the latest one.

    A late-joining actor calls :func:`fetch_latest` and has the current weights at once instead
    of waiting for the next publication. A plain queryable is used rather than
    ``zenoh.ext.AdvancedPublisher``'s cache because the latter is marked unstable in 1.10.
    """

    def __init__(self, session: zenoh.Session, key: str):
        self.key = key
        self._lock = threading.Lock()
        self._latest: bytes | None = None
        self._publisher = data_publisher(session, key)
        self._queryable = session.declare_queryable(key, self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        with self._lock:
            latest = self._latest
        with query:
            if latest is not None:
                query.reply(self.key, latest)

    def put(self, payload: bytes) -> None:
        """Remember ``payload`` as the latest value, then publish it."""
        with self._lock:
            self._latest = bytes(payload)
        self._publisher.put(payload)

    def close(self) -> None:
        """Stop publishing and answering queries."""
        self._queryable.undeclare()
        self._publisher.undeclare()

    def __enter__(self) -> "LatestValue":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def fetch_latest(session: zenoh.Session, key: str, timeout: float) -> bytes | None:
    """The latest payload a :class:`LatestValue` serves on ``key``, or None within ``timeout`` s.

    Waits for a queryable to match first: right after a session opens, routes are still being
    exchanged and an immediate query would find nobody. Subscribe to ``key`` before calling this
    so nothing published in between is missed (then de-duplicate by version).
    """
    deadline = time.monotonic() + timeout
    querier = session.declare_querier(key)
    try:
        if not _wait_matching(querier, timeout):
            return None
    finally:
        querier.undeclare()
    remaining = max(deadline - time.monotonic(), 0.01)
    for reply in session.get(key, timeout=remaining):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
    return None


class ZenohTransport:
    """The transport port (`services.protocol.transport`) on a Zenoh session."""

    def __init__(self, session: zenoh.Session):
        self.session = session

    def publisher(self, key: str) -> zenoh.Publisher:
        return data_publisher(self.session, key)

    def subscribe(self, key_expr: str, on_message: OnMessage) -> zenoh.Subscriber:
        return subscribe(self.session, key_expr, on_message)

    def declare_alive(self, key: str) -> zenoh.LivelinessToken:
        return declare_alive(self.session, key)

    def watch_alive(self, pattern: str, on_change: OnAliveChange) -> zenoh.Subscriber:
        return watch_alive(self.session, pattern, on_change)

    def serve_latest(self, key: str) -> LatestValue:
        return LatestValue(self.session, key)

    def fetch_latest(self, key: str, timeout: float) -> bytes | None:
        return fetch_latest(self.session, key, timeout)


def run_router(listen: list[str], config_file: str | None = None, *, stop: threading.Event | None = None) -> None:
    """Run a Zenoh router in this process until SIGINT/SIGTERM (or ``stop`` is set).

    Signal handlers can only be installed from the main thread; elsewhere pass ``stop``.
    """
    cfg = BusConfig(mode="router", config_file=config_file, **({"listen": listen} if listen else {}))
    stop = stop or threading.Event()
    session = open_session(cfg)
    restore = stop_on_signals(stop.set)
    logger.info("zenoh router %s listening on %s", session.zid(), listen)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        restore()
        session.close()
        logger.info("zenoh router stopped")
