"""Algorithm families: the one place that says which RL algorithms exist and what sets each apart.

A family (Acme's builder, SB3's algorithm class) is named by the config's `algo` and supplies:

    agent        the `Agent` subclass (networks, updates, its actor head, its observation normaliser),
                 named as gymnasium names an env's entry point, so this registry imports no torch and
                 the wire, the ledger and the config can read it
    on_policy    False: learns from replay at an update-to-data ratio (the schedule's `RlUpdates`, credit
                 paced by the updates done, weights published every `weights_every` updates).
                 True: learns from rollouts of its current weights (actors send behaviour log-probs, the
                 schedule collects a rollout per update, credit is granted per epoch, new weights go out
                 after every update and a grant is spent only with them)
    protocol     the config layers its runs start from (paper Table 3), under every preset

The trace names an off-policy family's updates by the family's name (``["sac", n]``, ``["td3", n]``) and a
rollout update ``["ppo", batches]``. A new algorithm is one module with its `Agent` subclass plus a line below
(and its config section in `config.RunConfig`); nothing else asks which algorithm it runs.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Family:
    name: str
    entry_point: str  # "module:Class" of its Agent subclass
    on_policy: bool
    protocol: dict[str, Any] = field(default_factory=dict)

    def agent_class(self) -> type:
        module, _, name = self.entry_point.partition(":")
        return getattr(importlib.import_module(module), name)


_REPLAY = {"encoder": {"norm": "batch"}, "train": {"warmup_steps": 10_000, "pretrain_updates": 10_000}}

FAMILIES: dict[str, Family] = {f.name: f for f in (
    Family("sac", "spf_core.agent:SacAgent", on_policy=False, protocol=_REPLAY),
    Family("ppo", "spf_core.agent:PpoAgent", on_policy=True,
           protocol={"encoder": {"norm": "layer"}, "train": {"warmup_steps": 4_000, "pretrain_updates": 10_000}}),
    Family("td3", "spf_core.td3:Td3Agent", on_policy=False, protocol=_REPLAY),
)}


def family(algo: str) -> Family:
    """The family the config's `algo` names (ValueError naming the known ones otherwise)."""
    try:
        return FAMILIES[algo]
    except KeyError:
        raise ValueError(f"algo={algo!r} is unknown; choose one of {', '.join(FAMILIES)}") from None


def trace_op_names() -> tuple[str, ...]:
    """The trace's names of RL updates: one per family."""
    return tuple(FAMILIES)
