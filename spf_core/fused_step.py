"""`train.compile_scope = "step"`: SAC's whole per-env-step update as one torch.compile'd function.

    step = WholeStep(agent)        # SacAgent does this where train.compile and compile_scope = "step"
    metrics = step(buffer)         # = agent.rl_step(buffer), up to the kernels' rounding

One function does the aux update and the SAC update (critic, actor, temperature) with their Adam
steps and the Polyak average, so inductor compiles the forwards, the backwards and the optimiser
arithmetic of one update together (LeanRL's approach). Minibatch sampling (numpy) stays outside;
so do the update counters and the aux target EMA (`update_targets`, a branch on the update count
every `aux.target_interval` updates; it reads nothing the SAC update writes, so running it after
the SAC update rather than before changes nothing).

What had to change against the eager path for it to trace as one graph without breaks:
  * gradients by `torch.autograd.grad` of each loss with respect to exactly the parameters its
    optimiser steps (traced with dynamo's `trace_autograd_ops`), instead of `backward()` under
    `frozen`, whose `requires_grad_` toggles dynamo cannot trace; eval mode is still switched;
  * Adam written out as tensor arithmetic on the optimiser's own state (`exp_avg`, `exp_avg_sq`,
    `step`, the layout fused Adam keeps, so checkpoints move between the paths), with the
    non-finite-loss skip of `optim.step` as a `torch.where` instead of a Python branch on the loss;
  * metrics returned as tensors and made floats after the compiled call.
The kernels differ from eager ones (inductor's fused loops against fused Adam's and aten's
arithmetic), so the bits differ from `train.compile = false`; the random numbers do not (inductor's
`fallback_random`: the actor's noise comes from torch's generator, as in eager), and the same seed
gives the same bits twice. Where compiling fails, a warning says so once and the same function runs
eagerly.
"""
from __future__ import annotations

import logging
import math
from collections.abc import Callable

import torch
from torch import nn

from .buffers import Batch, ReplayBuffer

log = logging.getLogger("spf.fused_step")

Tensors = dict[str, torch.Tensor]


def adam_state(opt: torch.optim.Optimizer) -> list[tuple[nn.Parameter, torch.Tensor, torch.Tensor, torch.Tensor]]:
    """(param, step, exp_avg, exp_avg_sq) of every parameter of `opt`, created as fused Adam would on first use."""
    out = []
    for group in opt.param_groups:
        for p in group["params"]:
            st = opt.state[p]
            if not st:
                st.update(step=torch.zeros((), dtype=torch.float32, device=p.device),
                          exp_avg=torch.zeros_like(p, memory_format=torch.preserve_format),
                          exp_avg_sq=torch.zeros_like(p, memory_format=torch.preserve_format))
            out.append((p, st["step"], st["exp_avg"], st["exp_avg_sq"]))
    return out


@torch.no_grad()
def masked_adam(opt: torch.optim.Optimizer, state: list, grads: tuple[torch.Tensor, ...],
                loss: torch.Tensor) -> torch.Tensor:
    """torch.optim.Adam's update (no weight decay, no amsgrad) where `loss` is finite, nothing where it is not
    (as `optim.step`); returns the loss, or NaN for a skipped step. A parameter without a gradient (None: the
    loss does not reach it) is left alone, as torch.optim does."""
    group = opt.param_groups[0]
    lr, (beta1, beta2), eps = group["lr"], group["betas"], group["eps"]
    ok = torch.isfinite(loss)
    for (p, step, m, v), g in zip(state, grads):
        if g is None:
            continue
        n = step + ok.to(step.dtype)
        m_new = torch.where(ok, m.lerp(g, 1 - beta1), m)
        v_new = torch.where(ok, v * beta2 + (1 - beta2) * g * g, v)
        denom = (v_new.sqrt() / (1 - beta2 ** n).sqrt()) + eps
        p.copy_(torch.where(ok, p - (lr / (1 - beta1 ** n)) * m_new / denom, p))
        m.copy_(m_new), v.copy_(v_new), step.copy_(n)
    return torch.where(ok, loss.detach(), math.nan)


class WholeStep:
    """The aux + SAC update of one SacAgent, compiled as one function (see the module's docstring)."""

    def __init__(self, agent):
        self.agent = agent
        # fallback_random: the actor's noise from torch's own generator, the numbers the eager update draws
        self.compiled: Callable | None = torch.compile(self.update, options={"fallback_random": True})

    def __call__(self, buffer: ReplayBuffer) -> dict[str, float]:
        """One update on minibatches sampled here, in the eager path's order (aux first, then SAC)."""
        agent = self.agent
        trains = agent.aux.trains
        aux_batch = agent.sample(buffer, agent.cfg.aux.batch_size, agent.n_future) if trains else None
        batch = agent.sample(buffer, agent.cfg.sac.batch_size)
        for opt in agent.optimizers().values():
            adam_state(opt)  # created before tracing: the traced function only reads and writes it
        with agent.runtime.autocast(), torch._dynamo.config.patch(trace_autograd_ops=True):
            out = self.run(aux_batch, batch)
        if trains:
            agent.aux.updates += 1
            agent.aux.main_updates += 1
            agent.aux.update_targets()
        return {k: float(v) for k, v in out.items()}

    def run(self, aux_batch: Batch | None, batch: Batch) -> Tensors:
        if self.compiled is not None:
            try:
                return self.compiled(aux_batch, batch)
            except torch._dynamo.exc.BackendCompilerFailed as e:  # raised while compiling, before the graph ran
                log.warning("torch.compile failed for the whole SAC update (%s); it runs eagerly from now on",
                            str(e).splitlines()[0] if str(e) else type(e).__name__)
                self.compiled = None
        return self.update(aux_batch, batch)

    def update(self, aux_batch: Batch | None, batch: Batch) -> Tensors:
        """The traced function: `Auxiliary.update`, then `SAC.update`, on tensors only."""
        metrics = self.aux_update(aux_batch) if aux_batch is not None else {}
        return {**metrics, **self.sac_update(batch)}

    def aux_update(self, batch: Batch) -> Tensors:
        aux = self.agent.aux
        aux.train()
        loss, parts = aux.loss(batch, self.agent.next_action)
        return {**parts, "aux_loss": self.opt_step(aux.optimizer, loss)}

    def sac_update(self, batch: Batch) -> Tensors:
        sac, encoder = self.agent.rl, self.agent.aux.encoder
        training = encoder.training
        encoder.eval()
        loss, z_s = sac.critic_loss(batch, encoder)
        critic_loss = self.opt_step(sac.critic_opt, loss)
        loss, logp = sac.actor_loss(z_s, encoder)
        actor_loss = self.opt_step(sac.actor_opt, loss)
        encoder.train(training)
        logp = logp.detach()
        alpha_loss = self.opt_step(sac.alpha_opt, -(sac.log_alpha * (logp + sac.target_entropy)).mean())
        sac.polyak()
        return {"critic_loss": critic_loss, "actor_loss": actor_loss, "alpha_loss": alpha_loss,
                "alpha": sac.log_alpha.detach().exp(), "entropy": -logp.mean()}

    @staticmethod
    def opt_step(opt: torch.optim.Optimizer, loss: torch.Tensor) -> torch.Tensor:
        """`optim.step(opt, loss)`: gradients of `loss` for exactly `opt`'s parameters, then the masked Adam step."""
        state = adam_state(opt)
        grads = torch.autograd.grad(loss, [s[0] for s in state], allow_unused=True)
        return masked_adam(opt, state, grads, loss)
