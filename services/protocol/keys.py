"""The spf key space: every key expression, the ids in it and the roles that hold liveliness tokens.

Nobody else formats a key, so senders, receivers and the router's access-control rules
(``any_run_key``) cannot drift apart: a key built here is one ``parse_key`` accepts. One run is one
prefix, ``spf/<run>``; ids become key chunks, so they are kept clear of Zenoh's wildcards and
separators. ``docs/wire.md`` lists every key with its direction and message.
"""

from __future__ import annotations

import re

from .errors import WireError

KEY_ROOT = "spf"
MAX_ID_LEN = 64
ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,%d}\Z" % MAX_ID_LEN)

# The streams of a run, the key's third chunk: per-sender ones end in the sender's id. The codec's registry
# gives each of these streams its message type; liveliness tokens carry no message.
STREAMS_WITH_ID = ("transitions", "credits", "episodes", "metrics")
STREAMS_WITHOUT_ID = ("weights", "eval", "control", "trace", "config")
ALIVE_STREAM = "alive"


def validate_id(value: str, what: str = "id") -> str:
    """Return ``value`` if it is a valid run/actor/service/role name, else raise ValueError.

    Names become key-expression chunks, so only letters, digits, '-' and '_' are allowed: that
    keeps them clear of Zenoh's wildcards ('*', '**', '$*') and separators ('/').
    """
    if not isinstance(value, str) or not ID_PATTERN.match(value):
        raise ValueError(
            f"invalid {what} {value!r}: use 1-{MAX_ID_LEN} letters, digits, '-' or '_' "
            f"(for example 'run-1', 'actor_0')"
        )
    return value


def run_prefix(run: str) -> str:
    """``spf/<run>``: the prefix of every key of one run."""
    return f"{KEY_ROOT}/{validate_id(run, 'run')}"


def run_wildcard(run: str) -> str:
    """``spf/<run>/**``: every key of one run (what the recorder subscribes to)."""
    return f"{run_prefix(run)}/**"


def in_run(key: str, run: str) -> bool:
    """Whether ``key`` lies in run ``run``'s key space: its run chunk is ``run`` itself.

    A subscriber on ``spf/<run>/**`` is also handed puts on keys that merely intersect it, such as
    ``spf/*/control`` or ``spf/**`` (another run's sender, or anyone on a shared router): those are
    not this run's.
    """
    parts = str(key).split("/")
    return len(parts) >= 3 and parts[0] == KEY_ROOT and parts[1] == run


def transitions_key(run: str, actor: str) -> str:
    """``spf/<run>/transitions/<actor>``: one actor's transition batches (SAC) or rollouts (PPO)."""
    return f"{run_prefix(run)}/transitions/{validate_id(actor, 'actor')}"


def transitions_wildcard(run: str) -> str:
    """``spf/<run>/transitions/*``: the transition batches of every actor."""
    return f"{run_prefix(run)}/transitions/*"


def weights_key(run: str) -> str:
    """``spf/<run>/weights``: the learner's versioned policy weights."""
    return f"{run_prefix(run)}/weights"


def credits_key(run: str, actor: str) -> str:
    """``spf/<run>/credits/<actor>``: the learner's flow-control grants for one actor."""
    return f"{run_prefix(run)}/credits/{validate_id(actor, 'actor')}"


def credits_wildcard(run: str) -> str:
    """``spf/<run>/credits/*``: every actor's grants (a test's view of the learner's decisions)."""
    return f"{run_prefix(run)}/credits/*"


def episodes_key(run: str, actor: str) -> str:
    """``spf/<run>/episodes/<actor>``: one actor's finished episodes."""
    return f"{run_prefix(run)}/episodes/{validate_id(actor, 'actor')}"


def episodes_wildcard(run: str) -> str:
    """``spf/<run>/episodes/*``: the finished episodes of every actor."""
    return f"{run_prefix(run)}/episodes/*"


def metrics_key(run: str, service: str) -> str:
    """``spf/<run>/metrics/<service>``: one service's scalar metrics."""
    return f"{run_prefix(run)}/metrics/{validate_id(service, 'service')}"


def metrics_wildcard(run: str) -> str:
    """``spf/<run>/metrics/*``: the metrics of every service."""
    return f"{run_prefix(run)}/metrics/*"


def eval_key(run: str) -> str:
    """``spf/<run>/eval``: deterministic-policy evaluation results."""
    return f"{run_prefix(run)}/eval"


def control_key(run: str) -> str:
    """``spf/<run>/control``: run-wide commands (stop)."""
    return f"{run_prefix(run)}/control"


