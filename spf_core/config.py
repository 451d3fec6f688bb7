"""Every hyperparameter of an spf run, as typed pydantic models with the paper's defaults.

One model per concern; `RunConfig` composes them. Defaults are the paper's (Table 3 of
SPF, NeurIPS 2023, and the original SAC / PPO papers). Presets are data: `PRESETS` maps a preset
name to per-task overrides that `make_config` merges onto the defaults, so `paper` and `small`
share every code path.

Unknown fields are errors (`extra="forbid"`), so a typo in a config file fails at start with the
field named, instead of silently training with a default.
"""
from __future__ import annotations

import copy
from typing import Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, model_validator

from .families import FAMILIES, family

AuxKind = Literal["raw", "ofe", "spf", "sta1", "stan", "rew1", "rewft"]
Algo = Literal[tuple(FAMILIES)]  # type: ignore[valid-type]  # the registry's names
Preset = Literal["paper", "cpu", "small"]
Ablation = Literal["notarg", "nofreqloss", "noproj", "mlp", "mlp-cat", "mse"]
"""The paper's ablations, and spf's scale-identifying `mse` distance (each a named bundle of switches,
`ABLATIONS`); the DenseNet block and the cosine are the defaults."""
AUX_KINDS: tuple[str, ...] = get_args(AuxKind)


def choices(what: str, literal: Any) -> str:
    """A help text listing a Literal type's values: ``choices("Sizes", Preset)`` -> 'Sizes: paper, small.'"""
    return f"{what}: {', '.join(get_args(literal))}."


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class EncoderConfig(Strict):
    """The state encoder phi_s and state-action encoder phi_sa (OFENet's MLP-DenseNet)."""

    block: Literal["densenet", "mlp", "mlp-cat"] = Field(
        "densenet", description="Layer block: densenet concatenates every layer's input and "
        "output; mlp is a plain MLP; mlp-cat concatenates the MLP output with the raw input.")
    layers: int = Field(8, ge=1, description="Layers per encoder (paper: 8 or 6, per task).")
    units: int = Field(30, ge=1, description="Units added per layer (paper: 30 or 40, per task).")
    norm: Literal["batch", "layer", "none"] = Field(
        "batch", description="Normalisation in every module: batch for SAC, layer for PPO.")


class AuxConfig(Strict):
    """The auxiliary representation task and its prediction networks."""

    kind: AuxKind = Field("spf", description=f"Auxiliary task: {', '.join(get_args(AuxKind))} (raw: no encoder).")
    L: int = Field(128, ge=4, description="Points sampled over one DTFT period; K = L//2+1 rows predicted.")
    gamma: float = Field(0.99, gt=0.0, lt=1.0, description="Discount of the predicted state sequence.")
    predictor_units: int = Field(1024, ge=1, description="Hidden units of the predictor F.")
    projection_units: int = Field(512, ge=1, description="Hidden units of the projection psi.")
    projection_dim: int = Field(512, ge=1, description="Output size of psi (and of Projection2).")
    projection2_units: int = Field(512, ge=1, description="Hidden units of Projection2 (online only).")
    edge_rows: int = Field(15, ge=0, description="freqloss: lowest and highest rows compared raw, not projected.")
    n_future: int = Field(3, ge=1, description="StaN: number of future states predicted (paper: 2, 3, 5).")
    lr: float = Field(3e-4, gt=0.0, description="Adam learning rate of the auxiliary networks.")
    batch_size: int = Field(256, ge=1, description="Minibatch of one auxiliary update.")
    tau: float = Field(0.01, gt=0.0, le=1.0, description="EMA coefficient of the target networks.")
    target_interval: int = Field(1000, ge=1, description="Apply the target EMA every this many aux updates.")
    target_networks: bool = Field(True, description="False = ablation notarg: the TD target comes from the online "
                                                     "networks, with gradients.")
    freqloss: bool = Field(True, description="False = ablation nofreqloss: project all rows, no raw low/high terms.")
    projection: bool = Field(True, description="False = ablation noproj: cosine of the raw predictions, no psi.")
    distance: Literal["cosine", "mse"] = Field(
        "cosine", description="How the SPF prediction is compared with its TD target on raw rows: cosine "
        "(the paper's) is blind to scale; mse (squared error over the target's mean square) identifies "
        "it, and with a projection also regresses the projected rows raw.")
    ofe_target_dims: int | None = Field(
        None, ge=1, description="OFE predicts the first this many state dims (OFENet: Ant 27, Humanoid 292); "
        "None = all.")

    @model_validator(mode="after")
    def _edge_rows_fit(self) -> "AuxConfig":
        K = self.L // 2 + 1
        if self.kind in ("spf", "rewft") and self.freqloss and self.projection and 2 * self.edge_rows >= K:
            raise ValueError(f"aux.edge_rows={self.edge_rows} leaves no middle rows for K={K} (L={self.L}); "
                             f"use edge_rows < {(K + 1) // 2}")
        return self


