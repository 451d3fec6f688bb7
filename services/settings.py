"""One configuration for every service: a file, then `SPF_*` environment variables, then flags.

    spf learner --config run.toml --steps 50000        # flags win over env vars over the file
    SPF_RUN_ID=cheetah SPF_BUS__CONNECT='["tcp/router:7447"]' spf actor

Nested fields use `__` in environment variables (`SPF_AGENT__PRESET=small`,
`SPF_LEARNER__WEIGHTS_EVERY=50`); lists and dicts are JSON. A config file is TOML or JSON
with the same field names. Every model forbids unknown fields, so a typo fails at start with
the field named. The algorithmic config is a *recipe* (`AgentRecipe`: task, algo, aux, preset,
ablations, overrides) resolved by `spf_core.config.make_config`, so learner and actors started
from the same recipe build networks of the same shapes.
"""
from __future__ import annotations

import difflib
import json
import os
import socket
import zlib
from pathlib import Path
from typing import Any, Optional

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from spf_core.config import Ablation, Algo, AuxKind, Preset, RunConfig, choices, deep_merge, make_config

from services.protocol.bus import BusConfig
from services.protocol.keys import actor_of_service


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class AgentRecipe(Section):
    """What to train; resolved by spf_core.config.make_config."""

    env: str = Field("HalfCheetah-v5", description="gymnasium task id.")
    algo: Algo = Field("sac", description=choices("RL algorithm", Algo))
    aux: AuxKind = Field("spf", description=choices("Auxiliary task", AuxKind))
    preset: Preset = Field("small", description=choices("Sizes", Preset))
    ablations: list[Ablation] = Field(default_factory=list, description=choices("Paper ablations", Ablation))
    steps: Optional[int] = Field(None, ge=1,
                                 description="Total env steps of the run (all actors); default: the preset's.")
    seed: int = Field(0, description="Run seed; actor k uses seed + 1 + k (a hashed offset for a non-numeric id).")
    device: str = Field("auto", description="Learner torch device: auto, cpu, cuda, cuda:N.")
    overrides: dict[str, Any] = Field(default_factory=dict, description="Nested overrides of any RunConfig field.")
    variant_fields: list[str] = Field(default_factory=list, description="RunConfig fields (section.field) that name "
                                      "this run's variant beside algo, aux and ablations (spf sweep --grid).")

    def resolve(self) -> RunConfig:
        over = deep_merge({"train": {"seed": self.seed, "device": self.device}}, self.overrides)
        if self.steps is not None:
            over = deep_merge(over, {"train": {"total_steps": self.steps}})
        return make_config(self.env, self.algo, self.aux, self.preset, tuple(self.ablations), over)


class LearnerSettings(Section):
    """The learner process."""

    weights_every: int = Field(50, ge=1, description="Publish policy weights every this many RL updates.")
    checkpoint_every: int = Field(5000, ge=1, description="Checkpoint every this many RL updates (and at shutdown).")
    checkpoint_dir: str = Field("runs/checkpoints",
                                description="Checkpoints go to <checkpoint_dir>/<run_id>/latest.pt.")
    keep_checkpoints: int = Field(0, ge=0, description="Also keep the newest N checkpoints as step-<env steps>.pt "
                                                       "beside latest.pt (the agent without the replay buffer; "
                                                       "0: none).")
    keep_best: bool = Field(True, description="Also write best.pt: the agent of the best evaluation so far by mean "
                                              "return (no replay buffer).")
    checkpoint_per_run: bool = Field(True, description="Off: checkpoints go to <checkpoint_dir>/latest.pt "
                                                       "(spf up: runs/<run>/checkpoints/).")
    resume: bool = Field(False, description="Continue from the latest checkpoint of this run id.")
    free_running: bool = Field(False, description="SAC: update as fast as possible instead of the paper's "
                                                  "update-to-data ratio.")
    credit_window: int = Field(256, ge=1, description="Env steps actors may run ahead of the learner's updates, per "
                                                      "env stream (an actor with K envs runs K windows ahead: lower "
                                                      "it for many envs).")
    first_grant: int = Field(64, ge=1, description="The most env steps a new actor id is granted before it "
                                                   "delivered a batch.")
    lease_s: float = Field(10.0, gt=0, description="A grant unused this long without an accepted batch lapses "
                                                   "(re-granted to others).")
    metrics_interval_s: float = Field(1.0, gt=0, description="Seconds between metrics messages.")
    max_updates_per_poll: int = Field(16, ge=1, description="Updates between two looks at the inbox "
                                                            "(keeps ingestion live).")
    obs_bound: float = Field(1e4, gt=0, description="Refuse a batch holding an observation entry beyond +-this "
                                                    "(MuJoCo tasks stay within a few hundred).")
    reward_bound: float = Field(1e4, gt=0, description="Refuse a batch holding a reward beyond +-this "
                                                       "(MuJoCo tasks give at most tens per step).")
    max_nonfinite_skips: int = Field(100, ge=1, description="After this many consecutive updates skipped as "
                                                            "non-finite, restore the last checkpoint.")


class ActorSettings(Section):
    """An actor process."""

    id: str = Field("", description="Actor id (letters, digits, - and _); default: the host name.")
    batch: int = Field(64, ge=1, le=4096, description="Transitions per message (per env).")
    envs: int = Field(1, ge=1, le=256, description="Envs this actor steps together, one batched policy forward per "
                                                   "step; each env streams as <id>-<k> (as <id> when 1).")
    first_credit_timeout_s: float = Field(120.0, gt=0,
                                          description="Give up if no learner grants credit within this time.")
    leave_timeout_s: float = Field(5.0, ge=0, description="On a stop, wait at most this long for the learner to count "
                                                       "the last batches sent before leaving.")


