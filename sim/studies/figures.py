"""Figures of the paper's studies (matplotlib, Agg): the Monte Carlo Bode and pole figures, Table 1 over time."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from servoid.sim.studies import paper

FIG_DPI = 90
COLORS = {"corr": "tab:blue", "sopim": "tab:orange", "simpca": "tab:green", "moesp": "tab:purple",
          "pbsid": "tab:brown"}
LABELS = {"corr": "correlation method (ours)", "sopim": "SOPIM", "simpca": "SIMPCA", "moesp": "PO-MOESP (open loop)",
          "pbsid": "PBSID-opt"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_montecarlo_figures(result, out: Path) -> list[Path]:
    """``bode_tracking.png`` (Figs. 3-5: every run's |G| against the truth, one column per method),
    ``bode_compare.png`` (Fig. 6: median and 10-90 % band of every method) and ``poles.png``
    (Figs. 7-9: estimated poles of every run against the true ones, one panel per method)."""
    plt = _pyplot()
    methods = list(result.methods)
    f = result.freqs_hz
    truth = result.truth_amplitude
    pairs = ((0, 0, r"$|G_{\alpha\alpha}|$ (also $|G_{\beta\beta}|$)"), (1, 0, r"$|G_{\beta\alpha}|$ (cross)"))
    files = []

    def db(x):
        return 20 * np.log10(np.maximum(x, 1e-300))

    # Figs. 3-5: tracking.
    fig, axes = plt.subplots(2, len(methods), figsize=(3.3 * len(methods) + 0.6, 6.2), sharex=True, sharey="row",
                             squeeze=False)
    for col, m in enumerate(methods):
        r = result.methods[m]
        s = r.summary()
        for row, (i, j, label) in enumerate(pairs):
            ax = axes[row, col]
            for k in range(r.amplitude.shape[0]):
                if np.isfinite(r.amplitude[k]).all():
                    ax.semilogx(f, db(r.amplitude[k, :, i, j]), color=COLORS.get(m, "gray"), lw=0.5, alpha=0.35)
            ax.semilogx(f, db(truth[:, i, j]), color="red", lw=1.6, label="true")
            ax.grid(True, which="both", alpha=0.3)
            if row == 0:
                ax.set_title(f"{LABELS.get(m, m)}\nFR error median {s['fr_error_median']:.3f}", fontsize=9)
            if col == 0:
                ax.set_ylabel(f"{label} [dB]", fontsize=9)
            if row == 1:
                ax.set_xlabel("frequency [Hz]", fontsize=9)
    axes[0, 0].legend(fontsize=8, loc="lower left")
    fig.suptitle(f"Bode amplitude tracking, induction motor, {len(result.seeds)} Monte Carlo runs, "
                 f"N = {result.samples}", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    files.append(_save(fig, out / "bode_tracking.png", plt))

    # Fig. 6: comparison (median and 10-90 % band of |G_aa| in dB).
    fig, ax = plt.subplots(figsize=(7.5, 4.6))
    ax.semilogx(f, db(truth[:, 0, 0]), color="black", lw=1.3, ls="--", label="true", zorder=5)
    for m in methods:
        amp = result.methods[m].amplitude[:, :, 0, 0]
        amp = amp[np.isfinite(amp).all(axis=1)]
        if not len(amp):
            continue
        lo, med, hi = np.percentile(db(amp), [10, 50, 90], axis=0)
        ax.semilogx(f, med, color=COLORS.get(m, "gray"), lw=1.2, label=f"{LABELS.get(m, m)} (median)")
        ax.fill_between(f, lo, hi, color=COLORS.get(m, "gray"), alpha=0.15, lw=0)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel(r"$|G_{\alpha\alpha}|$ [dB]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Bode amplitude: median and 10-90 % band of the runs", fontsize=10)
    fig.tight_layout()
    files.append(_save(fig, out / "bode_compare.png", plt))

    # Figs. 7-9: poles.
    tp = result.truth_poles
    span = max(float(np.ptp(tp.real)), float(np.ptp(tp.imag)), 1e-3)
    cx, cy = float(np.mean(tp.real)), 0.0
    half = 0.75 * span
    fig, axes = plt.subplots(1, len(methods), figsize=(3.3 * len(methods) + 0.6, 3.9), sharey=True, squeeze=False)
    for ax, m in zip(axes[0], methods):
        p = result.methods[m].poles.reshape(-1)
        p = p[np.isfinite(p)]
        inside = (np.abs(p.real - cx) <= half) & (np.abs(p.imag - cy) <= half)
        ax.plot(p.real, p.imag, ".", color=COLORS.get(m, "gray"), ms=3, alpha=0.5, label="estimates")
        ax.plot(tp.real, tp.imag, "+", color="red", ms=12, mew=2, label="true")
        t = np.linspace(-math.pi, math.pi, 4000)
        ax.plot(np.cos(t), np.sin(t), color="gray", lw=0.6)
        ax.set_xlim(cx - half, cx + half)
        ax.set_ylim(cy - half, cy + half)
        ax.set_aspect("equal")
        ax.grid(True, alpha=0.3)
        s = result.methods[m].summary()
        ax.set_title(f"{LABELS.get(m, m)}\npole error median {s['pole_error_median']:.1e}"
                     f"{'' if inside.all() else f'; {int((~inside).sum())} of {len(p)} outside'}", fontsize=9)
        ax.set_xlabel("Re z", fontsize=9)
    axes[0, 0].set_ylabel("Im z", fontsize=9)
    axes[0, 0].legend(fontsize=8, loc="lower left")
    fig.suptitle(f"Poles (z-plane, ts = {result.ts:g} s) of {len(result.seeds)} runs against the true poles",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    files.append(_save(fig, out / "poles.png", plt))
    return files


def _save(fig, path: Path, plt) -> Path:
    fig.savefig(path, dpi=FIG_DPI)
    plt.close(fig)
    return path


def plot_table1(path: Path, contract: dict, rr_all: np.ndarray, lm_all: np.ndarray, crb: list[dict]) -> None:
    """Rr and Lm errors against time after the step: every run, their median, the paper's and the bound."""
    plt = _pyplot()
    t = np.array(contract["t"], float)
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.6), sharex=True)
    for ax, name, runs, key, ckey in ((axes[0], "Rr", rr_all, "rr_error_pct", "rr_std_pct"),
                                      (axes[1], "Lm", lm_all, "lm_error_pct", "lm_std_pct")):
        for row in runs:
            ax.semilogy(t, np.maximum(row, 1e-4), color="tab:blue", lw=0.5, alpha=0.3)
        ax.semilogy(t, np.maximum(np.median(runs, axis=0), 1e-4), "o-", color="tab:blue",
                    label="ours" + (f" (median of {len(runs)})" if len(runs) > 1 else ""))
        ax.semilogy(t, paper.PAPER_TABLE1[key], "s--", color="red", label="paper Table 1")
        ax.semilogy(t, [c[ckey] for c in crb], ":", color="black", label="Cramer-Rao bound (1 sigma)")
        ax.set_title(f"{name} error [%] after the speed step at 8 s", fontsize=10)
        ax.set_xlabel("t [s]")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    _save(fig, path, plt)
