"""The one optimiser constructor: Adam, always fused (torch has the fused kernel for CPU and CUDA).

Fused Adam does the whole update in one kernel per parameter group; on the paper-sized SPF
update it took time per update from 2.0x to 1.7x of the matmul roofline (bench/updates.py).
"""
from __future__ import annotations

from typing import Iterable

import torch


def adam(params: Iterable[torch.nn.Parameter], lr: float, **kwargs) -> torch.optim.Adam:
    params = list(params)
    return torch.optim.Adam(params, lr=lr, fused=True, **kwargs)
