"""Auxiliary representation tasks behind one small interface.

Each task owns the online encoder it trains and exposes:
  `loss(batch, next_action) -> (loss, metrics)`   the auxiliary loss of one minibatch
  `update(batch, next_action, pretraining) -> metrics`  one Adam step on it, then `update_targets`
  `update_targets()`                              EMA of target networks every K main-loop updates
`next_action(next_obs) -> a_{t+1}` samples the current actor on the online state features (the
authors' choice) and is only used by the Fourier tasks.

Tasks: raw (no encoder, nothing to learn), ofe (OFENet: linear head on z_sa -> s_{t+1}, MSE),
sta1 / stan / rew1 (the prediction-target study: an MLP predictor on z_sa regresses s_{t+1},
s_{t+1..t+N} or r_t with MSE), spf and rewft (the discounted DTFT of the future state or reward
sequence, learned by the TD-style target of `fourier.fourier_td_target`).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from .buffers import Batch
from .config import AuxConfig, EncoderConfig
from .encoders import Encoder, IdentityEncoder, make_norm
from .fourier import fourier_td_target, num_rows
from .optim import adam, step

NextAction = Callable[[torch.Tensor], torch.Tensor]
Metrics = dict[str, float]


class Auxiliary(nn.Module):
    """Base class: an encoder, an optimiser over everything online, an update counter."""

    trains = True

    def __init__(self, encoder: nn.Module, cfg: AuxConfig):
        super().__init__()
        self.encoder = encoder
        self.cfg = cfg
        self.register_buffer("updates", torch.zeros((), dtype=torch.int64))
        # Main-loop updates only: the target EMA clock. The authors count env steps of the main
        # loop (one aux update per env step), so pre-training moves no target.
        self.register_buffer("main_updates", torch.zeros((), dtype=torch.int64))
        self.optimizer: torch.optim.Optimizer | None = None

    def build_optimizer(self) -> None:
        params = [p for p in self.online_parameters() if p.requires_grad]
        self.optimizer = adam(params, lr=self.cfg.lr) if params else None

    def online_parameters(self):
        return (p for name, p in self.named_parameters() if not name.startswith("target_"))

    def loss(self, batch: Batch, next_action: NextAction) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        raise NotImplementedError

    def update(self, batch: Batch, next_action: NextAction, pretraining: bool = False) -> Metrics:
        self.train()
        loss, parts = self.loss(batch, next_action)
        metrics = {name: float(value) for name, value in parts.items()}
        metrics["aux_loss"] = step(self.optimizer, loss)
        self.updates += 1
        if not pretraining:
            self.main_updates += 1
            self.update_targets()
        return metrics

    def update_targets(self) -> None:
        """Targets (if any) follow the online networks by EMA every `target_interval` main-loop updates."""


class RawStates(Auxiliary):
    """No representation learning: z_s = s, z_sa = [s, a]."""

    trains = False

    def __init__(self, obs_dim: int, act_dim: int, cfg: AuxConfig, enc_cfg: EncoderConfig | None = None):
        super().__init__(IdentityEncoder(obs_dim, act_dim), cfg)


def mlp_head(in_dim: int, hidden: int, out_dim: int, norm: str) -> nn.Sequential:
    """Linear -> norm -> ReLU -> Linear: the paper's 2-layer predictor / projection shape."""
    return nn.Sequential(nn.Linear(in_dim, hidden), make_norm(norm, hidden), nn.ReLU(), nn.Linear(hidden, out_dim))