class OffPolicyConfig(Strict):
    """What the replay-based actor-critics share: networks, learning rates, discount, targets, pace."""

    hidden: list[int] = Field([256, 256], description="Hidden layers of the actor and of each critic.")
    actor_lr: float = Field(3e-4, gt=0.0, description="Adam learning rate of the actor.")
    critic_lr: float = Field(3e-4, gt=0.0, description="Adam learning rate of the critics.")
    gamma: float = Field(0.99, gt=0.0, lt=1.0, description="Reward discount.")
    tau: float = Field(0.005, gt=0.0, le=1.0, description="Polyak coefficient of the target networks, every update.")
    batch_size: int = Field(256, ge=1, description="Minibatch of one RL update (paper: 256).")
    utd: float = Field(1.0, gt=0.0, description="Updates per env step (the paper's 1:1).")


class SACConfig(OffPolicyConfig):
    """Soft actor-critic: twin Q, learned temperature (Haarnoja et al. 2018b)."""

    alpha_lr: float = Field(3e-4, gt=0.0, description="Adam learning rate of the log temperature.")
    init_alpha: float = Field(1.0, gt=0.0, description="Initial temperature.")


class TD3Config(OffPolicyConfig):
    """Twin delayed DDPG (Fujimoto et al. 2018), the OFENet paper's other off-policy learner; its defaults."""

    policy_noise: float = Field(0.2, ge=0.0, description="Std of the target policy's smoothing noise.")
    noise_clip: float = Field(0.5, ge=0.0, description="The smoothing noise is clipped to +-this.")
    policy_delay: int = Field(2, ge=1, description="One actor and target update every this many critic updates.")
    exploration_noise: float = Field(0.1, ge=0.0, description="Std of the Gaussian noise actors add to actions.")


class PPOConfig(Strict):
    """Clipped PPO with GAE (Schulman et al. 2017)."""

    hidden: list[int] = Field([64, 64], description="Hidden layers of the actor and the critic (tanh).")
    lr: float = Field(3e-4, gt=0.0, description="Adam learning rate of actor and critic.")
    gamma: float = Field(0.99, gt=0.0, lt=1.0, description="Reward discount.")
    gae_lambda: float = Field(0.95, ge=0.0, le=1.0, description="GAE lambda.")
    clip: float = Field(0.2, gt=0.0, description="Ratio clip epsilon.")
    epochs: int = Field(10, ge=1, description="Optimisation epochs per rollout.")
    minibatch: int = Field(64, ge=1, description="Minibatch size of one PPO gradient step.")
    rollout_steps: int = Field(4000, ge=1, description="Env steps per PPO epoch (the paper's 4,000).")
    ent_coef: float = Field(0.0, ge=0.0, description="Entropy bonus coefficient.")
    vf_coef: float = Field(0.5, ge=0.0, description="Value loss coefficient.")
    max_grad_norm: float = Field(0.5, gt=0.0, description="Gradient norm clip.")
    aux_interval: int = Field(5, ge=1, description="K2: this many aux updates every K2 env steps.")
    obs_norm: bool = Field(True, description="Normalise observations with running statistics (kept in checkpoints).")
    max_policy_lag: int = Field(1, ge=0, description="Distributed: drop batches collected with weights more than "
                                                     "this many PPO updates old.")


