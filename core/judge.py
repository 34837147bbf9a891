"""Judging the data before the model (docs/trust.md).

Each check works on the correlation sums and their block replicates (:mod:`servoid.core.resample`),
so the batch CLI and the streaming service reach the same verdict on the same window. Each returns
its statistic and, when the data fail it, a :class:`Finding`: a status and a message naming the
cause and the remedy. Thresholds and the measurements behind them: docs/trust.md.

* :func:`lag_support` — every lag of a window rests on enough pairs (segments not too short).
* :func:`output_reach` — ``R_yr`` stands out of its own noise floor (``r`` reaches ``y``).
* :func:`excitation_rank` — ``r`` excites enough independent directions for the smallest horizon
  (persistent excitation; finer shortfalls show in the band).
* :func:`feedback` — ``r`` does not react to earlier ``y`` (the prewhitened cross-correlation of
  ``r`` with past ``y`` is zero).
* :func:`reference_spectrum_db` — where ``r`` has power: a model's response elsewhere is extrapolated.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from servoid.core.correlation import Correlations
from servoid.core.resample import Resampling, jackknife, simultaneous_multiplier

#: The longest lag of a window must rest on at least this fraction of the pairs of lag 0.
MIN_LAG_SUPPORT = 0.5
#: ``Σ R_yr² / Σ var(R_yr)`` over the lag window below this: ``r`` does not reach ``y``.
MIN_OUTPUT_SNR = 4.0
#: Eigenvalues of the ``R_rr`` Toeplitz matrix below this fraction of the largest are not excitation.
MIN_EXCITATION_EIGENVALUE = 1e-4

#: Feedback test: AR order of the prewhitening filter, its white-noise regularisation, the causal
#: Wiener–Hopf filter length, the past lags tested, the family-wise level and the smallest
#: correlation that counts (docs/trust.md, "Feedback").
FEEDBACK_AR_ORDER = 4
FEEDBACK_REGULARISATION = 0.01
FEEDBACK_CAUSAL_TAPS = 20
FEEDBACK_LAGS = 8
FEEDBACK_LEVEL = 0.999
FEEDBACK_MIN_CORRELATION = 0.03
#: ``r``'s power this far below its peak excites nothing (the same 40 dB the band is judged within).
UNEXCITED_DB = 40.0


def feedback_lag_window() -> tuple[int, int]:
    """Lags the feedback test reads: ``R_yr`` down to ``−(M + p)``, ``R_rr`` up to ``J + M + 2p``."""
    p, m, j = FEEDBACK_AR_ORDER, FEEDBACK_LAGS, FEEDBACK_CAUSAL_TAPS
    return -(m + p), j + m + 2 * p


@dataclass(frozen=True, slots=True)
class Finding:
    """Why the data cannot give a usable model: a status of :data:`~servoid.core.model.STATUSES` and
    a message that names the cause and the remedy."""

    status: str
    message: str
    details: dict[str, Any] = field(default_factory=dict)


# --- lag support ---------------------------------------------------------------------------------


def lag_support(corr: Correlations, tau0: int, tau1: int) -> float:
    """Smallest pair weight over ``[tau0, tau1]`` relative to lag 0's (1 = every lag fully supported)."""
    lags = corr.lags
    zero = int(np.flatnonzero(lags == 0)[0]) if (lags == 0).any() else None
    k = slice(tau0 - int(lags[0]), tau1 - int(lags[0]) + 1)
    ref = corr.pairs[zero] if zero is not None else corr.weight
    return float(corr.pairs[k].min() / ref) if ref > 0 else 0.0


def short_segments(corr: Correlations, tau0: int, tau1: int) -> Finding:
    mean_len = corr.samples / max(corr.segments, 1)
    support = lag_support(corr, tau0, tau1)
    return Finding("segments_too_short",
                   f"the data come in {corr.segments} segments of {mean_len:.0f} samples on average: lag "
                   f"{tau1} rests on {100 * support:.0f} % of the pairs of lag 0 (needs >= "
                   f"{100 * MIN_LAG_SUPPORT:.0f} %); fix the gaps (lost packets, a clock that jumps) or use a "
                   f"shorter --horizon", {"lag_support": support, "mean_segment_samples": mean_len})


# --- r reaches y -----------------------------------------------------------------------------------