class RecorderSettings(Section):
    """The recorder process."""

    log_dir: str = Field("runs/logs", description="MCAP files go to <log_dir>/<run_id>-<start time>.mcap.")


class ServiceConfig(BaseSettings):
    """Shared by `spf learner`, `spf actor`, `spf recorder` and `spf up`."""

    model_config = SettingsConfigDict(env_prefix="SPF_", env_nested_delimiter="__", extra="forbid")

    run_id: str = Field("run0", description="Run id: the key prefix spf/<run_id>/ of every stream.")
    bus: BusConfig = Field(default_factory=BusConfig)
    agent: AgentRecipe = Field(default_factory=AgentRecipe)
    learner: LearnerSettings = Field(default_factory=LearnerSettings)
    actor: ActorSettings = Field(default_factory=ActorSettings)
    recorder: RecorderSettings = Field(default_factory=RecorderSettings)

    @classmethod
    def settings_customise_sources(cls, settings_cls: type[BaseSettings], init_settings: PydanticBaseSettingsSource,
                                   env_settings: PydanticBaseSettingsSource,
                                   dotenv_settings: PydanticBaseSettingsSource,
                                   file_secret_settings: PydanticBaseSettingsSource):
        # Flags (init) over environment variables; the file is merged under both by `load_settings`.
        return init_settings, env_settings

    def recorded(self) -> dict[str, Any]:
        """This config (secrets removed) and the resolved RunConfig (``resolved``), as JSON data: what the
        learner publishes on ``config`` and the recorder writes into the recording's metadata."""
        out = self.model_dump(mode="json", exclude={"bus": {"password"}})
        out["resolved"] = self.agent.resolve().model_dump(mode="json")
        return out

    def actor_id(self) -> str:
        """The actor id: set, else taken from an ``actor-<id>`` login (one identity per actor), else the host name."""
        if not self.actor.id and self.bus.user and (actor := actor_of_service(self.bus.user)):
            return actor
        return self.actor.id or "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname())

    def actor_seed(self, actor_id: str) -> int:
        """run seed + 1 + actor id for numeric ids (spf up uses 0, 1, ...); a stable hash in place of the id
        otherwise."""
        offset = int(actor_id) if actor_id.isdigit() else zlib.crc32(actor_id.encode()) % 100_000
        return self.agent.seed + 1 + offset


class ConfigError(ValueError):
    """A bad configuration value; the message names the field."""


def read_config_file(path: str | os.PathLike) -> dict[str, Any]:
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"config file {path} does not exist")
    text = path.read_text()
    if path.suffix == ".json":
        return json.loads(text)
    import tomllib

    return tomllib.loads(text)


def load_settings(config_file: str | None = None, flags: dict[str, Any] | None = None) -> ServiceConfig:
    """File < env vars < flags, validated; the algorithmic recipe is resolved once to fail early."""
    file_values = read_config_file(config_file) if config_file else {}
    try:
        from_env = ServiceConfig()  # environment only: tells which fields the env set
        env_values = from_env.model_dump(exclude_unset=True)
        merged = deep_merge(deep_merge(file_values, env_values), flags or {})
        cfg = ServiceConfig(**merged)
        cfg.agent.resolve()
    except ValidationError as exc:
        raise ConfigError(plain_config_error(exc)) from exc
    except ValueError as exc:
        raise ConfigError(f"bad configuration: {exc}") from exc
    return cfg


UP_FLAGS = ("env", "algo", "aux", "preset", "steps", "seed", "device")  # agent fields with a flag of their own


def plain_config_error(exc: ValidationError) -> str:
    """One plain sentence per bad value (the field, what is allowed, what was given, how to change it): all a
    user needs, so pydantic's own dump (its types and documentation URLs) is left out."""
    recipe = exc.title == RunConfig.__name__  # raised by the resolved recipe: set through --set / overrides
    model = RunConfig if recipe else ServiceConfig
    sentences = [_plain(error, model, recipe) for error in exc.errors()]
    return "bad configuration: " + "; ".join(sentences)


def _plain(error: dict, model: type[BaseModel], recipe: bool) -> str:
    loc = [str(p) for p in error["loc"]]
    path = ".".join(loc)
    if error["type"] == "extra_forbidden":
        known = _fields_at(model, loc[:-1])
        close = difflib.get_close_matches(loc[-1], known, n=1)
        return f"{path} is not a setting" + (f" (did you mean {'.'.join([*loc[:-1], close[0]])}?)" if close else "")
    sentence = f"{path} {error['msg'].replace('Input should be', 'must be')}, got {error.get('input')!r}"
    if recipe:
        how = f"--set {path}=VALUE"
    elif loc[0] == "agent" and len(loc) == 2 and loc[1] in UP_FLAGS:
        how = f"--{loc[1]} or SPF_AGENT__{loc[1].upper()}"
    elif loc[:2] == ["agent", "ablations"]:  # one of a list the --ablation flag fills
        how = "--ablation or SPF_AGENT__ABLATIONS"
    else:
        how = "SPF_" + "__".join(p.upper() for p in loc)
    return f"{sentence} (change it with {how})"


def _fields_at(model: type[BaseModel], loc: list[str]) -> list[str]:
    """The field names of the nested model at ``loc`` (empty if the path leaves the models)."""
    for name in loc:
        field = model.model_fields.get(name)
        annotation = getattr(field, "annotation", None)
        if not (isinstance(annotation, type) and issubclass(annotation, BaseModel)):
            return []
        model = annotation
    return list(model.model_fields)
