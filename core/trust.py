"""Models a user can trust: judged data, structure chosen by held-out prediction, a calibrated band.

:func:`identify_window` is the identifier the CLI and the service call (docs/trust.md):

1. **Groups.** The window's blocks are merged into 8–20 groups, each at least twice the longest
   lag window tried (:mod:`servoid.core.resample`).
2. **Data.** Constant signals and ``r`` not reaching ``u`` (``insufficient_excitation``), lags not
   supported by the segments (``segments_too_short``), too few samples to judge
   (``insufficient_data``), ``r`` not reaching ``y`` (``output_not_excited``), ``r`` not persistently
   exciting for any horizon (``not_persistently_exciting``), ``r`` reacting to ``y``
   (``reference_not_exogenous``) — :mod:`servoid.core.judge`.
3. **Structure.** Every (horizon, order) candidate is fitted on the other folds' sums and predicts
   the held-out fold's ``R_yr`` from its ``R_ur`` over one common lag window, with the correlation
   initial state estimated on the training sums (nothing is re-estimated on held-out data). The
   score is the held-out relative squared error; the winner is the lowest order whose score is within
   one standard error (of the per-fold log ratio) of the best, then the shortest horizon — among those
   whose band can be judged (some frequency the lag window resolves within 40 dB of the gain's peak).
4. **Model.** One fit at the chosen structure on the whole window.
5. **Band.** The same fit on each delete-one-group replicate; the jackknife spread of magnitude
   [dB] and phase [deg] on a log frequency grid, widened to a *simultaneous* 95 % band (it covers the
   whole response at once, not frequency by frequency); pole spreads by matching replicate poles.
   Too wide (median half-width > 6 dB or 45° where the gain is within 40 dB of its peak), or the
   response as a whole too uncertain (jackknife standard error > 30 % of its size in the error norm),
   is ``uncertain``.
6. **Fit.** ``holdout_fit_pct`` = ``100 (1 − √(Σ‖e‖² / Σ‖R_yr‖²))`` over the held-out folds at the
   chosen structure; ``correlation_fit_pct`` is the in-sample residual (kept for compatibility).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.fft as sfft
import scipy.linalg
import scipy.signal
from scipy.optimize import linear_sum_assignment

from servoid.core.correlation import Correlations
from servoid.core.errors import DataShapeError
from servoid.core.judge import (Finding, excitation_rank, feedback, feedback_lag_window, lag_support, not_exciting,
                    output_reach, reference_spectrum_db, short_segments, MIN_LAG_SUPPORT, UNEXCITED_DB)
from servoid.core.lti import frequency_grid
from servoid.core.model import Band, Candidate, Model, Physical, Structure
from servoid.core.physical import AUTO_TEMPLATES, characteristics, check_template, choose_template, estimate_physical
from servoid.core.resample import Resampling, group_blocks, jackknife, simultaneous_multiplier
from servoid.core.sliding import WindowSums
from servoid.core.subspace import (NO_DYNAMICS, Fit, Projection, check_excitation, default_columns, fit_order,
                                   markov_parameters, no_dynamics, observability_powers, project)

#: Horizons tried by the automatic structure selection (about ×1.4 apart).
HORIZONS: tuple[int, ...] = (4, 6, 8, 11, 16, 22, 32, 45)
#: The persistent-excitation check asks for the directions of this horizon at most.
PE_HORIZON = 4


@dataclass(frozen=True, slots=True)
class TrustConfig:
    """How :func:`identify_window` judges, selects and bounds (defaults measured: docs/trust.md).

    horizons : candidate horizons when none is fixed; max_order : highest order tried;
    folds : held-out folds; min_groups / max_groups : groups of blocks for the resampling;
    level : band level; max_width_db / max_width_deg : widest usable band (median half-width);
    max_relative_se : largest usable standard error of the whole response relative to its size (the norm
        frequency-response errors are measured in: docs/trust.md §4);
    max_unexcited_share : largest share of the model's response (its size in the norm frequency-response errors are
        measured in) at frequencies ``r`` does not excite (its power more than 40 dB below its peak): there the
        model is extrapolated (docs/trust.md §9);
    min_data_at_onset : where the model's response starts (:data:`ONSET_SHARE` of its peak), a higher-order fit of the
        same correlations must show at least this share of that peak, or the model responds where the data show a
        delay (docs/trust.md §10);
    min_holdout_fit_pct : a model predicting held-out correlations worse than this is ``uncertain`` (0: no
        better than predicting zero; held-out blocks carry their own noise, so even the true model
        scores well below 100 % on short records);
    check_feedback : run the exogeneity test (off only when ``r`` is known to be exogenous).
    track_ratio : a judged model is kept between judgements (:func:`track`) while its prediction error on
        the new window stays within this multiple of its error on the window it was judged on.
    """

    horizons: tuple[int, ...] = HORIZONS
    max_order: int = 8
    folds: int = 5
    min_groups: int = 8
    max_groups: int = 20
    level: float = 0.95
    max_width_db: float = 6.0
    max_width_deg: float = 45.0
    max_relative_se: float = 0.3
    max_unexcited_share: float = 0.15
    min_data_at_onset: float = 0.1
    min_holdout_fit_pct: float = 0.0
    check_feedback: bool = True
    frequencies: int = 60
    track_ratio: float = 4.0


DEFAULT_TRUST = TrustConfig()

#: A response up to this factor beyond the frequencies ``r`` excites (a third of an octave) counts as measured: the
#: model continues what it fitted there; the paper's filtered noise, for one, has a null at Nyquist (docs/trust.md §9).
REACH_MARGIN = 1.25
#: A model's response starts at its first Markov parameter this large against the largest (docs/trust.md §10).
ONSET_SHARE = 0.4
#: Orders (denominator, numerator) of the correlation-domain ARX that reads the data's own onset: enough lags for
#: the delays of the loops of docs/trust.md §9 (up to 4.5 samples) and a second-order plant (§10).
ONSET_ARX = (8, 12)


@dataclass(frozen=True, slots=True)
class IdentifyOptions:
    """What to identify: ``order`` (int or ``"auto"``), ``horizon`` (int, or ``None``: chosen from the
    data with the order), ``estimate_d`` (feedthrough; default ``D = 0``), ``template`` (a name of
    :data:`servoid.core.physical.TEMPLATES`, ``"auto"``, or ``None``: no physical block) and
    ``fixed_params`` (known parameters of the template, ``((name, value), …)``: hashable, like the rest)."""

    order: int | str = "auto"
    horizon: int | None = None
    estimate_d: bool = False
    template: str | None = None
    fixed_params: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        _check_structure(self.order, self.horizon)
        _check_physical(self.template, self.fixed_params)

    def lag_window(self, n_r: int, n_u: int, n_y: int, config: TrustConfig = DEFAULT_TRUST) -> tuple[int, int]:
        return lag_window(n_r, n_u, n_y, self.horizon, config)


def _check_structure(order, horizon) -> None:
    if horizon is not None and (not isinstance(horizon, (int, np.integer)) or isinstance(horizon, bool) or horizon < 2):
        raise DataShapeError(f"horizon must be an integer >= 2, got {horizon!r}")
    if order != "auto" and (not isinstance(order, (int, np.integer)) or isinstance(order, bool) or order < 1):
        raise DataShapeError(f"order must be a positive integer or 'auto', got {order!r}")
    if order != "auto" and horizon is not None and order >= horizon:
        raise DataShapeError(f"order ({order}) must be smaller than horizon ({horizon})")
    if order != "auto" and horizon is None and order >= max(HORIZONS):
        raise DataShapeError(f"order ({order}) must be smaller than the largest horizon tried ({max(HORIZONS)}); "
                             f"give --horizon")


def _check_physical(name, fixed) -> None:
    if name is None:
        if fixed:
            raise DataShapeError("fixed parameters need a template")
        return
    if not isinstance(fixed, tuple) or not all(isinstance(p, tuple) and len(p) == 2 and isinstance(p[0], str)
                                               for p in fixed):
        raise DataShapeError(f"fixed_params must be ((name, value), ...), got {fixed!r}")
    names = [k for k, _ in fixed]
    if len(set(names)) != len(names):
        raise DataShapeError(f"fixed parameters named twice: {', '.join(sorted(names))}")
    check_template(name, dict(fixed))


def window_length(horizon: int, n_r: int, n_u: int, n_y: int) -> int:
    """Lags ``f + j`` of one horizon's window ``[−f, j − 1]``."""
    return horizon + default_columns(horizon, n_r, n_u, n_y)


