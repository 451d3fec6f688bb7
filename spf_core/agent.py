"""The agent: an auxiliary task (which owns the encoder) composed with SAC or PPO.

    agent = make_agent(cfg, obs_dim, act_dim)    # the Agent subclass cfg.algo's family names
    action, logp = agent.act(obs)                # acting (numpy in, numpy out)
    agent.rl_step(buffer)                        # off-policy (SacAgent, Td3Agent): one aux update, one RL update
    agent.ppo_update(segments)                   # PpoAgent: GAE + epochs on a complete rollout
    agent.aux_step(buffer, recent)               # one aux update (PPO's K2: on the current rollout)
    agent.pretrain(buffer, n)                    # encoder pre-training on the warm-up data
    agent.state_dict_full() / load_state_dict_full(...)  # everything to continue identically
                                                         # (state_dict(): modules only)

`Agent` holds what both share (the auxiliary task and its encoder, the observation normaliser, the
policy, minibatch sampling, pre-training, checkpoints); each algorithm is one subclass (SB3's line
between policies and algorithms), so no method asks which algorithm it is in.

Updates run as `train.precision` and `train.compile` say (`runtime.Runtime`): bf16 autocast
around the aux, SAC and PPO updates, the aux loss and SAC's losses compiled (with
`train.compile_scope = "step"`, SAC's whole update as one compiled function: `fused_step.WholeStep`).

`Policy` is the part an actor needs (observation normaliser, phi_s, actor head); `make_policy`
builds the same module stand-alone, so weights published by a learner load into an actor.
All actions live in [-1, 1]; envs are rescaled to that box by `envs.make_env`.
"""
from __future__ import annotations

import functools
import json
from contextlib import contextmanager

import numpy as np
import torch
from torch import nn

from .auxiliary import Auxiliary, aux_task, make_auxiliary
from .buffers import Batch, ReplayBuffer
from .config import RunConfig
from .encoders import make_block
from .families import family
from .fused_step import WholeStep
from .ppo import PPO, GaussianActor
from .runtime import Runtime
from .sac import SAC, SquashedGaussianActor


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when a GPU is present, else cpu."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class RunningMeanStd(nn.Module):
    """Running mean and variance of observations (parallel-variance update), clipped normalisation."""

    def __init__(self, dim: int, clip: float = 10.0):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))
        self.clip = clip

    @torch.no_grad()
    def update(self, x: np.ndarray) -> None:
        x = torch.from_numpy(np.array(x, dtype=np.float64)).to(self.mean.device).reshape(-1, self.mean.shape[0])
        n = x.shape[0]
        batch_mean, batch_var = x.mean(0), x.var(0, unbiased=False)
        total = self.count + n
        delta = batch_mean - self.mean
        self.var.copy_((self.var * self.count + batch_var * n + delta ** 2 * self.count * n / total) / total)
        self.mean.add_(delta * n / total)
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = (x - self.mean.to(x.dtype)) / torch.sqrt(self.var.to(x.dtype) + 1e-8)
        return z.clamp(-self.clip, self.clip)


@contextmanager
def in_eval_mode(module: nn.Module):
    """Eval mode inside; afterwards each submodule gets back its own flag.

    The policy shares phi_s with the auxiliary task, so its own flag says nothing of phi_s's: putting
    `module.training` back onto every submodule would switch an encoder the caller had put in eval mode
    back to training (and its BatchNorm statistics would move on the next forward). Only the modules in
    train mode are touched, so acting with everything in eval mode switches nothing.
    """
    training = [m for m in module.modules() if m.training]
    for m in training:
        m.training = False
    try:
        yield
    finally:
        for m in training:
            m.training = True