class TrainConfig(Strict):
    """The training protocol shared by every variant."""

    env_id: str = Field("HalfCheetah-v5", description="gymnasium environment id.")
    total_steps: int = Field(1_000_000, ge=1, description="Env steps of the whole run (all actors together).")
    warmup_steps: int = Field(10_000, ge=0,
                              description="Uniform-random-policy steps before learning (SAC 10k, PPO 4k).")
    pretrain_updates: int = Field(10_000, ge=0, description="Encoder pre-training updates on the warm-up samples.")
    replay_size: int = Field(100_000, ge=1,
                             description="Replay capacity in transitions (paper 1e5; authors' code 1e6).")
    eval_interval: int = Field(5_000, ge=1, description="Evaluate the deterministic policy every this many env steps.")
    eval_episodes: int = Field(10, ge=1, description="Episodes per evaluation.")
    seed: int = Field(0, description="Run seed; actor k uses seed + 1 + k, evaluation seed + 10_000 + i "
                                     "(analysis.EVAL_SEED_OFFSET).")
    device: str = Field("auto", description="torch device: auto (cuda when present), cpu, cuda, cuda:1 ...")
    torch_threads: int = Field(0, ge=0, description="torch intra-op threads of the learner; 0 = every core this "
                                                    "process may use (its affinity).")
    precision: Literal["fp32", "bf16"] = Field("fp32", description="Updates in fp32, or bf16 autocast with fp32 "
                                                                   "master weights, optimiser state, TD targets and "
                                                                   "losses.")
    compile: bool = Field(False, description="Compile the aux and SAC update steps with torch.compile (eager, with "
                                             "a warning, where unavailable).")
    compile_scope: Literal["step", "losses"] = Field(
        "step", description="What train.compile compiles: step = SAC's whole update (aux and SAC losses, "
        "gradients, Adam steps, Polyak) as one graph (spf_core/fused_step.py); losses = the aux loss and SAC's "
        "critic and actor losses, each its own graph, optimiser steps eager. PPO compiles its aux loss and TD3 "
        "its losses either way.")


class RunConfig(Strict):
    """One run: an algorithm, a representation, and the protocol."""

    algo: Algo = Field("sac", description=f"RL algorithm: {' or '.join(get_args(Algo))}.")
    preset: Preset = Field("paper", description="Preset this config was built from (informational).")
    train: TrainConfig = Field(default_factory=TrainConfig)
    encoder: EncoderConfig = Field(default_factory=EncoderConfig)
    aux: AuxConfig = Field(default_factory=AuxConfig)
    sac: SACConfig = Field(default_factory=SACConfig)
    ppo: PPOConfig = Field(default_factory=PPOConfig)
    td3: TD3Config = Field(default_factory=TD3Config)

    @classmethod
    def recorded(cls, resolved: dict[str, Any]) -> "RunConfig":
        """A resolved config as a recording or checkpoint holds it, read as the run ran: a run recorded before
        `train.compile_scope` existed compiled the losses."""
        train = resolved.get("train")
        if isinstance(train, dict) and "compile_scope" not in train:
            resolved = {**resolved, "train": {**train, "compile_scope": "losses"}}
        return cls.model_validate(resolved)

    @property
    def rl(self) -> OffPolicyConfig | PPOConfig:
        """The section of the run's algorithm (``cfg.sac`` for SAC, ...)."""
        return getattr(self, self.algo)

    @property
    def utd(self) -> float:
        """Off-policy updates per env step (an on-policy run's pace is its rollout, not this)."""
        return getattr(self.rl, "utd", 1.0)


# Per-task encoder sizes (paper Table: layers x units) and PPO's K2.
_TASKS: dict[str, dict[str, Any]] = {
    "HalfCheetah": {"encoder": {"layers": 8, "units": 30}, "ppo": {"aux_interval": 5}},
    "Walker2d": {"encoder": {"layers": 6, "units": 40}, "ppo": {"aux_interval": 2}},
    "Hopper": {"encoder": {"layers": 6, "units": 40}, "ppo": {"aux_interval": 150}},
    "Ant": {"encoder": {"layers": 6, "units": 40}, "ppo": {"aux_interval": 150}, "aux": {"ofe_target_dims": 27}},
    "Swimmer": {"encoder": {"layers": 6, "units": 40}, "ppo": {"aux_interval": 200}},
    "Humanoid": {"encoder": {"layers": 8, "units": 40}, "ppo": {"aux_interval": 1}, "aux": {"ofe_target_dims": 292}},
}
_CHEAP_TASK = {"encoder": {"layers": 6, "units": 40}, "ppo": {"aux_interval": 5}}

# Protocol differences between the algorithms (paper Table 3), applied by every preset.
_BY_ALGO: dict[str, dict[str, Any]] = {name: f.protocol for name, f in FAMILIES.items()}