def lag_window(n_r: int, n_u: int, n_y: int, horizon: int | None = None,
               config: TrustConfig = DEFAULT_TRUST) -> tuple[int, int]:
    """Lags the sums must cover for :func:`identify_window` (every candidate horizon and the judgement)."""
    return lags_of(config.horizons if horizon is None else (horizon,), n_r, n_u, n_y)


def lags_of(horizons: tuple[int, ...], n_r: int, n_u: int, n_y: int) -> tuple[int, int]:
    """Lags the judgement and fits of ``horizons`` read (:func:`lag_window` of those horizons)."""
    lo_fb, hi_fb = feedback_lag_window()
    return min(-max(horizons), lo_fb), max(max(window_length(f, n_r, n_u, n_y) - f - 1 for f in horizons), hi_fb)


@dataclass(frozen=True, slots=True, eq=False)
class Verdict:
    """What :func:`identify_window` found before fitting: usable horizons, groups, test statistics."""

    horizons: tuple[int, ...]
    resampling: Resampling | None
    finding: Finding | None
    stats: dict = field(default_factory=dict)
    reference_db: np.ndarray | None = None  # r's power on frequency_grid(ts), dB from its peak


def _plan(window: WindowSums, horizons: tuple[int, ...], config: TrustConfig):
    """Horizons the data can judge, and the groups; or the finding that stops everything."""
    full = window.correlations()
    n_r, n_u, n_y = window.layout.n_r, window.layout.n_u, window.layout.n_y
    per_block = sorted(window.samples_per_block().items())
    total = sum(n for _, n in per_block)
    supported = [f for f in horizons if lag_support(full, -f, window_length(f, n_r, n_u, n_y) - f - 1)
                 >= MIN_LAG_SUPPORT]
    if not supported and full.segments > 1:
        f = min(horizons)
        return full, (), None, short_segments(full, -f, window_length(f, n_r, n_u, n_y) - f - 1)
    for count in range(len(supported), 0, -1):
        usable = tuple(supported[:count])
        longest = window_length(usable[-1], n_r, n_u, n_y)
        groups = group_blocks(per_block, 2 * longest, config.max_groups)
        if len(groups) >= config.min_groups:
            return full, usable, Resampling.of(window, groups, config.folds, lags_of(usable, n_r, n_u, n_y)), None
    f = supported[0] if supported else min(horizons)
    longest = window_length(f, n_r, n_u, n_y)
    return full, (), None, Finding(
        "insufficient_data",
        f"{total} samples are too few to judge a model: the lag window of horizon {f} is {longest} lags, and the "
        f"data must split into >= {config.min_groups} groups of >= {2 * longest} samples (>= "
        f"{config.min_groups * 2 * longest} samples in all); record longer", {"samples": total})


def judge(window: WindowSums, horizons: tuple[int, ...], config: TrustConfig = DEFAULT_TRUST) -> Verdict:
    """Steps 1–2 of the module docstring."""
    full, usable, res, finding = _plan(window, horizons, config)
    if finding is not None:
        if finding.status != "segments_too_short":
            why = check_excitation(full)
            if why:
                finding = Finding("insufficient_excitation", why)
        return Verdict((), None, finding)
    why = check_excitation(full)
    if why:
        return Verdict((), res, Finding("insufficient_excitation", why))
    n_r, n_u, n_y = window.layout.n_r, window.layout.n_u, window.layout.n_y
    stats: dict = {"groups": res.size}
    reach = [output_reach(res, -f, window_length(f, n_r, n_u, n_y) - f - 1) for f in usable]
    snr, finding = max(reach, key=lambda item: item[0])
    stats["output_snr"] = snr
    if finding:
        return Verdict((), res, finding, stats)
    reference = reference_spectrum_db(full)
    if config.check_feedback:
        fb, finding = feedback(res)
        stats.update(fb)
        if finding:
            return Verdict(usable, res, finding, stats, reference)
    # Gross poverty only (a few sinusoids), counted over the longest lag span tried, so that a slow but
    # broadband excitation counts all it excites: full rank at every size is too much to ask (the paper's
    # Butterworth noise has a spectral null at Nyquist that costs a few directions without harming the fit).
    needed = (PE_HORIZON + 1) * n_u + 1
    rank = excitation_rank(full, max(needed, (max(usable) + 1) * n_u + 1))
    stats["excitation_rank"] = rank
    if rank < needed:
        return Verdict((), res, not_exciting(rank, needed), stats)
    return Verdict(usable, res, None, stats, reference)