class Policy(nn.Module):
    """obs -> normalise -> phi_s -> actor. What a learner publishes and an actor loads."""

    def __init__(self, obs_norm: nn.Module, phi_s: nn.Module, actor: nn.Module):
        super().__init__()
        self.obs_norm = obs_norm
        self.phi_s = phi_s
        self.actor = actor

    def from_normalized(self, obs: torch.Tensor, deterministic: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        return self.actor(self.phi_s(obs), deterministic)

    def forward(self, obs: torch.Tensor, deterministic: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        return self.from_normalized(self.obs_norm(obs), deterministic)

    def act(self, obs: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Numpy [D] or [N, D] -> (action, behaviour log-prob); eval mode (BatchNorm running stats).

        On the actors' hot path (one call per env step): no mode switch unless needed, no autograd.
        """
        with in_eval_mode(self), torch.inference_mode():
            x = torch.from_numpy(np.asarray(obs, np.float32))
            if x.device != self._device():
                x = x.to(self._device())
            single = x.ndim == 1
            a, logp = self(x.unsqueeze(0) if single else x, deterministic)
        a, logp = a.cpu().numpy(), logp.cpu().numpy()
        return (a[0], logp[0]) if single else (a, logp)

    def _device(self) -> torch.device:
        return self.actor.parameters().__next__().device


def policy_tensors(policy: Policy) -> dict[str, torch.Tensor]:
    """A policy's floating-point state (weights, normaliser and BatchNorm statistics) as CPU float32."""
    return {k: v.detach().to("cpu", torch.float32) for k, v in policy.state_dict().items() if v.is_floating_point()}


def _phi_s(cfg: RunConfig, obs_dim: int) -> tuple[nn.Module, int]:
    if not aux_task(cfg.aux.kind).encoder:
        return nn.Identity(), obs_dim
    block = make_block(obs_dim, cfg.encoder)
    return block, block.out_dim


def _obs_norm(cfg: RunConfig, obs_dim: int) -> nn.Module:
    return RunningMeanStd(obs_dim) if agent_class(cfg).normalises_obs(cfg) else nn.Identity()


def agent_class(cfg: RunConfig) -> type["Agent"]:
    """The `Agent` subclass of ``cfg.algo`` (spf_core.families)."""
    return family(cfg.algo).agent_class()


def make_policy(cfg: RunConfig, obs_dim: int, act_dim: int) -> Policy:
    """A stand-alone policy with exactly the learner's parameter names and shapes."""
    phi_s, z_dim = _phi_s(cfg, obs_dim)
    return Policy(_obs_norm(cfg, obs_dim), phi_s, agent_class(cfg).actor_head(cfg, z_dim, act_dim))


def drawing(method):
    """A method of the agent that draws random numbers: it draws them from the agent's own stream."""
    @functools.wraps(method)
    def in_own_rng(self, *args, **kwargs):
        with self.own_rng():
            return method(self, *args, **kwargs)
    return in_own_rng


def make_agent(cfg: RunConfig, obs_dim: int, act_dim: int, device: str | torch.device | None = None) -> "Agent":
    """The agent of ``cfg.algo``."""
    return agent_class(cfg)(cfg, obs_dim, act_dim, device)


class Agent(nn.Module):
    """Encoder + auxiliary task + RL algorithm, on one device (build one with `make_agent`)."""

    def __init__(self, cfg: RunConfig, obs_dim: int, act_dim: int, device: str | torch.device | None = None):
        super().__init__()
        self.cfg = cfg
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.device = resolve_device(device or cfg.train.device)
        self.rng = np.random.default_rng(cfg.train.seed)
        self._rng_depth = 0
        # The modules' initial weights come from the run's seed; the caller's RNG is left alone.
        with self._forked_rng():
            torch.manual_seed(cfg.train.seed)
            self.aux: Auxiliary = make_auxiliary(cfg.aux.kind, obs_dim, act_dim, cfg.aux, cfg.encoder)
            self.rl = self.make_rl()
            self._torch_rng = self._rng_states()
        self.obs_norm = RunningMeanStd(obs_dim) if self.normalises_obs(cfg) else nn.Identity()
        phi_s = self.aux.encoder.phi_s if aux_task(cfg.aux.kind).encoder else nn.Identity()
        self.policy = Policy(self.obs_norm, phi_s, self.rl.actor)
        self.register_buffer("env_steps", torch.zeros((), dtype=torch.int64))
        self.register_buffer("rl_updates", torch.zeros((), dtype=torch.int64))
        # Module.to() moves parameters in place, so the optimisers built above stay valid.
        self.to(self.device)
        self.runtime = Runtime(cfg.train, self.device)
        if self.runtime.compiling:  # per-instance compiled forwards; state_dict names are unchanged
            self.compile_losses()

    def make_rl(self) -> nn.Module:
        raise NotImplementedError

    @classmethod
    def actor_head(cls, cfg: RunConfig, z_dim: int, act_dim: int) -> nn.Module:
        """The policy's head on z_s: what the RL module trains as `rl.actor` and what actors run."""
        raise NotImplementedError

    @classmethod
    def normalises_obs(cls, cfg: RunConfig) -> bool:
        """Whether observations go through running statistics before phi_s (kept in checkpoints)."""
        return False

    # ---- the agent's own random stream ----------------------------------------------------
    def _forked_rng(self):
        return torch.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else [])

    def _rng_states(self) -> dict[str, torch.Tensor]:
        states = {"torch": torch.get_rng_state()}
        if self.device.type == "cuda":
            states["cuda"] = torch.cuda.get_rng_state(self.device)
        return states

    @contextmanager
    def own_rng(self):
        """Run with torch's RNG holding the agent's stream (seeded by the run; continued by every draw of
        acting and updating; checkpointed), and give the caller's RNG back untouched afterwards.
        Re-entrant: an update inside an update draws on from where the outer one is."""
        if self._rng_depth:
            yield
            return
        with self._forked_rng():
            torch.set_rng_state(self._torch_rng["torch"])
            if "cuda" in self._torch_rng:
                torch.cuda.set_rng_state(self._torch_rng["cuda"], self.device)
            self._rng_depth += 1
            try:
                yield
            finally:
                self._rng_depth -= 1
                self._torch_rng = self._rng_states()

    def compile_losses(self) -> None:
        if self.aux.trains:
            self.aux.loss = self.runtime.compile(self.aux.loss, "aux loss")

    # ---- acting -------------------------------------------------------------------------
    @drawing
    def act(self, obs: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, np.ndarray]:
        return self.policy.act(obs, deterministic)

    def policy_state(self) -> dict[str, torch.Tensor]:
        """The tensors an actor needs, on the CPU, float32 (BatchNorm's integer step counter is not needed)."""
        return policy_tensors(self.policy)

    # ---- learning -----------------------------------------------------------------------
    @property
    def n_future(self) -> int:
        return getattr(self.aux, "n_future", 0)

    def observe(self, obs: np.ndarray) -> None:
        """Update observation statistics (PPO with obs_norm) from newly collected observations."""
        if isinstance(self.obs_norm, RunningMeanStd):
            self.obs_norm.update(obs)

    def sample(self, buffer: ReplayBuffer, batch_size: int, n_future: int = 0, recent: int | None = None) -> Batch:
        """A minibatch from the whole ring, or from its `recent` newest transitions only."""
        idx = buffer.sample_indices(batch_size, self.rng, recent)
        return self.normalize(buffer.gather(idx, self.device, n_future))

    def normalize(self, batch: Batch) -> Batch:
        if isinstance(self.obs_norm, RunningMeanStd):
            batch.obs, batch.next_obs = self.obs_norm(batch.obs), self.obs_norm(batch.next_obs)
            if batch.future_obs is not None:
                batch.future_obs = self.obs_norm(batch.future_obs)
        return batch

    @torch.no_grad()
    def next_action(self, next_obs: torch.Tensor) -> torch.Tensor:
        """a_{t+1} ~ pi(. | phi_s(s_{t+1})) on the online features, as the authors do."""
        with in_eval_mode(self.policy):
            a, _ = self.policy.from_normalized(next_obs)
        return a.clamp(-1.0, 1.0)

    @drawing
    def aux_step(self, buffer: ReplayBuffer, recent: int | None = None, pretraining: bool = False) -> dict[str, float]:
        """One auxiliary update on a fresh minibatch (no-op for raw states).

        PPO passes `recent` = the rows of the current rollout: the authors' PPO-SPF samples its aux
        minibatches from the rollout buffer, not from all past data.
        """
        if not self.aux.trains:
            return {}
        batch = self.sample(buffer, self.cfg.aux.batch_size, self.n_future, recent)
        with self.runtime.autocast():
            return self.aux.update(batch, self.next_action, pretraining)

    @drawing
    def pretrain(self, buffer: ReplayBuffer, updates: int) -> dict[str, float]:
        """Encoder pre-training on the warm-up data; target networks do not move (authors' schedule)."""
        metrics: dict[str, float] = {}
        for _ in range(updates if self.aux.trains else 0):
            metrics = self.aux_step(buffer, pretraining=True)
        return metrics

    # ---- checkpointing ------------------------------------------------------------------
    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        opts = dict(self.rl.optimizers())
        if self.aux.optimizer is not None:
            opts["aux"] = self.aux.optimizer
        return opts

    def state_dict_full(self) -> dict:
        """Networks, targets, optimisers, normalisation statistics, RNG and counters."""
        rng = {**self._torch_rng, "numpy": json.dumps(self.rng.bit_generator.state)}
        return {"modules": self.state_dict(), "optimizers": {k: o.state_dict() for k, o in self.optimizers().items()},
                "rng": rng, "config": self.cfg.model_dump_json(), "obs_dim": self.obs_dim, "act_dim": self.act_dim}

    def load_state_dict_full(self, state: dict) -> None:
        if (state["obs_dim"], state["act_dim"]) != (self.obs_dim, self.act_dim):
            raise ValueError(f"checkpoint is for obs dim {state['obs_dim']} / act dim {state['act_dim']}, "
                             f"agent has {self.obs_dim} / {self.act_dim}")
        self.load_state_dict(state["modules"])
        for name, opt in self.optimizers().items():
            opt.load_state_dict(state["optimizers"][name])
        self._torch_rng = {"torch": state["rng"]["torch"]}
        if "cuda" in state["rng"] and self.device.type == "cuda":
            self._torch_rng["cuda"] = state["rng"]["cuda"]
        self.rng.bit_generator.state = json.loads(state["rng"]["numpy"])


class OffPolicyAgent(Agent):
    """An actor-critic learning from replay on the auxiliary task's features (SAC, TD3): its RL module has
    `update(batch, encoder)`, `critic_loss` and `actor_loss`; its config section has `batch_size`."""

    def compile_losses(self) -> None:
        super().compile_losses()
        name = self.cfg.algo.upper()
        self.rl.critic_loss = self.runtime.compile(self.rl.critic_loss, f"{name} critic loss")
        self.rl.actor_loss = self.runtime.compile(self.rl.actor_loss, f"{name} actor loss")

    @drawing
    def rl_step(self, buffer: ReplayBuffer) -> dict[str, float]:
        """The paper's per-env-step update: aux on one minibatch, the RL update on a separately sampled one."""
        metrics = self.aux_step(buffer)
        batch = self.sample(buffer, self.cfg.rl.batch_size)
        with self.runtime.autocast():
            metrics.update(self.rl.update(batch, self.aux.encoder))
        self.rl_updates += 1
        return metrics


class SacAgent(OffPolicyAgent):
    """SAC on the auxiliary task's features (the paper's off-policy setting)."""

    def make_rl(self) -> SAC:
        enc = self.aux.encoder
        return SAC(enc.state_dim, enc.state_action_dim, self.act_dim, self.cfg.sac)

    @classmethod
    def actor_head(cls, cfg: RunConfig, z_dim: int, act_dim: int) -> nn.Module:
        return SquashedGaussianActor(z_dim, act_dim, cfg.sac.hidden)

    whole_step: WholeStep | None = None  # train.compile_scope = "step": the update as one compiled function

    def compile_losses(self) -> None:
        if self.cfg.train.compile_scope == "step":
            self.whole_step = WholeStep(self)
            return
        super().compile_losses()

    @drawing
    def rl_step(self, buffer: ReplayBuffer) -> dict[str, float]:
        if self.whole_step is None:
            return super().rl_step(buffer)
        self.rl_updates += 1
        return self.whole_step(buffer)


class PpoAgent(Agent):
    """PPO on the auxiliary task's features (the paper's on-policy setting)."""

    def make_rl(self) -> PPO:
        return PPO(self.aux.encoder.state_dim, self.act_dim, self.cfg.ppo)

    @classmethod
    def actor_head(cls, cfg: RunConfig, z_dim: int, act_dim: int) -> nn.Module:
        return GaussianActor(z_dim, act_dim, cfg.ppo.hidden)

    @classmethod
    def normalises_obs(cls, cfg: RunConfig) -> bool:
        return cfg.ppo.obs_norm

    @drawing
    def ppo_update(self, segments: list[dict[str, np.ndarray]]) -> dict[str, float]:
        """PPO epochs on a complete rollout: a list of time-ordered segments (one per actor chunk).

        Each segment holds obs, act, logp, rew, next_obs, terminated, truncated [n, ...]; a
        segment's last row is a cut for GAE (bootstrapped with V(next_obs) unless terminated).
        """
        enc = self.aux.encoder
        feats, acts, logps, advs, rets = [], [], [], [], []
        with in_eval_mode(enc), torch.no_grad():
            for seg in segments:
                t = {k: torch.as_tensor(np.asarray(v), device=self.device) for k, v in seg.items()}
                z = enc.state(self.obs_norm(t["obs"].float()))
                z_next = enc.state(self.obs_norm(t["next_obs"].float()))
                cut = t["terminated"].bool() | t["truncated"].bool()
                cut[-1] = True
                adv, ret = self.rl.advantages(z, z_next, t["rew"].float(), t["terminated"], cut)
                feats.append(z), acts.append(t["act"].float()), logps.append(t["logp"].float())
                advs.append(adv), rets.append(ret)
        with self.runtime.autocast():
            metrics = self.rl.update(torch.cat(feats), torch.cat(acts), torch.cat(logps), torch.cat(advs),
                                     torch.cat(rets), self.rng)
        self.rl_updates += 1
        return metrics
