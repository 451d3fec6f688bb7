"""Figures of recorded runs and SPF agents: learning curves, recovered state sequences, predicted spectra.

    plot_curves(paths, "curves.png")            eval return vs env steps, mean over seeds, min-max band (paper Fig. 3)
    plot_recovered(ckpt, "recovered.png")       s_t recovered from F(s_{t-k}, a_{t-k}), k = 1..5, vs the true states
    plot_dtft(ckpt, "dtft.png")                 |true discounted DTFT| of an episode's last states vs |prediction|
    plot_improvements(p, "improvement.png")     P(X > Y) with its 95% CI per pair of variants (the sweep report)

Each ``plot_*`` writes a PNG and returns the matplotlib Figure, so callers (and tests) can check its axes,
lines and legends. The ``*_figure`` functions only draw data they are given. Figures are built with the
object API on the Agg canvas: no pyplot, no global state, no display needed. Pixel size is
figure size x ``DPI`` exactly (no tight bounding box), so it is predictable.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import EngFormatter

from spf_core import analysis

from . import curves as offline_curves

DPI = 100
CURVE_PANEL_INCHES = (7.0, 4.5)     # one task's learning curves
TRACE_PANEL_INCHES = (10.0, 2.4)    # one state dimension over time (recovered plot)
SPECTRUM_PANEL_INCHES = (5.0, 3.2)  # one state dimension over frequency (dtft plot)
RECOVERY_KS = (1, 2, 3, 4, 5)
DEFAULT_DIMS = 4
VARIANT_COLORS = colormaps["tab10"]


def new_figure(width: float, height: float) -> Figure:
    """A Figure on the Agg canvas with constrained layout (labels never overlap)."""
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: str | Path) -> Path:
    """Write ``fig`` as PNG at ``DPI``; the image is exactly figure inches x DPI pixels."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, format="png")
    return path


def pick_dims(dims: Sequence[int] | None, state_dim: int) -> list[int]:
    """The state dimensions to draw: the given ones (checked), else the first few."""
    if not dims:
        return list(range(min(DEFAULT_DIMS, state_dim)))
    bad = [d for d in dims if not 0 <= d < state_dim]
    if bad:
        raise ValueError(f"--dims {bad} out of range: the state has {state_dim} dimensions (0..{state_dim - 1})")
    return list(dims)


# ---- learning curves --------------------------------------------------------------------------------------
def curves_figure(curves: list[offline_curves.VariantCurve], metric: str | None = None) -> Figure:
    """One panel per task; per variant a line (mean over its seeds) and a min-max band when it has several."""
    tasks = sorted({c.env_id for c in curves})
    labels = sorted({c.label for c in curves})
    colors = {label: VARIANT_COLORS(i % VARIANT_COLORS.N) for i, label in enumerate(labels)}
    width, height = CURVE_PANEL_INCHES
    fig = new_figure(width * len(tasks), height)
    axes = fig.subplots(1, len(tasks), squeeze=False)[0]
    for ax, task in zip(axes, tasks):
        for curve in (c for c in curves if c.env_id == task):
            _draw_variant(ax, curve, colors[curve.label])
        ax.set_title(task)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation return" if metric is None else metric)
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    what = "Deterministic-policy evaluation return" if metric is None else f"Learner metric {metric}"
    fig.suptitle(f"{what} (mean over seeds, band: min-max)")
    return fig


def _draw_variant(ax, curve: offline_curves.VariantCurve, color) -> None:
    runs = f"{curve.runs} run{'s' if curve.runs > 1 else ''}"
    ax.plot(curve.steps, curve.mean, color=color, lw=2, marker="o", ms=3, label=f"{curve.label} ({runs})")
    if curve.runs > 1:
        ax.fill_between(curve.steps, curve.low, curve.high, color=color, alpha=0.2, lw=0)


def plot_curves(paths: Iterable[str | Path], out: str | Path, label_by: str = "variant",
                metric: str | None = None) -> Figure:
    """Learning curves of recorded runs, grouped by variant (or ``label_by``), written to ``out``."""
    fig = curves_figure(offline_curves.learning_curves(paths, label_by, metric), metric)
    save_figure(fig, out)
    return fig


# ---- recovered state sequences ------------------------------------------------------------------------------
def recovery_colors(ks: Sequence[int]) -> dict[int, tuple]:
    """Blues from dark (k = 1, the most reliable) to light (the largest k)."""
    cmap = colormaps["Blues"]
    shades = np.linspace(0.9, 0.4, len(ks)) if len(ks) > 1 else [0.9]
    return {k: cmap(s) for k, s in zip(ks, shades)}


def recovered_figure(true: np.ndarray, recovered: dict[int, np.ndarray], dims: Sequence[int], title: str,
                     normalised: bool = False) -> Figure:
    """One panel per state dimension: the true s_t (black) and its recoveries from k steps back (blues)."""
    width, height = TRACE_PANEL_INCHES
    fig = new_figure(width, height * len(dims))
    axes = fig.subplots(len(dims), 1, sharex=True, squeeze=False)[:, 0]
    colors = recovery_colors(sorted(recovered))
    t = np.arange(len(true))
    for ax, d in zip(axes, dims):
        ax.plot(t, true[:, d], color="black", lw=2.2, label="true $s_t$")
        for k in sorted(recovered):
            ax.plot(t, recovered[k][:, d], color=colors[k], lw=1.2, label=f"from $t-{k}$")
        ax.set_ylabel(f"$s_t[{d}]$" + (" (normalised)" if normalised else ""))
        ax.grid(alpha=0.3)
    # Above the first panel, outside the data: the traces fill the whole width.
    axes[0].legend(loc="lower left", bbox_to_anchor=(0.0, 1.02), ncols=len(recovered) + 1, fontsize="small",
                   frameon=False)
    axes[-1].set_xlabel("time step $t$")
    fig.suptitle(title)
    return fig


