"""The router's access-control list, one identity per service: who may put, subscribe, query, answer.

    spf credentials --actors 4 --out deploy/     # credentials.txt + zenoh-router-auth.json5

Zenoh's ACL cannot bind a key expression to the login (no `${username}`), so every actor id gets
its own user (``actor-<id>``; over TLS, its own certificate of that common name: ``tls.router_config``),
its own rules and its own policy, and may only put on its own keys:
``transitions/<id>``, ``episodes/<id>``, ``metrics/actor-<id>`` and the liveliness token
``alive/actor/<id>`` (with K envs per actor, ``spf credentials --envs-per-actor K``: exactly the K streams
``<id>-0 .. <id>-(K-1)``, so an identity's share is K env streams however many it declares). Only the learner
may put weights, credits, eval, control, trace and config,
and answer weights and config queries; only the recorder may subscribe to everything. What a client
is sent (egress) is what it subscribed to or asked for, so egress is open within ``spf/**``;
everything else is denied. Zenoh allows a message when any subject matching the sender allows it,
so there is no catch-all subject.
"""
from __future__ import annotations

import json
import secrets

from . import keys

MAX_ENVS = 256  # actor.envs' bound
# What names an identity to the router's ACL (a subject's field): its usrpwd login, or under mutual TLS the common
# name of the certificate it presented (`tls.issue` makes it the identity's name).
BY_LOGIN, BY_CERTIFICATE = "usernames", "cert_common_names"
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "declare_queryable", "query", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


def actor_user(actor_id: str) -> str:
    """The login of actor ``actor_id`` (an actor started with only this user takes the id from it)."""
    return keys.actor_service(actor_id)


def users(actor_ids: list[str]) -> list[str]:
    """Every login of a run: the learner, the recorder and one per actor."""
    return [keys.LEARNER_SERVICE, keys.RECORDER_SERVICE, *(actor_user(a) for a in actor_ids)]


def _ingress(rule_id: str, messages: list[str], keys: list[str]) -> dict:
    return {"id": rule_id, "messages": messages, "flows": ["ingress"], "permission": "allow", "key_exprs": keys}


def _identity(name: str, rules: list[dict], matched_by: str) -> tuple[list[dict], dict, dict]:
    """Rules prefixed by ``name``, the subject ``name`` (the login or certificate common name ``name``, as
    ``matched_by`` says) and the policy binding them."""
    for rule in rules:
        rule["id"] = f"{name}-{rule['id']}"
    subject = {"id": name, matched_by: [name]}
    policy = {"id": name, "rules": ["deliver", *(r["id"] for r in rules)], "subjects": [name]}
    return rules, subject, policy


def learner_rules() -> list[dict]:
    k = keys.any_run_key
    return [
        _ingress("put", ["put"], [k("weights"), k("credits", "*"), k("metrics", keys.LEARNER_SERVICE), k("eval"),
                                  k("control"), k("trace"), k("config")]),
        _ingress("subscribe", ["declare_subscriber"], [k("transitions", "*"), k("control")]),
        _ingress("answer", ["declare_queryable", "reply"], [k("weights"), k("config")]),
        _ingress("alive", ["liveliness_token"], [k("alive", *keys.LEARNER)]),
        _ingress("watch", ["declare_liveliness_subscriber", "liveliness_query"], [k("alive", keys.ACTOR_ROLE, "*")]),
    ]


def recorder_rules() -> list[dict]:
    k = keys.any_run_key
    return [
        _ingress("subscribe", ["declare_subscriber"], [f"{keys.KEY_ROOT}/**"]),  # the only one that sees everything
        _ingress("put", ["put"], [k("metrics", "recorder")]),
        _ingress("alive", ["liveliness_token"], [k("alive", keys.RECORDER[0], "*")]),
        _ingress("query", ["query"], [k("config"), k("weights")]),
        # It waits for the others' tokens to go before closing its file, so their last messages are kept.
        _ingress("watch", ["declare_liveliness_subscriber", "liveliness_query"], [f"{keys.KEY_ROOT}/*/alive/**"]),
    ]