# --- structure selection --------------------------------------------------------------------------


def _orders(horizon: int, n_y: int, max_order: int) -> list[int]:
    return [n for n in range(1, max_order + 1) if n < horizon and n <= horizon * n_y - n_y]


def _held_out_errors(fit: Fit, train: tuple, held: tuple) -> np.ndarray:
    """``‖R_yr − R̂_yr‖²`` per fold: the held-out ``R_yr`` against the model driven by the held-out ``R_ur``,
    with the correlation initial state estimated on the training sums (step 3; compiled loops,
    :func:`servoid.core.kernels.held_out_errors`)."""
    from servoid.core.kernels import held_out_errors  # numba loads with the first fit (docs/dependencies.md)

    return held_out_errors(fit.a, fit.b, fit.c, fit.d, fit.valid, *train, *held)


@dataclass(frozen=True, slots=True, eq=False)
class Selection:
    """Held-out scores of every candidate ``(f, n)``: per-fold errors and target energies."""

    errors: dict[tuple[int, int], np.ndarray]
    targets: np.ndarray
    train: tuple = ()
    held: tuple = ()
    trains: tuple = ()
    span_scores: dict = field(default_factory=dict)  # scores over a longer lag window (cross_validate's span)
    fits: dict = field(default_factory=dict)  # (f, n) → the candidate's fit on every training fold

    def score(self, key) -> float:
        return float(self.errors[key].sum() / self.targets.sum())

    def holdout_fit_pct(self, key) -> float:
        s = self.score(key)
        return 100.0 * (1.0 - math.sqrt(s)) if np.isfinite(s) else float("-inf")


def cross_validate(res: Resampling, candidates: dict[int, list[int]], estimate_d: bool,
                   span: int | None = None) -> Selection:
    """Held-out errors of every ``{horizon: [orders]}`` candidate over the folds (step 3), all folds of a
    candidate in one stacked fit, over the lag window of the longest candidate horizon. ``span``: a longer
    horizon whose lag window the candidates are also scored over (``Selection.span_scores``: a reused
    structure against its search, which scored it there)."""
    f_max = max(candidates)
    n_r, n_u, n_y = res.full.channels

    def lags(f: int) -> slice:
        return slice(-f - res.full.tau0, window_length(f, n_r, n_u, n_y) - f - res.full.tau0)

    folds = [res.fold(k) for k in range(res.folds)]
    folds = [(t, h) for t, h in folds if t is not None and h is not None]
    trains = [t for t, _ in folds]

    def cut(f: int) -> tuple[tuple, tuple]:
        k = lags(f)
        return ((np.stack([t.r_ur[k] for t in trains]), np.stack([t.r_yr[k] for t in trains])),
                (np.stack([h.r_ur[k] for _, h in folds]), np.stack([h.r_yr[k] for _, h in folds])))

    train, held = cut(f_max)
    targets = np.sum(held[1] ** 2, axis=(1, 2, 3))
    longer = cut(span) if span is not None and span > f_max else None
    errors, span_scores, fits = {}, {}, {}
    for f, orders in candidates.items():
        try:
            proj = project(trains, f, hu_singular_values=False)
        except np.linalg.LinAlgError:
            proj = None
        for n in orders:
            fit = None if proj is None else fit_order(proj, n, estimate_d)
            errors[(f, n)] = np.full(len(folds), np.inf) if fit is None else _held_out_errors(fit, train, held)
            if fit is not None:
                fits[(f, n)] = fit
            if longer is not None:
                err = np.inf if fit is None else _held_out_errors(fit, *longer).sum()
                span_scores[(f, n)] = float(err / np.sum(longer[1][1] ** 2))
    return Selection(errors, targets, train, held, tuple(trains), span_scores, fits)


def _as_fit(model: Model, n_r: int) -> Fit:
    n = model.order
    return Fit(model.a[None], model.b[None], model.c[None], model.d[None], np.zeros((1, n, n_r)),
               np.full(1, np.nan), np.ones(1, bool))


def holdout_fit_pct(selection: Selection, fold_models) -> float:
    """Held-out fit [%] of one model per fold (e.g. a physical template fitted to each training fold's
    model) on the same held-out folds and lags as the structure's score (step 6)."""
    n_r = selection.held[1].shape[-1]
    err = 0.0
    for k, m in enumerate(fold_models):
        if m is None:
            return float("-inf")
        one = lambda arrays: tuple(a[k:k + 1] for a in arrays)  # noqa: E731
        err += float(_held_out_errors(_as_fit(m, n_r), one(selection.train), one(selection.held))[0])
    s = err / float(selection.targets.sum())
    return 100.0 * (1.0 - math.sqrt(s)) if np.isfinite(s) else float("-inf")


def judgeable(res: Resampling, fits: Fit | None, horizon: int, config: TrustConfig = DEFAULT_TRUST) -> bool:
    """Whether a candidate's band could be judged (docs/trust.md §3, "Judgeable"): some frequency its lag window
    resolves where its gain (its first valid fold's fit in ``fits``) is within 40 dB of its peak."""
    if fits is None or not fits.valid.any():
        return False
    ts = res.full.ts
    freqs = frequency_grid_log(ts, config.frequencies)
    mag = _mag_phase(_response(fits, ts, freqs)[int(np.flatnonzero(fits.valid)[0])])[0]
    return bool(_judged(freqs, mag, lowest_resolved_hz(res, horizon)).any())


def choose(selection: Selection, can_judge=lambda key: True) -> tuple[tuple[int, int], str, list[tuple[int, int]]]:
    """The simplest candidate whose held-out error is within one standard error of the best (per-fold log
    ratios): the lowest order, then the shortest horizon, the first whose band ``can_judge`` (:func:`judgeable`;
    docs/trust.md §3, "Judgeable") or, if none, the simplest. Also returns all the candidates within one
    standard error (the data cannot tell them apart: the band spans them)."""
    finite = {k: v for k, v in selection.errors.items() if np.isfinite(v).all() and (v > 0).all()}
    if not finite:
        return min(selection.errors, key=selection.score), "no candidate predicted every fold", []
    best = min(finite, key=selection.score)
    ref = np.log(finite[best])
    close = []
    for key, err in finite.items():
        ratio = np.log(err) - ref
        se = ratio.std(ddof=1) / math.sqrt(len(ratio)) if len(ratio) > 1 else 0.0
        if ratio.mean() <= se:
            close.append(key)
    simplest_first = sorted(close, key=lambda k: (k[1], k[0]))
    pick = next((k for k in simplest_first if can_judge(k)), simplest_first[0])
    reason = (f"lowest held-out error: horizon {best[0]}, order {best[1]} (score {selection.score(best):.4g}); "
              f"horizon {pick[0]}, order {pick[1]} (score {selection.score(pick):.4g}) is the simplest of the "
              f"{len(close)} candidates within one standard error of it" if pick != best else
              f"lowest held-out error (score {selection.score(best):.4g}); "
              + ("no other candidate is within one standard error" if len(close) == 1 else
                 f"the simplest of the {len(close)} candidates within one standard error"))
    return pick, reason, close


