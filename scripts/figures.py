"""The fidelity figures of docs/results.md, from scratch: `python scripts/figures.py` (a few minutes on 2 cores).

For the analytic oscillator (closed-form truth) and a real task (HalfCheetah-v5, the
fixed-dataset experiment), each with the paper's cosine and the mse distance, it draws:
  - recovered states s_t from the prediction at (s_{t-k}, a_{t-k}), k = 1..5 (element k-1 of the
    inverse DTFT divided by gamma^(k-1), as the paper defines it), raw and normalised the way the
    authors' visualisation script does (each dimension centred over the window and scaled to unit
    norm, the true curve likewise: the paper's figure compares shapes, not magnitudes);
  - |true| vs |predicted| discounted DTFT at one state;
and writes the numbers beside them (docs/results/fidelity.json and .md): per k the recovered-state
error over the state's standard deviation, and the predicted DTFT's row cosine and magnitude ratio.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from services.offline.plots import dtft_figure, recovered_figure, save_figure
from spf_core.analysis import SpectrumComparison
from spf_core.analytic import LinearSystem, closed_form_dtft, train_spf_on_system
from spf_core.fixed_dataset import collect, train_fixed
from spf_core.fourier import recover_states
from spf_core.prediction_quality import compare_spectra, empirical_dtft

KS = (1, 2, 3, 4, 5)


def normalise_window(x: np.ndarray) -> np.ndarray:
    """The authors' plot normalisation: per dimension, minus the mean over the window, over the norm."""
    ok = ~np.isnan(x).any(1)
    out = np.full_like(x, np.nan)
    centred = x[ok] - x[ok].mean(0)
    out[ok] = centred / np.maximum(np.linalg.norm(centred, axis=0), 1e-12)
    return out


def recoveries(aux, states: np.ndarray, actions: np.ndarray) -> dict[int, np.ndarray]:
    """{k: estimate of states[t] from the prediction at t-k}, NaN where t < k."""
    cfg = aux.cfg
    aux.eval()
    with torch.no_grad():
        re, im = aux.predict(torch.as_tensor(states[:-1], dtype=torch.float32),
                             torch.as_tensor(actions, dtype=torch.float32))
    seqs = np.stack([recover_states(r, i, cfg.gamma, cfg.L) for r, i in zip(re.double().numpy(), im.double().numpy())])
    out = {}
    for k in KS:
        est = np.full(states.shape, np.nan)
        est[k:] = seqs[: len(states) - k, k - 1]
        out[k] = est
    return out


def recovery_errors(true: np.ndarray, rec: dict[int, np.ndarray], std: float) -> dict[str, float]:
    return {f"k{k}": float(np.nanmean(np.abs(rec[k] - true)) / std) for k in KS}


def oscillator_case(distance: str, projection: bool, updates: int) -> dict:
    gamma, L = 0.9, 64
    system = LinearSystem()
    aux, _, _ = train_spf_on_system(system, distance, projection, updates, seed=0, gamma=gamma, L=L, edge_rows=8)
    states = system.episode(np.array([1.5, 0.0]), 60)
    actions = np.zeros((60, 1), np.float32)
    rec = recoveries(aux, states, actions)
    t_re, t_im = closed_form_dtft(system.A, states[:-1], gamma, L)
    aux.eval()
    with torch.no_grad():
        p_re, p_im = (x.double().numpy() for x in aux.predict(torch.as_tensor(states[:-1], dtype=torch.float32),
                                                              torch.zeros(60, 1)))
    fit = compare_spectra(p_re, p_im, t_re, t_im, 8)
    spectrum = SpectrumComparison(0, 60, t_re[0] + 1j * t_im[0], p_re[0] + 1j * p_im[0], L, gamma)
    return {"states": states, "rec": rec, "spectrum": spectrum, "fit": fit, "std": float(states.std()),
            "title": f"damped oscillator, {distance}{'' if projection else ', no projection'}"}


