"""How the learner's updates run on the hardware: threads, bf16 autocast, torch.compile.

    threads = apply_threads(cfg.train)          # torch intra-op threads (0 = the cores this process may use)
    rt = Runtime(cfg.train, device)
    with rt.autocast():                         # bf16 autocast where train.precision = "bf16"
        ...forward and backward of an update...
    loss_fn = rt.compile(loss_fn, "aux loss")   # torch.compile'd where train.compile = true, else loss_fn

Precision (`train.precision`):
  * fp32: everything in float32 (the default; bit-identical to the code before bf16 existed).
  * bf16: the networks' matmuls, normalisations and activations run in bfloat16 under
    `torch.autocast` (forward and backward), on the CPU (AMX / AVX512-BF16) or on CUDA. Parameters,
    gradients and optimiser state stay float32 (master weights); the network outputs that feed
    sampling, log-probabilities, the Fourier TD target and the losses are cast back to float32
    where they leave a network (`FourierPredictor`, `SquashedGaussianActor`, `TwinCritic`, the
    PPO heads), so that recursion and every loss are computed in float32.

Compilation (`train.compile`): the forward (and, through AOTAutograd, the backward) of the aux
loss and of SAC's critic and actor losses are compiled with `torch.compile` (inductor, default
mode: its kernel choice does not depend on timing, so a run and its `spf reproduce` compile to
the same code). Optimiser steps stay eager (fused Adam is one kernel per group already). With
`train.compile_scope = "step"`, SAC's whole update, optimiser steps included, is one compiled
function instead (`fused_step.WholeStep`). Where compilation is unavailable (no C++ compiler, an
unsupported platform), a warning says so once and the update runs eagerly.
"""
from __future__ import annotations

import contextlib
import logging
from pathlib import Path
from typing import Callable, TypeVar

import torch

from .cores import available_cores

log = logging.getLogger("spf.runtime")

F = TypeVar("F", bound=Callable)


def resolve_threads(torch_threads: int) -> int:
    """`train.torch_threads`: 0 means every core available to this process."""
    return torch_threads if torch_threads > 0 else available_cores()


def apply_threads(train_cfg) -> int:
    """Set torch's intra-op threads from `train.torch_threads`; returns the count set."""
    n = resolve_threads(train_cfg.torch_threads)
    torch.set_num_threads(n)
    return n


def fast_bf16(device: torch.device) -> bool:
    """Whether this device has bf16 matmul hardware (CPU: AMX or AVX512-BF16; CUDA: Ampere or newer)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:  # not Linux: oneDNN's own answer (which is also yes where it only emulates bf16)
        return torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()
    return cpu_flags_have_bf16_matmul(cpuinfo)


def cpu_flags_have_bf16_matmul(cpuinfo: str) -> bool:
    """AMX-BF16 or AVX512-BF16 among the CPU flags. oneDNN says "bf16 supported" on any AVX512 CPU, where it
    emulates bf16: measured on such a Xeon (avx512f, no avx512_bf16/amx), a bf16 matmul ran at 30 GFLOP/s
    against 153 for fp32, and the SPF update 2.7x slower in bf16."""
    flags = set().union(*(line.split(":", 1)[1].split() for line in cpuinfo.splitlines()
                          if line.startswith("flags") and ":" in line))
    return bool(flags & {"amx_bf16", "avx512_bf16"})


class Runtime:
    """The precision and compilation settings of one agent's updates (`train.precision`, `train.compile`)."""

    def __init__(self, train_cfg, device: torch.device):
        self.device = device
        self.precision: str = train_cfg.precision
        self.bf16 = self.precision == "bf16"
        if self.bf16 and not fast_bf16(device):
            log.warning("train.precision=bf16 on %s without bf16 matmul hardware: correct, but likely slower "
                        "than fp32", device)
        self.compiling = bool(train_cfg.compile) and compile_available(device)

    def autocast(self) -> contextlib.AbstractContextManager:
        """bf16 autocast for the forward and backward of an update; a no-op in fp32."""
        if not self.bf16:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=torch.bfloat16)

    def compile(self, fn: F, what: str) -> F:
        """`fn` compiled with torch.compile when `train.compile` is on and available, else `fn` itself."""
        return _Compiled(fn, what) if self.compiling else fn  # type: ignore[return-value]


_probe: dict[str, bool] = {}


def compile_available(device: torch.device) -> bool:
    """Compile a tiny forward+backward once per device type; False (with the reason logged) if that fails."""
    if device.type not in _probe:
        try:
            x = torch.randn(8, 8, device=device, requires_grad=True)
            torch.compile(lambda t: torch.nn.functional.silu(t @ t).sum())(x).backward()
            _probe[device.type] = True
        except Exception as e:  # noqa: BLE001 - any failure means: run eagerly
            log.warning("train.compile=true, but torch.compile is unavailable on %s (%s: %s); the updates run "
                        "eagerly", device, type(e).__name__, str(e).splitlines()[0] if str(e) else "")
            _probe[device.type] = False
    return _probe[device.type]


class _Compiled:
    """torch.compile(fn) that falls back to fn, with one warning, if compiling it fails."""

    def __init__(self, fn: Callable, what: str):
        self.eager, self.what = fn, what
        self.compiled: Callable | None = torch.compile(fn)

    def __call__(self, *args, **kwargs):
        if self.compiled is None:
            return self.eager(*args, **kwargs)
        try:
            return self.compiled(*args, **kwargs)
        except torch._dynamo.exc.BackendCompilerFailed as e:  # raised while compiling, before the graph ran
            log.warning("torch.compile failed for the %s (%s); it runs eagerly from now on", self.what,
                        str(e).splitlines()[0] if str(e) else type(e).__name__)
            self.compiled = None
            return self.eager(*args, **kwargs)