def plot_recovered(checkpoint: str | Path, out: str | Path, episode_steps: int = 300,
                   dims: Sequence[int] | None = None, seed: int | None = None,
                   ks: Sequence[int] = RECOVERY_KS) -> Figure:
    """Roll out one deterministic episode with an SPF checkpoint and draw s_t recovered by inverse DTFT."""
    agent, _ = analysis.agent_from_checkpoint(checkpoint)
    analysis.require_fourier_agent(agent)
    cfg = agent.cfg
    seed = analysis.evaluation_seed(cfg) if seed is None else seed
    episode = analysis.rollout_episode(agent, cfg.train.env_id, episode_steps, seed)
    true, recovered = analysis.recovered_states(agent, episode, ks)
    dims = pick_dims(dims, true.shape[1])
    title = (f"SPF state recovery on {cfg.train.env_id} ({cfg.algo}-{cfg.aux.kind}, {int(agent.rl_updates)} updates): "
             f"$s_t$ from the predicted DTFT at $(s_{{t-k}}, a_{{t-k}})$")
    fig = recovered_figure(true, recovered, dims, title, normalised=agent.normalises_obs(cfg))
    save_figure(fig, out)
    return fig


# ---- predicted vs true spectra --------------------------------------------------------------------------------
def dtft_figure(comparison: analysis.SpectrumComparison, dims: Sequence[int], title: str) -> Figure:
    """One panel per state dimension: |true DTFT| and |predicted DTFT| over w_k in [0, pi]."""
    width, height = SPECTRUM_PANEL_INCHES
    cols = min(len(dims), 2)
    rows = -(-len(dims) // cols)
    fig = new_figure(width * cols, height * rows)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    w = 2 * np.pi * np.arange(comparison.true.shape[0]) / comparison.L
    for ax, d in zip(axes, dims):
        ax.plot(w, np.abs(comparison.true[:, d]), color="black", lw=2, label="true (last states of the episode)")
        ax.plot(w, np.abs(comparison.predicted[:, d]), color="tab:red", lw=1.5, ls="--",
                label="predicted $F(s_t, a_t)$")
        ax.set_title(f"state dimension {d}")
        ax.set_xlabel(r"frequency $\omega_k = 2\pi k / L$")
        ax.set_ylabel("magnitude")
        ax.set_xlim(0, np.pi)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize="small")
    for ax in axes[len(dims):]:
        ax.remove()  # an odd number of dimensions leaves one cell empty
    fig.suptitle(title)
    return fig


def plot_dtft(checkpoint: str | Path, out: str | Path, episode_steps: int = 1000, window: int = 200,
              dims: Sequence[int] | None = None, seed: int | None = None) -> Figure:
    """Roll out one deterministic episode with an SPF checkpoint; compare the spectrum of its last states."""
    agent, _ = analysis.agent_from_checkpoint(checkpoint)
    analysis.require_fourier_agent(agent)
    cfg = agent.cfg
    seed = analysis.evaluation_seed(cfg) if seed is None else seed
    episode = analysis.rollout_episode(agent, cfg.train.env_id, episode_steps, seed)
    comparison = analysis.dtft_comparison(agent, episode, window)
    dims = pick_dims(dims, comparison.true.shape[1])
    title = (f"Discounted DTFT of $s_{{t+1..t+{comparison.window}}}$ vs SPF prediction at t={comparison.t} "
             f"({cfg.train.env_id}, gamma={cfg.aux.gamma}, L={cfg.aux.L})")
    fig = dtft_figure(comparison, dims, title)
    save_figure(fig, out)
    return fig


def improvements_figure(improvements: dict[tuple[str, str, str], object]) -> Figure:
    """One row per (env, X, Y): the probability of improvement P(X > Y) and its CI; 0.5 is no difference."""
    rows = sorted(improvements.items())
    fig = new_figure(7.0, 0.5 + 0.4 * len(rows))
    ax = fig.add_subplot()
    for i, ((env_id, x, y), p) in enumerate(rows):
        ax.plot([p.low, p.high], [i, i], color="tab:blue", linewidth=6, alpha=0.5, solid_capstyle="butt")
        ax.plot([p.point], [i], "o", color="tab:blue")
    ax.axvline(0.5, color="gray", linestyle="--", linewidth=1)
    ax.set_yticks(range(len(rows)), [f"{x} > {y}" + (f" ({env_id})" if len({r[0][0] for r in rows}) > 1 else "")
                                     for (env_id, x, y), _ in rows])
    ax.set_xlim(0, 1)
    ax.set_ylim(-0.5, len(rows) - 0.5)
    ax.set_xlabel("probability of improvement (95% CI)")
    return fig


def plot_improvements(improvements: dict[tuple[str, str, str], object], out: str | Path) -> Figure:
    fig = improvements_figure(improvements)
    save_figure(fig, out)
    return fig