def state_action_features(encoder: Encoder, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    return encoder.state_action(encoder.state(obs), act)


class NextStateRegression(Auxiliary):
    """OFENet (linear head) and the regression targets sta1, stan, rew1 (MLP predictor), all MSE."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: AuxConfig, enc_cfg: EncoderConfig):
        super().__init__(Encoder(obs_dim, act_dim, enc_cfg), cfg)
        self.obs_dim = obs_dim
        # OFENet predicts only the first `ofe_target_dims` state dims (Ant 27, Humanoid 292: the
        # rest are contact forces); every dim elsewhere.
        self.target_dims = min(cfg.ofe_target_dims or obs_dim, obs_dim) if cfg.kind == "ofe" else obs_dim
        out_dim = {"ofe": self.target_dims, "sta1": obs_dim, "stan": cfg.n_future * obs_dim, "rew1": 1}[cfg.kind]
        z = self.encoder.state_action_dim
        self.head = (nn.Linear(z, out_dim) if cfg.kind == "ofe"
                     else mlp_head(z, cfg.predictor_units, out_dim, enc_cfg.norm))
        self.build_optimizer()

    @property
    def n_future(self) -> int:
        return self.cfg.n_future if self.cfg.kind == "stan" else 0

    def loss(self, batch: Batch, next_action: NextAction) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        pred = self.head(state_action_features(self.encoder, batch.obs, batch.act))
        if self.cfg.kind == "rew1":
            return F.mse_loss(pred.squeeze(-1), batch.rew), {}
        if self.cfg.kind == "stan":
            pred = pred.view(-1, self.cfg.n_future, self.obs_dim)
            mask = batch.future_mask.unsqueeze(-1)
            err = ((pred - batch.future_obs) ** 2 * mask).sum() / (mask.sum() * self.obs_dim).clamp_min(1.0)
            return err, {}
        return F.mse_loss(pred, batch.next_obs[:, : self.target_dims]), {}


class FourierPredictor(nn.Module):
    """F: z_sa -> (Re, Im), each [B, K, D]; the two heads share one matmul."""

    def __init__(self, in_dim: int, hidden: int, rows: int, signal_dim: int, norm: str):
        super().__init__()
        self.rows, self.signal_dim = rows, signal_dim
        self.body = nn.Sequential(nn.Linear(in_dim, hidden), make_norm(norm, hidden), nn.ReLU())
        self.heads = nn.Linear(hidden, 2 * rows * signal_dim)

    def forward(self, z_sa: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # unbind/split rather than indexing: their backward is one stack/cat, not a zero-fill per slice.
        re, im = self.heads(self.body(z_sa)).view(-1, 2, self.rows, self.signal_dim).unbind(1)
        return re.float(), im.float()  # fp32 under bf16 autocast: the TD recursion and the loss run in fp32


def negative_cosine(y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """C(u, v): minus the mean over batch and rows of the cosine similarity along the last axis."""
    return -F.cosine_similarity(y.float(), f.float(), dim=-1, eps=1e-6).mean()


def relative_squared_error(y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """||f - y||^2 over the batch's mean ||y||^2 (detached): a distance that identifies scale.

    Dividing by the target's size keeps the loss near 1 whatever the state scale (the DTFT's row 0
    is about 1/(1-gamma) times a state), so it weighs on the shared encoder like the cosine does.
    """
    return (f - y).pow(2).sum(-1).mean() / y.detach().pow(2).sum(-1).mean().clamp_min(1e-8)


def batch_statistics_only(module: nn.Module) -> nn.Module:
    """Make every BatchNorm in `module` normalise with the current batch's statistics, always.

    The authors call their target networks with `training=True` under stop-gradient: the target
    normalises with the batch it sees. Dropping the running statistics does exactly that, in any
    mode, without a running statistic that could drift or be touched.
    """
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.track_running_stats = False
            m.running_mean = m.running_var = m.num_batches_tracked = None
    return module


class FourierSequence(Auxiliary):
    """SPF (signal = s_{t+1}) and RewFT (signal = r_t): predict the discounted DTFT of the future signal."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: AuxConfig, enc_cfg: EncoderConfig):
        super().__init__(Encoder(obs_dim, act_dim, enc_cfg), cfg)
        self.rows = num_rows(cfg.L)
        self.signal_dim = 1 if cfg.kind == "rewft" else obs_dim
        self.predictor = FourierPredictor(self.encoder.state_action_dim, cfg.predictor_units, self.rows,
                                          self.signal_dim, enc_cfg.norm)
        self.edge = cfg.edge_rows if cfg.freqloss else 0
        if cfg.projection:
            proj_in = (self.rows - 2 * self.edge) * self.signal_dim
            self.projection = mlp_head(proj_in, cfg.projection_units, cfg.projection_dim, enc_cfg.norm)
            self.projection2 = mlp_head(cfg.projection_dim, cfg.projection2_units, cfg.projection_dim, enc_cfg.norm)
        if cfg.target_networks:
            # Targets are deep copies, never in the optimiser, moved only by EMA, normalising with
            # batch statistics (see `batch_statistics_only`).
            self.target_encoder = batch_statistics_only(copy.deepcopy(self.encoder).requires_grad_(False))
            self.target_predictor = batch_statistics_only(copy.deepcopy(self.predictor).requires_grad_(False))
            if cfg.projection:
                self.target_projection = batch_statistics_only(copy.deepcopy(self.projection).requires_grad_(False))
        self.build_optimizer()

    def signal(self, batch: Batch) -> torch.Tensor:
        return batch.rew.unsqueeze(-1) if self.cfg.kind == "rewft" else batch.next_obs

    def target_modules(self) -> list[tuple[nn.Module, nn.Module]]:
        pairs = [(self.target_encoder, self.encoder), (self.target_predictor, self.predictor)]
        if self.cfg.projection:
            pairs.append((self.target_projection, self.projection))
        return pairs

    def td_target(self, batch: Batch, next_action: NextAction) -> tuple[torch.Tensor, torch.Tensor]:
        a_next = next_action(batch.next_obs)
        if not self.cfg.target_networks:
            next_re, next_im = self.predictor(state_action_features(self.encoder, batch.next_obs, a_next))
        else:
            with torch.no_grad():
                z = state_action_features(self.target_encoder, batch.next_obs, a_next)
                next_re, next_im = self.target_predictor(z)
        return fourier_td_target(self.signal(batch), next_re, next_im, self.cfg.gamma, self.cfg.L, batch.not_done)

    def predict(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The online prediction (Re, Im) [B, K, D] at (s, a); used by the loss and by visualisation."""
        return self.predictor(state_action_features(self.encoder, obs, act))

    def loss(self, batch: Batch, next_action: NextAction) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        pred_re, pred_im = self.predict(batch.obs, batch.act)
        y_re, y_im = self.td_target(batch, next_action)
        l_re, l_im = self.part_loss(y_re, pred_re), self.part_loss(y_im, pred_im)
        # tensors, made floats by `update` after the step: a float() here would break a compiled loss in two
        return l_re + l_im, {"aux_loss_re": l_re.detach(), "aux_loss_im": l_im.detach()}

    def part_loss(self, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """freqloss for one of Re / Im; reduces to plain projection (nofreqloss) or raw rows (noproj).

        With a scale-identifying `aux.distance`, the projected rows are also compared raw by that
        distance: a projection has no meaningful scale, so without it their size would be free.
        """
        if not self.cfg.projection:
            return self.raw_distance(y, f)
        e, K = self.edge, self.rows
        if e == 0:
            return self.projected_cosine(y, f) + self.raw_scale_term(y, f)
        (y_lo, y_mid, y_hi), (f_lo, f_mid, f_hi) = (t.split([e, K - 2 * e, e], dim=1) for t in (y, f))
        return (self.projected_cosine(y_mid, f_mid) + self.raw_scale_term(y_mid, f_mid)
                + self.raw_distance(y_lo, f_lo) + self.raw_distance(y_hi, f_hi))

    def raw_distance(self, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        if self.cfg.distance == "mse":
            return relative_squared_error(y.flatten(1), f.flatten(1))
        # With a scalar signal (RewFT) a cosine along D=1 is only a sign: compare across rows instead.
        if self.signal_dim == 1:
            y, f = y.transpose(1, 2), f.transpose(1, 2)
        return negative_cosine(y, f)

    def raw_scale_term(self, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor | float:
        return relative_squared_error(y.flatten(1), f.flatten(1)) if self.cfg.distance == "mse" else 0.0

    def projected_cosine(self, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        if self.cfg.target_networks:
            with torch.no_grad():
                y_proj = self.target_projection(y.flatten(1))
        else:
            y_proj = self.projection(y.flatten(1))
        return negative_cosine(y_proj, self.projection2(self.projection(f.flatten(1))))

    @torch.no_grad()
    def update_targets(self) -> None:
        if not self.cfg.target_networks or int(self.main_updates) % self.cfg.target_interval != 0:
            return
        tau = self.cfg.tau
        for target, online in self.target_modules():
            for t, o in zip(target.parameters(), online.parameters()):
                t.lerp_(o, tau)


@dataclass(frozen=True)
class AuxTask:
    """An auxiliary task as `aux.kind` names it: its class (which owns its future length, `n_future`, and the
    batch fields its loss reads), whether it learns an encoder (raw states: phi_s is the identity), and whether
    it predicts the state sequence's DTFT (what the future fit and `spf plot` compare with the real future)."""

    cls: type[Auxiliary]
    encoder: bool = True
    state_dtft: bool = False


AUX_TASKS: dict[str, AuxTask] = {
    "raw": AuxTask(RawStates, encoder=False),
    "ofe": AuxTask(NextStateRegression), "sta1": AuxTask(NextStateRegression), "stan": AuxTask(NextStateRegression),
    "rew1": AuxTask(NextStateRegression),
    "spf": AuxTask(FourierSequence, state_dtft=True), "rewft": AuxTask(FourierSequence),
}


def aux_task(kind: str) -> AuxTask:
    try:
        return AUX_TASKS[kind]
    except KeyError:
        raise ValueError(f"aux.kind={kind!r} is unknown; choose one of {', '.join(AUX_TASKS)}") from None


def make_auxiliary(kind: str, obs_dim: int, act_dim: int, cfg: AuxConfig, enc_cfg: EncoderConfig) -> Auxiliary:
    return aux_task(kind).cls(obs_dim, act_dim, cfg, enc_cfg)