def env_streams(actor_id: str, envs: int = 1) -> list[str]:
    """The stream ids an actor stepping ``envs`` envs uses: ``<id>`` for one, ``<id>-0 .. <id>-(K-1)`` for K."""
    return [actor_id] if envs == 1 else [f"{actor_id}-{i}" for i in range(envs)]


def actor_rules(actor_id: str, envs: int = 1) -> list[dict]:
    k = keys.any_run_key

    def own(*stream: str) -> list[str]:
        """The keys of exactly the actor's declared env streams: one identity gets K streams, never more
        (a wildcard such as ``<id>-$*`` would let it declare any number and take the others' credit)."""
        return [k(*stream, s) for s in env_streams(actor_id, envs)]

    return [
        _ingress("put", ["put"], [*own("transitions"), *own("episodes"), k("metrics", keys.actor_service(actor_id))]),
        _ingress("alive", ["liveliness_token"], own("alive", keys.ACTOR_ROLE)),
        _ingress("subscribe", ["declare_subscriber"], [*own("credits"), k("weights"), k("control")]),
        _ingress("query", ["query"], [k("weights")]),
        _ingress("watch", ["declare_liveliness_subscriber", "liveliness_query"], [k("alive", *keys.LEARNER)]),
    ]


def access_control(actor_ids: list[str], envs: int = 1, matched_by: str = BY_LOGIN) -> dict:
    """The ``access_control`` section for the learner, the recorder and these actor ids, each with ``envs`` envs;
    an identity is its login (`BY_LOGIN`) or the common name of its TLS certificate (`BY_CERTIFICATE`)."""
    if matched_by not in (BY_LOGIN, BY_CERTIFICATE):
        raise ValueError(f"an identity is matched by {BY_LOGIN} or {BY_CERTIFICATE}, not {matched_by!r}")
    if not 1 <= envs <= MAX_ENVS:
        raise ValueError(f"envs per actor must be 1..{MAX_ENVS}, got {envs}")
    for a in actor_ids:  # an actor's env streams are <id>-<k>: another id must not look like one of them
        clash = [b for b in actor_ids if b != a and b.startswith(a + "-")]
        if clash:
            raise ValueError(f"actor ids {clash} look like env streams of actor {a!r}; rename one")
    rules = [{"id": "deliver", "messages": list(ALL_MESSAGES), "flows": ["egress"], "permission": "allow",
              "key_exprs": [f"{keys.KEY_ROOT}/**"]}]
    subjects, policies = [], []
    identities = [(keys.LEARNER_SERVICE, learner_rules()), (keys.RECORDER_SERVICE, recorder_rules())]
    identities += [(actor_user(a), actor_rules(a, envs)) for a in actor_ids]
    for name, own in identities:
        own_rules, subject, policy = _identity(name, own, matched_by)
        rules += own_rules
        subjects.append(subject)
        policies.append(policy)
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def router_config(actor_ids: list[str], listen: str = "tcp/0.0.0.0:7447",
                  dictionary_file: str = "deploy/credentials.txt", envs: int = 1) -> str:
    """The whole router config (JSON5): router mode, no multicast, user/password login, the ACL."""
    config = {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": "router", "password": "change-me-router",
                                          "dictionary_file": dictionary_file}}},
        "access_control": access_control(actor_ids, envs),
    }
    header = (
        "/// Zenoh router with user/password login and a per-identity access-control list.\n"
        f"/// Generated by `spf credentials` for actor ids {', '.join(actor_ids)}; "
        "the rules: services/protocol/acl.py;\n"
        "/// and docs/deploy.md (\"Authentication and access control\") for adding an actor identity.\n"
        "/// Users: learner, recorder, and actor-<id> for each actor id (the actor may put only on its own keys).\n"
        "/// `dictionary_file` is relative to the router's working directory (the repo root for `spf router`,\n"
        "/// `/` in the compose container, which mounts the credentials at /deploy/credentials.txt).\n")
    return header + json.dumps(config, indent=2) + "\n"


def credentials(actor_ids: list[str], password: callable = lambda user: secrets.token_urlsafe(18)) -> str:
    """The usrpwd dictionary: ``user:password`` per line for the learner, the recorder and each actor."""
    return "".join(f"{user}:{password(user)}\n" for user in users(actor_ids))