# A CPU-sized SPF for demos and tests: same code paths, narrower networks, shorter protocol.
_SMALL: dict[str, Any] = {
    "encoder": {"layers": 2, "units": 16},
    "aux": {"L": 32, "predictor_units": 128, "projection_units": 64, "projection_dim": 64,
            "projection2_units": 64, "edge_rows": 4, "target_interval": 100, "tau": 0.05},
    "sac": {"hidden": [64, 64], "actor_lr": 1e-3, "critic_lr": 1e-3, "alpha_lr": 1e-3},
    "td3": {"hidden": [64, 64], "actor_lr": 1e-3, "critic_lr": 1e-3},
    "ppo": {"rollout_steps": 2048},
    "train": {"warmup_steps": 1_000, "pretrain_updates": 200, "eval_interval": 2_000,
              "eval_episodes": 5, "total_steps": 20_000},
}

# Between small and paper, for 0.2M-step comparisons on a 2-core CPU: the paper's protocol and
# encoders, SAC networks and target schedule; the SPF heads at L = 64 (K = 33 rows, the 15/65
# edge share kept as 8/33) and a quarter of the paper's predictor and projection widths, which
# are the FLOP-dominant part (the paper preset runs about 8 aux updates/s on one core).
_CPU: dict[str, Any] = {
    "aux": {"L": 64, "predictor_units": 256, "projection_units": 128, "projection_dim": 128,
            "projection2_units": 128, "edge_rows": 8},
    "train": {"eval_interval": 10_000, "eval_episodes": 5},
}

PRESETS: dict[str, dict[str, Any]] = {"paper": {}, "cpu": _CPU, "small": _SMALL}
assert tuple(PRESETS) == get_args(Preset)

# Ablations of the paper are named bundles of switches, not code paths.
ABLATIONS: dict[str, dict[str, Any]] = {
    "notarg": {"aux": {"target_networks": False}},
    "nofreqloss": {"aux": {"freqloss": False}},
    "noproj": {"aux": {"projection": False}},
    "mlp": {"encoder": {"block": "mlp"}},
    "mlp-cat": {"encoder": {"block": "mlp-cat"}},
    "mse": {"aux": {"distance": "mse"}},
}
assert tuple(ABLATIONS) == get_args(Ablation)


def deep_merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Return `base` with `override` merged in, recursing into nested dicts."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def task_family(env_id: str) -> str:
    """'HalfCheetah-v5' -> 'HalfCheetah' (and 'my_pkg.envs:Reach-v0' -> 'Reach')."""
    return env_id.rpartition(":")[2].split("-")[0]


def make_config(env_id: str = "HalfCheetah-v5", algo: str = "sac", aux: str = "spf",
                preset: str = "paper", ablations: tuple[str, ...] | list[str] = (),
                overrides: dict[str, Any] | None = None) -> RunConfig:
    """Build a validated RunConfig: defaults <- algo protocol <- task sizes <- preset <- ablations <- overrides."""
    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r} is unknown; choose one of {sorted(PRESETS)}")
    family(algo)  # a ValueError naming the known ones
    layers: dict[str, Any] = {"algo": algo, "preset": preset, "train": {"env_id": env_id}, "aux": {"kind": aux}}
    layers = deep_merge(layers, _BY_ALGO[algo])
    layers = deep_merge(layers, _TASKS.get(task_family(env_id), _CHEAP_TASK))
    layers = deep_merge(layers, PRESETS[preset])
    for name in ablations:
        if name not in ABLATIONS:
            raise ValueError(f"ablation {name!r} (--ablation) is unknown; choose from {', '.join(sorted(ABLATIONS))}")
        layers = deep_merge(layers, ABLATIONS[name])
    layers = deep_merge(layers, overrides or {})
    return RunConfig.model_validate(layers)


def parse_override(text: str) -> dict[str, Any]:
    """'sac.hidden=[128,128]' -> {'sac': {'hidden': [128, 128]}}; values are parsed as JSON when they can be."""
    import json

    if "=" not in text:
        raise ValueError(f"--set {text!r} must look like section.field=value, e.g. --set sac.batch_size=128")
    path, raw = text.split("=", 1)
    try:
        value: Any = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    out: dict[str, Any] = {}
    node = out
    parts = path.strip().split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return out