# --- the band ------------------------------------------------------------------------------------


def frequency_grid_log(ts: float, count: int, decades: float = 3.0) -> np.ndarray:
    """``count`` log-spaced frequencies over the last ``decades`` below Nyquist [Hz]."""
    nyquist = 0.5 / ts
    return np.logspace(math.log10(nyquist) - decades, math.log10(nyquist), count)


def _response(fit: Fit, ts: float, freqs: np.ndarray) -> np.ndarray:
    """Frequency responses of a stack of fits: ``(S, F, n_y, n_u)`` complex."""
    z = np.exp(2j * np.pi * freqs * ts)
    n = fit.order
    with np.errstate(all="ignore"):
        res = z[None, :, None, None] * np.eye(n) - fit.a[:, None]
        rhs = np.broadcast_to(fit.b[:, None].astype(complex), res.shape[:2] + fit.b.shape[1:])
        return fit.c[:, None] @ np.linalg.solve(res, rhs) + fit.d[:, None]


def _mag_phase(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with np.errstate(divide="ignore"):
        return 20 * np.log10(np.abs(g)), np.degrees(np.angle(g))


def _wrap(deg: np.ndarray) -> np.ndarray:
    return (deg + 180.0) % 360.0 - 180.0


def _poles(a: np.ndarray) -> np.ndarray:
    p = np.linalg.eigvals(a).astype(complex)
    return p[np.lexsort((np.abs(p), np.abs(np.angle(p))))]


def proj_columns(res: Resampling, horizon: int) -> int:
    n_r, n_u, n_y = res.full.channels
    return default_columns(horizon, n_r, n_u, n_y)


def lowest_resolved_hz(res: Resampling, horizon: int) -> float:
    """The lowest frequency a horizon's lag window spans a period of, ``1/((horizon + columns)·ts)`` [Hz]."""
    return 1.0 / ((horizon + proj_columns(res, horizon)) * res.full.ts)


def replicate_fits(res: Resampling, horizon: int, order: int, estimate_d: bool) -> Fit | None:
    """The chosen structure fitted on every delete-one-group replicate (step 5), one stacked fit."""
    reps = [res.replicate(i) for i in range(res.size)]
    reps = [r for r in reps if r is not None]
    try:
        return fit_order(project(reps, horizon, hu_singular_values=False), order, estimate_d) if reps else None
    except np.linalg.LinAlgError:
        return None


def _judged(freqs: np.ndarray, mag_db: np.ndarray, f_low_hz: float) -> np.ndarray:
    """Where a band is judged, per entry ``(F, n_y, n_u)``: the gain within 40 dB of its peak, at frequencies
    the lag window spans a period of (``≥ f_low_hz``)."""
    return (mag_db >= np.nanmax(mag_db, axis=0, keepdims=True) - 40.0) & (freqs >= f_low_hz)[:, None, None]


def _relative_se(freqs: np.ndarray, g0: np.ndarray, replicates: np.ndarray, ts: float) -> float:
    """The jackknife standard error of the response ``g0 (F, n_y, n_u)`` over its size, in the norm of
    :func:`servoid.core.lti.frequency_response_error` (docs/trust.md §4, "The response as a whole"): on the
    band's log grid each frequency weighs its spacing (``∝ f``), from the error grid's first frequency
    (Nyquist/200) up, so that the sums approximate the error grid's."""
    spacing = np.where(freqs >= frequency_grid(ts)[0] * (1 - 1e-9), freqs, 0.0)[:, None, None]
    with np.errstate(all="ignore"):
        variance = jackknife(replicates.real)[1] ** 2 + jackknife(replicates.imag)[1] ** 2
        out = float(np.sqrt(np.sum(spacing * variance) / np.sum(spacing * np.abs(g0) ** 2)))
    return out if math.isfinite(out) else float("inf")


def band(res: Resampling, fit: Fit, horizon: int, estimate_d: bool, ts: float,
         config: TrustConfig = DEFAULT_TRUST, alternatives=(), fits: Fit | None = None) -> tuple[Band | None, int]:
    """The simultaneous band of ``fit`` (a stack of one) from delete-one-group refits (step 5; ``fits``, or
    computed here), widened to contain the responses of the ``alternatives`` (structures the held-out data
    could not tell apart from the chosen one); also how many refits failed."""
    freqs = frequency_grid_log(ts, config.frequencies)
    g0 = _response(fit, ts, freqs)[0]
    mag0, ph0 = _mag_phase(g0)
    p0 = _poles(fit.a[0])
    if fits is None:
        fits = replicate_fits(res, horizon, fit.order, estimate_d)
    if fits is None:
        return None, res.size
    keep = np.flatnonzero(fits.valid)
    failed = res.size - len(keep)
    if len(keep) < 3:
        return None, failed
    g = _response(fits, ts, freqs)[keep]
    mag, ph = _mag_phase(g)
    relative_se = _relative_se(freqs, g0, g, ts)
    d_mag, sd_mag = jackknife(mag - mag0)
    d_ph, sd_ph = jackknife(_wrap(ph - ph0))
    count = len(keep)
    dev = np.concatenate([d_mag.reshape(count, -1), d_ph.reshape(count, -1)], axis=1)
    dev = np.where(np.isfinite(dev), dev, 0.0)
    c = simultaneous_multiplier(dev, config.level)
    lo_m, hi_m, lo_p, hi_p = mag0 - c * sd_mag, mag0 + c * sd_mag, -c * sd_ph, c * sd_ph
    projections: dict[int, Projection] = {}  # one projection per horizon: alternatives share them
    for f_alt, n_alt in alternatives:
        if f_alt not in projections:
            projections[f_alt] = project(res.full, f_alt, hu_singular_values=False)
        alt = fit_order(projections[f_alt], n_alt, estimate_d)
        if alt is None or not alt.valid[0]:
            continue
        m_alt, p_alt = _mag_phase(_response(alt, ts, freqs)[0])
        dp = _wrap(p_alt - ph0)
        lo_m, hi_m = np.fmin(lo_m, m_alt), np.fmax(hi_m, m_alt)
        lo_p, hi_p = np.fmin(lo_p, dp), np.fmax(hi_p, dp)
    lo_p, hi_p = np.maximum(lo_p, -180.0), np.minimum(hi_p, 180.0)
    half_m, half_p = (hi_m - lo_m) / 2, (hi_p - lo_p) / 2
    judged = _judged(freqs, mag0, lowest_resolved_hz(res, horizon))
    poles = []
    for i in keep:
        pi = _poles(fits.a[i])
        rows, cols = linear_sum_assignment(np.abs(p0[:, None] - pi[None, :]))
        matched = np.empty_like(p0)
        matched[rows] = pi[cols]
        poles.append(matched)
    _, sd_re = jackknife(np.array([p.real for p in poles]))
    _, sd_im = jackknife(np.array([p.imag for p in poles]))
    width_db = float(np.median(half_m[judged])) if judged.any() else float("inf")
    width_deg = float(np.median(half_p[judged])) if judged.any() else float("inf")
    method = f"block-jackknife, simultaneous ({count} replicates)"
    if alternatives:
        method += f", spanning {len(alternatives)} equally good structure(s)"
    out = Band(config.level, method, freqs, mag0, lo_m, hi_m, ph0, ph0 + lo_p, ph0 + hi_p,
               np.stack([sd_re, sd_im], axis=1), width_db, width_deg, count, relative_se)
    return out, failed


# --- the identifier ------------------------------------------------------------------------------


def identify_window(window: WindowSums, *, order: int | str = "auto", horizon: int | None = None,
                    estimate_d: bool = False, config: TrustConfig = DEFAULT_TRUST,
                    structure: Structure | None = None, point: Correlations | None = None,
                    template: str | None = None, fixed_params: dict[str, float] | None = None) -> Model:
    """Judge, select, fit and bound one window (module docstring). Never raises on weak data.

    ``horizon``/``order`` fix the structure (``None``/``"auto"``: chosen from the data);
    ``structure`` reuses an earlier selection (the service re-runs the search only now and then: its
    ``reason`` says so); ``point`` are the correlations the final model is fitted on when they are
    not the window's own (exponential forgetting in the service; the judgement and the band still
    come from the window's blocks). Every model with matrices carries its ``characteristics`` (bandwidth,
    phase delay); ``template`` (a name of :data:`servoid.core.physical.TEMPLATES` or ``"auto"``) adds its
    ``physical`` block, ``fixed_params`` holding known parameters (docs/physical.md).
    """
    if template is not None:
        check_template(template, fixed_params)
    model = _identify_window(window, order=order, horizon=horizon, estimate_d=estimate_d, config=config,
                             structure=structure, point=point, template=template, fixed_params=fixed_params)
    if template is not None and model.physical is None:
        model = replace(model, physical=Physical(template, "not_identified", {},
                                                 message=f"no model to fit ({model.status}): {model.message}"))
    return model


def _covers(window: WindowSums, lags: tuple[int, int]) -> bool:
    return window.tau0 <= lags[0] and lags[1] <= window.tau1


def _identify_window(window: WindowSums, *, order: int | str = "auto", horizon: int | None = None,
                    estimate_d: bool = False, config: TrustConfig = DEFAULT_TRUST,
                    structure: Structure | None = None, point: Correlations | None = None,
                    template: str | None = None, fixed_params: dict[str, float] | None = None) -> Model:
    n_r, n_u, n_y = window.layout.n_r, window.layout.n_u, window.layout.n_y
    fixed_how, fixed_reason = "fixed", "fixed by the caller"
    if structure is not None:
        horizon, order, fixed_how, fixed_reason = structure.horizon, structure.order, "reused", structure.reason
    _check_structure(order, horizon)
    horizons = config.horizons if horizon is None else (int(horizon),)
    if order != "auto":
        horizons = tuple(f for f in horizons if f > order) or (int(order) + 1,)
    lo, hi = lag_window(n_r, n_u, n_y, None if horizon is None else int(horizon), config)
    if not _covers(window, (lo, hi)):
        raise DataShapeError(f"window sums cover lags [{window.tau0}, {window.tau1}], identification needs "
                             f"[{lo}, {hi}]")
    ts = window.ts
    verdict = judge(window, horizons, config)
    info = dict(verdict.stats)
    if verdict.resampling is None or not verdict.horizons:
        full = window.correlations()
        return Model.failed(verdict.finding.status, verdict.finding.message, ts=ts, n_u=n_u, n_y=n_y, method="corr",
                            info={**info, "samples": full.samples, "segments": full.segments})
    res = verdict.resampling
    candidates = {f: ([int(order)] if order != "auto" else _orders(f, n_y, config.max_order))
                  for f in verdict.horizons}
    candidates = {f: ns for f, ns in candidates.items() if ns}
    if not candidates:
        return Model.failed("ill_conditioned", f"order {order} does not fit horizon {horizon}", ts=ts, n_u=n_u,
                            n_y=n_y, method="corr", info=info)
    span, score_then = None, math.nan  # a reused structure's search: the longest horizon it scored, its score then
    if structure is not None:
        span = max((c.horizon for c in structure.candidates
                    if _covers(window, lag_window(n_r, n_u, n_y, c.horizon, config))), default=None)
        score_then = next((c.score for c in structure.candidates if (c.horizon, c.order) == (horizon, order)),
                          math.nan)
    selection = cross_validate(res, candidates, estimate_d, span)
    close: list = []
    if horizon is None or order == "auto":
        (f, n), reason, close = choose(selection, lambda k: judgeable(res, selection.fits.get(k), k[0], config))
        how = "holdout"
    else:
        f, n = int(horizon), int(order)
        reason, how = fixed_reason, fixed_how
    if structure is not None:  # the band spans what the search could not tell apart, on this window too
        close = [(c.horizon, c.order) for c in structure.candidates if c.close and c.order < c.horizon
                 and _covers(window, lag_window(n_r, n_u, n_y, c.horizon, config))]
    alternatives = [k for k in close if k != (f, n)]
    chosen = (Structure(f, n, how, structure.candidates, reason) if structure is not None else
              Structure(f, n, how, tuple(Candidate(k[0], k[1], selection.score(k), k in close)
                                         for k in sorted(selection.errors)), reason))
    full = res.full if point is None else point
    proj = project(full, f)
    fit = fit_order(proj, n, estimate_d)
    sv = proj.singular_values[0]
    hu = proj.hu_singular_values[0]
    info.update(horizon=f, columns=proj.columns, tau0=proj.tau0, tau1=proj.tau0 + proj.horizon + proj.columns - 1,
                samples=full.samples, segments=full.segments, hu_condition=float(hu[0] / max(hu[-1], 1e-300)))
    if no_dynamics(proj):
        return Model.failed("ill_conditioned", NO_DYNAMICS, ts=ts, n_u=n_u, n_y=n_y, method="corr",
                            singular_values=sv, info=info, structure=chosen)
    if fit is None or not fit.valid[0]:
        return Model.failed("ill_conditioned", f"the fit at horizon {f}, order {n} failed numerically", ts=ts,
                            n_u=n_u, n_y=n_y, method="corr", singular_values=sv, info=info, structure=chosen)
    holdout = selection.holdout_fit_pct((f, n))
    bare = Model(fit.a[0], fit.b[0], fit.c[0], fit.d[0], ts)
    info.update(excitation_reach(bare, verdict.reference_db))
    info.update(response_onset(bare, full.at(proj.tau0, int(full.lags[-1]))))
    if score_then > 0:
        info["score_ratio"] = selection.span_scores.get((f, n), selection.score((f, n))) / score_then
    fits = replicate_fits(res, f, n, estimate_d)
    unc, failed = band(res, fit, f, estimate_d, ts, config, alternatives, fits=fits)
    model = Model(fit.a[0], fit.b[0], fit.c[0], fit.d[0], ts, method="corr", singular_values=sv,
                  order_selection=how, fit={"correlation_fit_pct": float(fit.fit_pct[0]), "holdout_fit_pct": holdout},
                  info=info, structure=chosen, uncertainty=unc)
    model = _verdict(model, verdict.finding, unc, failed, res.size, config)
    replicates = [] if fits is None else [Model(fits.a[i], fits.b[i], fits.c[i], fits.d[i], ts)
                                          for i in np.flatnonzero(fits.valid)]
    f_low = 1.0 / ((f + proj.columns) * ts)
    meaning = {"characteristics": characteristics(model, replicates, f_low_hz=f_low, level=config.level)}
    if template is not None:
        meaning["physical"] = _physical(template, model, res, point, selection, f_low, config, fixed_params)
    return replace(model, **meaning)


def prediction_error(model: Model, corr: Correlations) -> float:
    """How well ``model`` predicts a window: ``‖R_yr − R̂_yr‖² / ‖R_yr‖²`` over its structure's lag window,
    ``R̂_yr`` driven by the window's ``R_ur`` with the correlation initial state fitted on the same window
    (the residual of step 4, for a model fitted elsewhere). :class:`Predictor` gives the same number for
    many windows at a fraction of the cost."""
    return Predictor.of(model, corr.channels[0]).error(corr)


@dataclass(frozen=True, slots=True, eq=False)
class Predictor:
    """:func:`prediction_error` of one fixed model, with all that depends only on the model made once: the
    spectrum of its Markov parameters over the lag window, and an orthonormal basis of its observability
    powers (the initial state's least squares is then a projection). Tracking evaluates it at every
    update between two judgements (docs/resources.md, "Time")."""

    horizon: int
    length: int
    markov_spectrum: np.ndarray  # (F, n_y, n_u): rfft over the lags of M_0 … M_{L−1}
    nfft: int
    basis: np.ndarray  # (L·n_y, rank)
    valid: bool

    @classmethod
    def of(cls, model: Model, n_r: int) -> "Predictor":
        f = model.structure.horizon
        n_y, n_u = model.d.shape
        length = window_length(f, n_r, n_u, n_y)
        fit = _as_fit(model, n_r)
        with np.errstate(all="ignore"):
            powers = observability_powers(fit.a, fit.c, length)[0]  # (L, n_y, n)
            markov = markov_parameters(powers, fit.b[0], fit.d[0])  # (L, n_y, n_u)
            flat = powers.reshape(length * n_y, model.order)
            valid = bool(np.isfinite(markov).all() and np.isfinite(flat).all())
            if valid:
                u, sv, _ = np.linalg.svd(flat, full_matrices=False)
                rank = int((sv > sv[0] * max(flat.shape) * np.finfo(float).eps).sum()) if sv.size and sv[0] > 0 else 0
                basis = u[:, :rank]
            else:
                basis = np.zeros((length * n_y, 0))
        nfft = sfft.next_fast_len(max(2 * length - 1, 1), real=True)
        return cls(f, length, sfft.rfft(np.where(np.isfinite(markov), markov, 0.0), nfft, axis=0), nfft, basis,
                   valid)

    def error(self, corr: Correlations) -> float:
        if not self.valid:
            return float("inf")
        k = slice(-self.horizon - corr.tau0, -self.horizon - corr.tau0 + self.length)
        r_ur, r_yr = corr.r_ur[k], corr.r_yr[k]
        energy = float(np.sum(r_yr ** 2))
        if not energy > 0:
            return float("inf")
        with np.errstate(all="ignore"):
            forced = sfft.irfft(self.markov_spectrum @ sfft.rfft(r_ur, self.nfft, axis=0), self.nfft,
                                axis=0)[:self.length]
            resid = (r_yr - forced).reshape(self.length * r_yr.shape[1], r_yr.shape[2])
            resid = resid - self.basis @ (self.basis.T @ resid)
            err = float(np.sum(resid ** 2))
        return err / energy if np.isfinite(err) else float("inf")


def track(window: WindowSums, judged: Model, baseline: float, *, point: Correlations | None = None,
          config: TrustConfig = DEFAULT_TRUST, structure: Structure | None = None,
          predictor: Predictor | None = None) -> Model | None:
    """A cheap update between two judgements (docs/trust.md §7): ``judged`` itself, kept while it still
    predicts the new window — its :func:`prediction_error` there at most ``config.track_ratio`` times
    ``baseline`` (its error on the window it was judged on); ``None`` when it does not, or ``judged`` is
    not an ``ok`` model with a structure (the caller then judges the window afresh).

    The model is not refitted: a fit at a fixed structure can drift away from the plant over a few
    windows where a judgement (which searches the structure) would not (measured: docs/trust.md §7). The
    kept model reports ``structure`` (default: ``judged``'s, selection ``tracked``; a caller tracking many
    updates passes one, whose JSON is then made once, and ``judged``'s :class:`Predictor`) and the new
    window's samples, segments and ratio.
    """
    if not judged.ok or judged.structure is None or not np.isfinite(baseline):
        return None
    corr = window.correlations() if point is None else point
    predictor = predictor or Predictor.of(judged, corr.channels[0])
    ratio = predictor.error(corr) / max(baseline, 1e-12)
    if not ratio <= config.track_ratio:
        return None
    structure = structure or replace(judged.structure, selection="tracked")
    return replace(judged, order_selection="tracked", structure=structure,
                   info={**judged.info, "samples": corr.samples, "segments": corr.segments,
                         "prediction_ratio": round(ratio, 3)})


def unpinned(unc: Band, config: TrustConfig = DEFAULT_TRUST) -> bool:
    """Whether the band's response as a whole is too uncertain to use (``relative_se`` over
    ``config.max_relative_se``; step 5, docs/trust.md §4)."""
    return not unc.relative_se <= config.max_relative_se


def excitation_reach(model: Model, reference_db: np.ndarray | None) -> dict:
    """Where ``r`` excites (``excited_hz``: the lowest and highest frequency of :func:`frequency_grid` where its power
    is within :data:`UNEXCITED_DB` of its peak) and ``unexcited_share``: the size of ``model``'s response beyond that
    reach by more than :data:`REACH_MARGIN` over its whole size, in the norm of
    :func:`servoid.core.lti.frequency_response_error` (docs/trust.md §9). Gaps inside the reach count as excited:
    there the model interpolates between measured frequencies."""
    if reference_db is None:
        return {}
    freqs = frequency_grid(model.ts)
    excited = reference_db >= -UNEXCITED_DB
    size = np.sum(np.abs(model.frequency_response(freqs)) ** 2, axis=(1, 2))
    total = float(size.sum())
    if not excited.any() or not (total > 0 and np.isfinite(total)):
        return {"unexcited_share": 1.0, "excited_hz": None}
    lo, hi = float(freqs[excited].min()), float(freqs[excited].max())
    beyond = (freqs > hi * REACH_MARGIN) | (freqs < lo / REACH_MARGIN)
    return {"unexcited_share": round(math.sqrt(float(size[beyond].sum()) / total), 4), "excited_hz": [lo, hi]}


def _markov(model: Model, count: int) -> np.ndarray:
    """``model``'s first ``count`` Markov parameters, ``(count, n_y, n_u)``."""
    return markov_parameters(observability_powers(model.a, model.c, count), model.b, model.d)


def _arx_impulse(corr: Correlations, count: int) -> np.ndarray | None:
    """The first ``count`` taps of the impulse response of an ARX of orders :data:`ONSET_ARX` fitted to the
    correlation form of ``y(t) + Σ aᵢ y(t−i) = Σ bⱼ u(t−j) + v(t)`` against every reference:
    ``R_yr(τ) + Σ aᵢ R_yr(τ−i) = Σ bⱼ R_ur(τ−j)``, which holds at every lag because ``r`` is uncorrelated
    with the noise ``v`` (SISO; ``None`` when the lags are too few or the fit fails)."""
    na, nb = ONSET_ARX
    first = max(na, nb - 1)
    ryr, rur = corr.r_yr[:, 0, :], corr.r_ur[:, 0, :]  # (L, n_r)
    rows = np.arange(first, ryr.shape[0])
    if rows.size * ryr.shape[1] < 2 * (na + nb):
        return None
    x = np.concatenate([-ryr[rows[:, None] - np.arange(1, na + 1)], rur[rows[:, None] - np.arange(nb)]], axis=1)
    x = x.transpose(2, 0, 1).reshape(-1, na + nb)  # (n_r · rows, na + nb)
    target = ryr[rows].T.reshape(-1)
    if not (np.isfinite(x).all() and np.isfinite(target).all()):
        return None
    theta = scipy.linalg.lstsq(x, target, lapack_driver="gelsy", check_finite=False)[0]  # QR: 2/3 of an SVD's time
    if not np.isfinite(theta).all():
        return None
    impulse = np.zeros(count)
    impulse[0] = 1.0
    return scipy.signal.lfilter(theta[na:], np.r_[1.0, theta[:na]], impulse)


def response_onset(model: Model, corr: Correlations) -> dict:
    """Where ``model``'s response starts and what the data say there (docs/trust.md §10): ``onset_sample``, its
    first Markov parameter at least :data:`ONSET_SHARE` of its largest over the lags of ``corr``, and
    ``data_at_onset``, the largest tap of a higher-order fit of the same correlations (:func:`_arx_impulse`) up to
    that sample over the model's largest — only for an onset within the ARX's numerator taps: a later one (a slow
    plant, an integrator's ramp to the end of the lags) is no delay it can read. Single-input single-output models
    only (``{}`` otherwise)."""
    if model.d.shape != (1, 1) or model.order < 1:
        return {}
    h = np.abs(_markov(model, corr.lags.size)[:, 0, 0])
    peak = float(h.max()) if np.isfinite(h).all() else math.nan
    if not peak > 0:
        return {}
    onset = int(np.argmax(h >= ONSET_SHARE * peak))
    data = _arx_impulse(corr, onset + 1) if onset < ONSET_ARX[1] else None  # past its taps the ARX reads no delay
    if data is None:
        return {"onset_sample": onset}
    return {"onset_sample": onset, "data_at_onset": round(float(np.abs(data).max()) / peak, 4)}


def responds_early(model: Model, config: TrustConfig = DEFAULT_TRUST) -> bool:
    """Whether ``model`` responds where the data show a delay (``data_at_onset`` under
    ``config.min_data_at_onset``)."""
    return model.info.get("data_at_onset", math.inf) < config.min_data_at_onset


def extrapolated(model: Model, config: TrustConfig = DEFAULT_TRUST) -> bool:
    """Whether more of ``model``'s response than ``config.max_unexcited_share`` lies where ``r`` does not excite."""
    return model.info.get("unexcited_share", 0.0) > config.max_unexcited_share


def predicts_held_out(model: Model, config: TrustConfig = DEFAULT_TRUST) -> bool:
    """Whether ``model`` predicts its window's held-out folds better than ``config.min_holdout_fit_pct`` (step 6)."""
    return model.fit.get("holdout_fit_pct", math.nan) > config.min_holdout_fit_pct


def _verdict(model: Model, finding: Finding | None, unc: Band | None, failed: int, replicates: int,
             config: TrustConfig) -> Model:
    """The model's status from the data's judgement, the band and the held-out fit (steps 2, 5, 6)."""
    n = model.order
    holdout = model.fit["holdout_fit_pct"]
    if finding is not None:
        return model.rejected(finding.status, finding.message)
    if unc is None or failed > replicates // 5:
        return model.rejected("uncertain", f"{failed} of {replicates} block replicates could not be fitted at "
                              f"horizon {model.structure.horizon}, order {n}: the data do not pin this model "
                              f"down; record longer or excite more")
    if unc.width_db > config.max_width_db or unc.width_deg > config.max_width_deg:
        return model.rejected("uncertain", f"the 95 % band is ±{unc.width_db:.1f} dB / ±{unc.width_deg:.0f}° "
                              f"(median where the gain is within 40 dB of its peak; usable: <= {config.max_width_db:g} "
                              f"dB and {config.max_width_deg:g}°): too little data or excitation for order {n}; "
                              f"record longer, excite more, or fix a lower --order")
    if unpinned(unc, config):
        return model.rejected("uncertain", f"the response as a whole is known to ±{100 * unc.relative_se:.0f} % "
                              f"(standard error over its size, weighted as its error is measured; usable: <= "
                              f"{100 * config.max_relative_se:g} %): the data do not pin down where the gain is "
                              f"largest (for an integrating loop, the lowest frequencies); excite lower "
                              f"frequencies (a slower square wave or a chirp) or record longer")
    if extrapolated(model, config):
        reach = model.info.get("excited_hz")
        where = f"{reach[0]:.3g}–{reach[1]:.3g} Hz" if reach else "no frequency"
        return model.rejected("uncertain", f"{100 * model.info['unexcited_share']:.0f} % of the response lies at "
                              f"frequencies r does not reach (r's power is within {UNEXCITED_DB:g} dB of its peak "
                              f"over {where} only; usable: <= {100 * config.max_unexcited_share:g} %): the model there "
                              f"is extrapolated, not measured; excite every frequency the actuator responds at (a "
                              f"chirp up to a higher frequency, noise, PRBS)")
    if responds_early(model, config):
        return model.rejected("uncertain", f"the model responds {model.info['onset_sample']} sample(s) after its "
                              f"input (at {100 * ONSET_SHARE:g} % of its peak) where a fit of the same correlations "
                              f"with more lags shows {100 * model.info['data_at_onset']:.0f} % of it (usable: >= "
                              f"{100 * config.min_data_at_onset:g} %): the data show a delay that order {n} cannot "
                              f"hold; fix a higher --order, or excite every frequency (noise, PRBS) so the search can "
                              f"tell")
    if not predicts_held_out(model, config):
        return model.rejected("uncertain", f"the model predicts held-out data to {holdout:.0f} % (needs > "
                              f"{config.min_holdout_fit_pct:g} %): the data are not consistent with one linear model "
                              f"of this structure")
    return model


def template_grid(model: Model, f_low_hz: float, config: TrustConfig = DEFAULT_TRUST):
    """Frequencies and ``(magnitude, phase)`` weights of a template's start fit (docs/physical.md §2): the
    band's frequencies the lag window resolves (``≥ f_low_hz``) where the gain is within 40 dB of its
    peak, each weighted by the inverse of the band's half-width there."""
    unc = model.uncertainty
    freqs = frequency_grid_log(model.ts, config.frequencies) if unc is None else unc.freq_hz
    mag = 20 * np.log10(np.maximum(np.abs(model.frequency_response(freqs)), 1e-300))
    judged = _judged(freqs, mag, f_low_hz).all(axis=(1, 2))
    if judged.sum() < 4:
        judged = freqs >= f_low_hz
    if unc is None:
        return freqs[judged], None
    half_mag = np.maximum((unc.mag_db_hi - unc.mag_db_lo) / 2 / 8.686, 0.01)
    half_ph = np.maximum(np.radians(unc.phase_deg_hi - unc.phase_deg_lo) / 2, 0.01)
    return freqs[judged], (1.0 / half_mag[judged], 1.0 / half_ph[judged])


def _physical(name: str, model: Model, res: Resampling, point: Correlations | None, selection: Selection,
              f_low_hz: float, config: TrustConfig, fixed: dict[str, float] | None) -> Physical:
    """A template (or ``auto``) on the window (docs/physical.md): started from a fit to the model's response
    where the band says the data speak (frequencies the lag window resolves, gain within 40 dB of its peak,
    each weighted by the inverse of the band's half-width there), fitted to the correlations the model was
    fitted on; intervals from the replicates' correlations, held-out fit from the folds'."""
    unc = model.uncertainty
    freqs, weights = template_grid(model, f_low_hz, config)
    tau0, tau1 = int(model.info["tau0"]), int(model.info["tau1"])

    def lags(corr: Correlations | None):
        return None if corr is None else (corr.at(tau0, tau1).r_ur, corr.at(tau0, tau1).r_yr)
    window = lags(point if point is not None else res.full)
    replicates = [lags(res.replicate(i)) for i in range(res.size)]
    folds = [lags(c) for c in selection.trains]
    names = AUTO_TEMPLATES if name == "auto" else (name,)
    estimates = [estimate_physical(t, model, window, replicates, folds, lambda ms: holdout_fit_pct(selection, ms),
                                   freqs_hz=freqs, f_low_hz=f_low_hz, weights=weights,
                                   inside=None if unc is None else (lambda m: band_coverage(unc, m)), fixed=fixed,
                                   level=config.level)
                 for t in names]
    if name != "auto":
        return replace(estimates[0], reason="asked for")
    return choose_template(estimates)


def band_coverage(band: Band, truth: Model) -> float:
    """Fraction of the band's frequencies (where the true gain is within 40 dB of its peak) at which the
    true response lies inside the band, magnitude and phase both (docs/trust.md, "Calibration")."""
    g = truth.frequency_response(band.freq_hz)
    mag, ph = _mag_phase(g)
    inside = ((mag >= band.mag_db_lo - 1e-9) & (mag <= band.mag_db_hi + 1e-9)
              & (_wrap(ph - band.phase_deg_lo) <= (band.phase_deg_hi - band.phase_deg_lo) + 1e-9)
              & (_wrap(ph - band.phase_deg_lo) >= -1e-9))
    judged = mag >= np.max(mag, axis=0, keepdims=True) - 40.0
    return float(inside[judged].mean()) if judged.any() else float("nan")
