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