def trace_key(run: str) -> str:
    """``spf/<run>/trace``: the learner's training trace, for exact offline reproduction."""
    return f"{run_prefix(run)}/trace"


def config_key(run: str) -> str:
    """``spf/<run>/config``: the learner's resolved run config (a queryable serves it to late joiners)."""
    return f"{run_prefix(run)}/config"


def alive_key(run: str, role: str, id: str) -> str:
    """``spf/<run>/alive/<role>/<id>``: the liveliness token of one service."""
    return f"{run_prefix(run)}/alive/{validate_id(role, 'role')}/{validate_id(id, 'id')}"


# Who holds a liveliness token, as (role, id): one learner, one recorder and one TensorBoard writer per run;
# actors as ("actor", <stream id>).
LEARNER_SERVICE = "learner"  # the learner as a service: its metrics key, its headers' sender, its login, its log
RECORDER_SERVICE = "recorder"
LEARNER = ("learner", LEARNER_SERVICE)
RECORDER = (RECORDER_SERVICE, "0")
TENSORBOARD_WRITER = ("tensorboard", "0")
ACTOR_ROLE = "actor"
ACTOR_SERVICE_PREFIX = "actor-"


def actor_service(actor_id: str) -> str:
    """``actor-<id>``: an actor as a service (its metrics key, its log file, its login)."""
    return ACTOR_SERVICE_PREFIX + validate_id(actor_id, "actor id")


def actor_of_service(name: str) -> str | None:
    """The actor id of a service name ``actor-<id>`` (None for any other service)."""
    return name.removeprefix(ACTOR_SERVICE_PREFIX) if name.startswith(ACTOR_SERVICE_PREFIX) else None


def alive_wildcard(run: str, role: str | None = None) -> str:
    """``spf/<run>/alive/**`` (every service) or ``spf/<run>/alive/<role>/*`` (one role)."""
    if role is None:
        return f"{run_prefix(run)}/alive/**"
    return f"{run_prefix(run)}/alive/{validate_id(role, 'role')}/*"


def any_run_key(stream: str, *ids: str) -> str:
    """``spf/*/<stream>[/<id>...]``: a stream's key in every run, for access-control rules; an id may be ``*``."""
    if stream not in STREAMS_WITH_ID + STREAMS_WITHOUT_ID + (ALIVE_STREAM,):
        raise ValueError(f"unknown stream {stream!r}")
    return "/".join([KEY_ROOT, "*", stream, *(i if i == "*" else validate_id(i) for i in ids)])


def parse_key(key: str) -> tuple[str, str, str | None]:
    """Split a concrete spf key into ``(run, stream, id_or_None)``.

    The id is the actor or service for per-sender streams, None for ``weights``/``eval``/
    ``control``, and ``"<role>/<id>"`` for ``alive``. Raises :class:`WireError` of kind ``key`` for
    anything else, wildcard chunks (``*``, ``**``, ``$*``: Zenoh delivers a put on such a key) included.
    """
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != KEY_ROOT:
        raise WireError("key", f"not an spf key: {key!r:.120} (expected {KEY_ROOT}/<run>/<stream>[/<id>])")
    run, stream, rest = parts[1], parts[2], parts[3:]
    try:
        validate_id(run, "run")
        if stream in STREAMS_WITHOUT_ID and not rest:
            return run, stream, None
        if stream in STREAMS_WITH_ID and len(rest) == 1:
            return run, stream, validate_id(rest[0], "id")
        if stream == ALIVE_STREAM and len(rest) == 2:
            return run, stream, f"{validate_id(rest[0], 'role')}/{validate_id(rest[1], 'id')}"
    except ValueError as error:
        raise WireError("key", f"key {key!r:.120}: {error}") from None
    raise WireError("key", f"not an spf key: {key!r:.120} (unknown stream {stream!r:.40} or wrong number of parts)")


def alive_id(key: str, role: str) -> str:
    """The id of the liveliness token ``spf/<run>/alive/<role>/<id>``; WireError(``key``) for any other key."""
    _, stream, who = parse_key(key)
    if stream != ALIVE_STREAM or who.split("/", 1)[0] != role:
        raise WireError("key", f"{key!r:.120} is not a liveliness token of role {role!r}")
    return who.split("/", 1)[1]


def sender_of_key(key: str) -> str:
    """The id a key names (``<actor>``, ``<role>/<id>``), for counting refusals: for a key that does not
    parse, its chunks after the stream as they are (at most MAX_ID_LEN characters); ``?`` if none."""
    try:
        return parse_key(key)[2] or "?"
    except WireError:
        return "/".join(str(key).split("/")[3:])[:MAX_ID_LEN] or "?"