def output_reach(res: Resampling, tau0: int, tau1: int) -> tuple[float, Finding | None]:
    """Signal-to-noise ratio of ``R_yr`` over ``[tau0, tau1]``: ``Σ R_yr² / Σ var_jackknife(R_yr)``.

    Under "``y`` independent of ``r``" it is about 1; a dead or mis-mapped sensor stays there.
    """
    reps = [res.replicate(i) for i in range(res.size)]
    if any(r is None for r in reps):
        return float("nan"), None
    _, sd = jackknife(np.array([r.at(tau0, tau1).r_yr for r in reps]))
    noise = float(np.sum(sd * sd))
    signal = float(np.sum(res.full.at(tau0, tau1).r_yr ** 2))
    snr = signal / noise if noise > 0 else float("inf")
    if snr >= MIN_OUTPUT_SNR:
        return snr, None
    return snr, Finding("output_not_excited",
                        f"r does not reach y: R_yr stands {snr:.2g}x above its noise floor (needs >= "
                        f"{MIN_OUTPUT_SNR:g}): is y the actuator's feedback (mapping), is the sensor alive, "
                        f"is the excitation large enough?", {"output_snr": snr})


# --- persistent excitation ------------------------------------------------------------------------


def excitation_rank(corr: Correlations, directions: int) -> int:
    """Numerical rank of the block Toeplitz matrix of ``R_rr`` covering ``directions`` dimensions:
    how many independent directions ``r`` excites (k sinusoids: 2k); eigenvalues below
    :data:`MIN_EXCITATION_EIGENVALUE` of the largest do not count (the per-lag estimate leaks ~1e-5)."""
    n_r = corr.channels[0]
    size = -(-directions // n_r)
    lag = np.arange(size)[:, None] - np.arange(size)[None, :]  # block (a, b): R_rr(a − b), R_rr(b − a)ᵀ above
    lagged = corr.r_rr[np.abs(lag) - corr.tau0]
    blocks = np.where((lag >= 0)[..., None, None], lagged, np.swapaxes(lagged, -1, -2))
    ev = np.linalg.eigvalsh(blocks.transpose(0, 2, 1, 3).reshape(size * n_r, size * n_r))
    return int(np.sum(ev > MIN_EXCITATION_EIGENVALUE * ev[-1])) if ev[-1] > 0 else 0


def reference_spectrum_db(corr: Correlations, count: int = 200) -> np.ndarray:
    """The power of ``r`` (its channels' auto-spectra summed) on :func:`servoid.core.lti.frequency_grid` ``(ts, count)``
    (``k`` · Nyquist / ``count``), in dB relative to its largest: a Blackman–Tukey estimate from ``R_rr`` at lags
    ``0 … τ1`` under a Hann lag window, one real FFT (docs/trust.md §9)."""
    lags = np.arange(corr.tau1 + 1)
    rr = np.trace(corr.r_rr[lags - corr.tau0], axis1=1, axis2=2)
    taper = 0.5 * (1 + np.cos(np.pi * lags / (corr.tau1 + 1))) * np.where(lags == 0, 1.0, 2.0)
    step = -(-len(lags) // (2 * count))  # the transform's length, a multiple of the grid's 2·count bins
    power = np.fft.rfft(taper * rr, n=2 * count * step).real[step::step][:count]
    peak = power.max()
    if not peak > 0:
        return np.full(count, -np.inf)
    with np.errstate(divide="ignore"):
        return 10 * np.log10(np.maximum(power, 0.0) / peak)


def not_exciting(rank: int, needed: int) -> Finding:
    return Finding("not_persistently_exciting",
                   f"r is not rich enough: it excites {rank} independent direction(s) where even a short horizon "
                   f"needs {needed} ((f+1)·n_u + 1 for f = 4); one sinusoid excites 2, k sinusoids 2k. Use broadband "
                   f"excitation (noise, a chirp over the band of interest, a square wave, PRBS)",
                   {"excitation_rank": rank, "needed": needed})


# --- feedback ------------------------------------------------------------------------------------


def _at(seq: np.ndarray, lo: int, lags: np.ndarray, symmetric: bool) -> np.ndarray:
    """``seq[τ]`` (``seq`` stored from lag ``lo``) at ``lags``; autocorrelations by symmetry beyond the window."""
    idx = np.abs(lags) - lo if symmetric else lags - lo
    return seq[idx]


def _whitened_ccf(corrs: list[Correlations]) -> np.ndarray:
    """``ρ_ij(−k)``, ``k = 1..M``: prewhitened correlation of ``r_j(t)`` with ``y_i(t−k)`` after the causal
    part explained by ``r_j``'s own autocorrelation is removed, for a stack of correlation sets on one lag
    window: shape ``(S, n_y, n_r, M)``."""
    p, m, taps = FEEDBACK_AR_ORDER, FEEDBACK_LAGS, FEEDBACK_CAUSAL_TAPS
    lo = corrs[0].tau0
    n_r, _, n_y = corrs[0].channels
    count = len(corrs)
    r_rr, r_yr, r_yy = (np.stack([getattr(c, name) for c in corrs]) for name in ("r_rr", "r_yr", "r_yy"))
    out = np.zeros((count, n_y, n_r, m))
    shifts = np.arange(p + 1)
    for j in range(n_r):
        rr = r_rr[:, :, j, j]
        col = _at(rr.T, lo, np.arange(p + 1), True).T.copy()  # (S, p + 1)
        col[:, 0] *= 1 + FEEDBACK_REGULARISATION
        live = col[:, 0] > 0
        col[~live, 0] = 1.0  # members without excitation: any filter; their ρ stays 0 below
        k = np.abs(np.arange(p)[:, None] - np.arange(p)[None, :])
        ar = np.linalg.solve(col[:, k], col[:, 1:p + 1, None])[..., 0]
        a = np.concatenate([np.ones((count, 1)), -ar], axis=1)
        aa = a[:, :, None] * a[:, None, :]  # (S, p + 1, p + 1)

        def filtered(seq, lags, symmetric):
            idx = lags[:, None, None] - shifts[None, :, None] + shifts[None, None, :]
            vals = _at(seq.T, lo, idx.reshape(-1), symmetric).T.reshape((count,) + idx.shape)
            return np.einsum("skil,sil->sk", vals, aa)

        g_rw = filtered(rr, np.arange(taps + m + 1), True)  # (S, taps + m + 1)
        t_idx = np.abs(np.arange(taps + 1)[:, None] - np.arange(taps + 1)[None, :])
        toeplitz = g_rw[:, t_idx] + 1e-9 * g_rw[:, :1, None] * np.eye(taps + 1)
        past_rw = g_rw[:, np.arange(1, m + 1)[:, None] + np.arange(taps + 1)[None, :]]  # γ(k + j)
        for i in range(n_y):
            c = filtered(r_yr[:, :, i, j], np.arange(-m, taps + 1), False)
            with np.errstate(all="ignore"):
                h = np.linalg.solve(toeplitz, c[:, m:, None])[..., 0]
            resid = c[:, :m][:, ::-1] - np.einsum("skt,st->sk", past_rw, h)  # lags −1 … −M
            g_yw = filtered(r_yy[:, :, i, i], np.array([0]), True)[:, 0]
            scale = np.sqrt(np.where((g_rw[:, 0] > 0) & (g_yw > 0), g_rw[:, 0] * g_yw, 0.0))
            ok = live & (scale > 0)
            out[ok, i, j] = resid[ok] / scale[ok, None]
    return out


def feedback(res: Resampling) -> tuple[dict[str, float], Finding | None]:
    """Ljung's feedback test in the correlation domain (module docstring; docs/trust.md).

    ``r`` is prewhitened with an AR(4) model fitted to ``R_rr`` (1 % white-noise regularisation, so
    that spectral nulls of the excitation do not blow the filter up), ``y`` with the same filter; the
    part of their cross-correlation that ``r``'s residual colour explains causally (a 20-tap
    Wiener–Hopf filter) is removed, and what is left at past lags ``−1 … −8`` must be zero. It is
    judged against its block-jackknife spread with a simultaneous 99.9 % bound, and must also be
    large enough to matter (|ρ| >= 0.03).
    """
    reps = [res.replicate(i) for i in range(res.size)]
    if any(r is None for r in reps):
        return {}, None
    every = _whitened_ccf([res.full.at(reps[0].tau0, reps[0].tau1), *reps])  # one lag window for the stack
    rho = every[0]
    dev, sd = jackknife(every[1:].reshape(len(reps), -1))
    flat = rho.reshape(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(sd > 0, np.abs(flat) / sd, 0.0)
    crit = simultaneous_multiplier(dev, FEEDBACK_LEVEL)
    worst = int(np.argmax(z))
    stats = {"feedback_z": float(z[worst]), "feedback_z_limit": crit, "feedback_correlation": float(flat[worst])}
    hits = (z > crit) & (np.abs(flat) >= FEEDBACK_MIN_CORRELATION)
    if not hits.any():
        return stats, None
    k = int(np.argmax(np.where(hits, np.abs(flat), 0)))
    i, j, lag = np.unravel_index(k, rho.shape)
    return stats, Finding(
        "reference_not_exogenous",
        f"r reacts to the measured output: r{j + 1} correlates with y{i + 1} {lag + 1} sample(s) earlier "
        f"(prewhitened ρ = {flat[k]:+.3f}, {z[k]:.1f} x its spread, limit {crit:.1f}); r must be an exogenous "
        f"excitation (e.g. an outer loop's setpoint in hover is feedback of the noise): excite with a signal "
        f"that does not depend on the flight (PX4 autotune, ArduPilot SystemID) and map that as r",
        stats)