def real_case(env: str, distance: str, updates: int, train, test) -> dict:
    r = train_fixed(env, "small", distance, updates, train, test, seed=0)
    aux = r["aux"]
    ep = max(test, key=lambda e: len(e.obs))
    T = min(len(ep.obs), 300)
    states = np.concatenate([ep.obs[:T], ep.next_obs[T - 1:T]])
    rec = recoveries(aux, states, np.clip(ep.act[:T], -1, 1))
    re, im = empirical_dtft(ep.next_obs.astype(np.float64), aux.cfg.gamma, aux.cfg.L)
    t0 = max(0, len(ep.obs) - 200 - 1)  # the last 200 states of the episode, as the paper draws it
    aux.eval()
    with torch.no_grad():
        p_re, p_im = (x.double().numpy()[0] for x in aux.predict(torch.as_tensor(ep.obs[t0:t0 + 1]),
                                                                 torch.as_tensor(np.clip(ep.act[t0:t0 + 1], -1, 1))))
    spectrum = SpectrumComparison(t0, len(ep.obs) - t0, re[t0] + 1j * im[t0], p_re + 1j * p_im, aux.cfg.L,
                                  aux.cfg.gamma)
    fit = compare_spectra(p_re[None], p_im[None], re[t0:t0 + 1], im[t0:t0 + 1], aux.cfg.edge_rows)
    return {"states": states, "rec": rec, "spectrum": spectrum, "fit": fit, "std": float(states.std(0).mean()),
            "title": f"{env} (fixed dataset, {updates} updates), {distance}",
            "heldout": {k: round(v, 4) for k, v in r.items() if k.startswith("future_")}}


def draw(case: dict, name: str, out: Path, dims) -> dict:
    states, rec = case["states"], case["rec"]
    save_figure(recovered_figure(states, rec, dims, f"recovered states: {case['title']}"),
                out / f"{name}_recovered.png")
    norm_rec = {k: normalise_window(v) for k, v in rec.items()}
    save_figure(recovered_figure(normalise_window(states), norm_rec, dims,
                                 f"recovered states, normalised as the authors plot them: {case['title']}",
                                 normalised=True), out / f"{name}_recovered_normalised.png")
    save_figure(dtft_figure(case["spectrum"], dims, f"|DTFT| true vs predicted: {case['title']}"),
                out / f"{name}_dtft.png")
    fit = case["fit"]
    row = {"case": case["title"], "recovered_error_over_std": recovery_errors(states, rec, case["std"]),
           **{k: round(v, 4) for k, v in fit.metrics().items()}}
    if "heldout" in case:
        row["heldout_fit"] = case["heldout"]
    return row


def markdown(rows: list[dict]) -> str:
    head = "| case | err/std k=1 | k=2 | k=3 | k=4 | k=5 | row cos edge | mid | row 0 | \\|pred\\|/\\|true\\| |\n"
    head += "|---|---|---|---|---|---|---|---|---|---|\n"
    for r in rows:
        e = r["recovered_error_over_std"]
        head += (f"| {r['case']} | " + " | ".join(f"{e[f'k{k}']:.3f}" for k in KS) +
                 f" | {r['future_cos_edge']:.3f} | {r['future_cos_mid']:.3f} | {r['future_cos_row0']:.3f} | "
                 f"{r['future_mag_ratio']:.3f} |\n")
    return head


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("docs/figures"))
    p.add_argument("--results", type=Path, default=Path("docs/results"))
    p.add_argument("--env", default="HalfCheetah-v5")
    p.add_argument("--updates", type=int, default=3000, help="aux updates on the real task's fixed dataset")
    args = p.parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    args.results.mkdir(parents=True, exist_ok=True)
    rows = []
    for distance, projection in (("mse", False), ("cosine", True)):
        case = oscillator_case(distance, projection, 6000)
        rows.append(draw(case, f"fidelity_oscillator_{distance}", args.out, [0, 1]))
    train, test = collect(args.env, 20, 0), collect(args.env, 4, 1000)
    for distance in ("cosine", "mse"):
        case = real_case(args.env, distance, args.updates, train, test)
        rows.append(draw(case, f"fidelity_{args.env.split('-')[0].lower()}_{distance}", args.out, [0, 1, 8, 9]))
    (args.results / "fidelity.json").write_text(json.dumps(rows, indent=1))
    (args.results / "fidelity.md").write_text(markdown(rows))
    print(markdown(rows))


if __name__ == "__main__":
    main()
