"""The one optimiser constructor and the one optimiser step.

Fused Adam does the whole update in one kernel per parameter group; on the paper-sized SPF
update it took time per update from 2.0x to 1.7x of the matmul roofline (bench/updates.py).

`step` skips an update whose loss is not finite, as AMP's gradient scaler skips one with non-finite
gradients: the parameters and the optimiser's moments stay as they were, and the returned loss is
NaN, so a caller can count the skip. One poisoned batch then costs one update, not the run. With
gradient clipping (PPO) the gradient norm is computed anyway and a non-finite one skips too; without
it, checking every gradient would cost ~2 ms of a 60 ms SPF update on one core, and a non-finite
gradient under a finite loss (none of spf's losses has one: every division is clamped) would show
as a non-finite loss on the next update and be skipped from there.
"""
from __future__ import annotations

import math
from typing import Iterable

import torch
from torch import nn


def adam(params: Iterable[torch.nn.Parameter], lr: float, **kwargs) -> torch.optim.Adam:
    params = list(params)
    return torch.optim.Adam(params, lr=lr, fused=True, **kwargs)


def step(opt: torch.optim.Optimizer, loss: torch.Tensor, max_grad_norm: float | None = None,
         params: list[torch.nn.Parameter] | None = None) -> float:
    """One optimiser step on `loss` (gradients of `params`, the optimiser's by default, clipped to
    `max_grad_norm` if given); returns the loss, or NaN when the step was skipped because the loss (or the
    clipped gradient norm) is not finite. A caller stepping often passes `params` walked once."""
    value = float(loss.detach())
    opt.zero_grad(set_to_none=True)
    if not math.isfinite(value):
        return math.nan
    loss.backward()
    if max_grad_norm is not None:
        params = params if params is not None else [p for group in opt.param_groups for p in group["params"]]
        if not math.isfinite(float(nn.utils.clip_grad_norm_(params, max_grad_norm, foreach=True))):
            opt.zero_grad(set_to_none=True)
            return math.nan
    opt.step()
    return value


class FlatAdam:
    """Adam, with gradient norm clipping, over parameters kept in one flat tensor.

    PPO takes 620 minibatch steps a rollout on networks of a few thousand weights, where torch.optim's
    work per parameter tensor (13 of them: zeroing, one norm each for the clip, the fused step's
    bookkeeping) cost more than the arithmetic. Here the parameters are views of one tensor and their
    gradients views of another, so zeroing, the clip and Adam are one op each. Adam itself is written
    out (torch.optim's single-tensor Adam, op for op): on this 11k-weight tensor torch.optim's fused step
    took twice as long (286 against 148 us a step, side by side on a loaded machine), and its first call
    imports torch._dynamo (seconds of every learner's start). The clip's norm is one reduction, so it rounds
    differently from a norm of per-tensor norms. `state_dict()` has torch.optim.Adam's layout, so a
    checkpoint of either loads in the other. Build it after the parameters are on their device (a later
    `.to()` would replace them with tensors that are no longer views; `step` refuses then).
    """

    def __init__(self, params: Iterable[torch.nn.Parameter], lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8):
        self.params = list(params)
        self.flat = nn.Parameter(torch.cat([p.detach().reshape(-1) for p in self.params]))
        self.flat.grad = torch.zeros_like(self.flat)
        offset = 0
        for p in self.params:
            n = p.numel()
            p.data = self.flat.data[offset:offset + n].view_as(p)
            p.grad = self.flat.grad[offset:offset + n].view_as(p)
            offset += n
        self.lr, self.betas, self.eps = lr, tuple(betas), eps
        self.steps = 0
        self.state: dict[str, torch.Tensor] = {}  # exp_avg, exp_avg_sq once a step was taken

    def state_dict(self) -> dict:
        group = {"lr": self.lr, "betas": self.betas, "eps": self.eps, "weight_decay": 0.0, "amsgrad": False,
                 "maximize": False, "foreach": None, "capturable": False, "differentiable": False, "fused": None,
                 "params": [0]}
        moments = {"step": torch.tensor(float(self.steps)), **self.state} if self.state else None
        return {"state": {0: moments} if moments else {}, "param_groups": [group]}

    def load_state_dict(self, state: dict) -> None:
        group = state["param_groups"][0]
        self.lr, self.betas, self.eps = group["lr"], tuple(group["betas"]), group["eps"]
        moments = state["state"].get(0)
        self.steps = int(moments["step"]) if moments else 0
        self.state = {k: moments[k].to(self.flat).clone() for k in ("exp_avg", "exp_avg_sq")} if moments else {}

    def adam_step(self) -> None:
        """torch.optim.Adam's update (no weight decay, no amsgrad) of the flat tensor by its gradient."""
        if not self.state:
            self.state = {"exp_avg": torch.zeros_like(self.flat), "exp_avg_sq": torch.zeros_like(self.flat)}
        st, (beta1, beta2), grad = self.state, self.betas, self.flat.grad
        self.steps += 1
        st["exp_avg"].lerp_(grad, 1 - beta1)
        st["exp_avg_sq"].mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        denom = (st["exp_avg_sq"].sqrt() / math.sqrt(1 - beta2 ** self.steps)).add_(self.eps)
        self.flat.data.addcdiv_(st["exp_avg"], denom, value=-self.lr / (1 - beta1 ** self.steps))

    def step(self, loss: torch.Tensor, max_grad_norm: float | None = None) -> float:
        """As `step` above: the loss, or NaN when a non-finite loss or clipped norm skipped the update."""
        if self.params[0].data_ptr() != self.flat.data_ptr():
            raise RuntimeError("FlatAdam's parameters were moved off its flat tensor (.to() after it was built)")
        value = float(loss.detach())
        if not math.isfinite(value):
            return math.nan
        self.flat.grad.zero_()
        loss.backward()
        if max_grad_norm is not None:
            norm = torch.linalg.vector_norm(self.flat.grad)
            if not math.isfinite(float(norm)):
                return math.nan  # the next step zeroes the gradients before its backward
            self.flat.grad.mul_((max_grad_norm / (norm + 1e-6)).clamp(max=1.0))
        self.adam_step()
        return value
