"""The correlation-function closed-loop subspace identifier (She & Zhao 2018; docs/method.md).

Steps, with the paper's equation numbers:

1. ``R_ur(τ)``, ``R_yr(τ)`` for ``τ ∈ [τ0, τ0+f+j−1]`` (eq. 5; :mod:`.correlation`).
2. Block Hankel matrices (eq. 10) with ``τ0 = −f`` by default: the negative start puts *future*
   ``r`` among the instruments, without which the projection also deletes the state in closed loop.
3. LQ of ``[H^u_{0|f}; H^y_{0|f−1}]`` (eq. 31): ``H^y Π⊥ = L22 Q2ᵀ`` — ``Π⊥`` is never formed.
4. SVD of ``L22`` (eq. 24); order fixed or chosen by the largest log-gap; ``Γ = U_n Σ_n^½`` (eq. 25);
   ``C = Γ[:n_y]`` (eq. 27); ``A`` from the shift invariance of ``Γ``.
5. ``B``, ``D`` and the correlation initial state ``R_xr(τ0)`` by least squares on the correlation
   sequences (the instrument equation of docs/method.md §4) — *not* the paper's eqs. 28–30, which
   regress raw ``y`` on raw ``u`` and are biased in closed loop.

:func:`identify_correlations` is one fit at one structure. Choosing the structure from the data,
judging the data and the model's uncertainty are :mod:`servoid.core.trust`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import fft as sfft

from servoid.core.correlation import Correlations
from servoid.core.errors import DataShapeError
from servoid.core.model import Model

#: Normalised cross-correlation ``max|R_ur| / (σ_u σ_r)`` below this many ``1/√N`` counts as "r does
#: not reach u" (independent white signals stay below ~4/√N over 100 lags).
EXCITATION_SIGMAS = 6.0
#: A window shorter than this many times the lag-window length cannot be identified at all.
MIN_SAMPLES_PER_LAG = 4


@dataclass(frozen=True, slots=True)
class CorrConfig:
    """Options of one fit of the correlation method.

    horizon : ``f``, block rows of the Hankel matrices (the paper's ``i``); ``f > order``.
    columns : ``j``, block columns; default ``max(4 f, ⌈((f+1) n_u + f n_y + 2) / n_r⌉)``.
    max_order : upper bound for ``auto`` (default ``min(f − 1, ⌊f n_y / 2⌋)``: the tail of the
        singular values can drop to rounding level and fake a gap).
    tau0 : first lag, ``≤ −(f−1)``; default ``−f`` (docs/method.md §2).
    order : int or ``"auto"`` (largest gap of the log singular values up to ``max_order``).
    estimate_d : estimate the feedthrough ``D`` (default ``D = 0``, strictly proper plant).
    """

    horizon: int = 10
    columns: int | None = None
    tau0: int | None = None
    order: int | Literal["auto"] = "auto"
    max_order: int | None = None
    estimate_d: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.horizon, int) or isinstance(self.horizon, bool) or self.horizon < 2:
            raise DataShapeError(f"horizon must be an integer >= 2, got {self.horizon!r}")
        if self.columns is not None and (not isinstance(self.columns, int) or self.columns < 1):
            raise DataShapeError(f"columns must be a positive integer, got {self.columns!r}")
        if self.tau0 is not None and self.tau0 > -(self.horizon - 1):
            raise DataShapeError(
                f"tau0 must be <= -(horizon-1) = {-(self.horizon - 1)} (the lag window must start at a "
                f"negative lag, docs/method.md §2), got {self.tau0}"
            )
        if self.order != "auto" and (not isinstance(self.order, int) or self.order < 1):
            raise DataShapeError(f"order must be a positive integer or 'auto', got {self.order!r}")
        if self.order != "auto" and self.order >= self.horizon:
            raise DataShapeError(f"order ({self.order}) must be smaller than horizon ({self.horizon})")

    def lag_window(self, n_r: int, n_u: int, n_y: int) -> tuple[int, int]:
        """``(tau0, tau1)`` needed for these channel counts."""
        f = self.horizon
        j = self.columns_for(n_r, n_u, n_y)
        tau0 = -f if self.tau0 is None else self.tau0
        return tau0, tau0 + f + j - 1

    def columns_for(self, n_r: int, n_u: int, n_y: int) -> int:
        if self.columns is not None:
            return self.columns
        return default_columns(self.horizon, n_r, n_u, n_y)


def default_columns(f: int, n_r: int, n_u: int, n_y: int) -> int:
    """``j = max(4 f, ⌈((f+1) n_u + f n_y + 2) / n_r⌉)``: the null space of ``H^u`` stays larger than ``f n_y``."""
    return max(4 * f, math.ceil(((f + 1) * n_u + f * n_y + 2) / n_r))


def block_hankel(seq: np.ndarray, rows: int, cols: int, start: int = 0) -> np.ndarray:
    """``H[a, b] = seq[start + a + b]`` for block rows ``a < rows``, block columns ``b < cols``.

    ``seq (L, p, q)`` → ``(rows·p, cols·q)``.
    """
    idx = start + np.arange(rows)[:, None] + np.arange(cols)[None, :]
    blocks = seq[idx]  # (rows, cols, p, q)
    p, q = seq.shape[1:]
    return blocks.transpose(0, 2, 1, 3).reshape(rows * p, cols * q)


def select_order(singular_values: np.ndarray, max_order: int) -> int:
    """Order at the largest gap of ``log σ_k − log σ_{k+1}``, ``1 ≤ k ≤ max_order``."""
    s = np.maximum(np.asarray(singular_values, float), np.finfo(float).tiny)
    k_max = min(max_order, len(s) - 1)
    if k_max < 1:
        return 1
    gaps = np.log(s[:k_max]) - np.log(s[1:k_max + 1])
    return int(np.argmax(gaps)) + 1


# --- the linear algebra of the instrument equation, on stacks ---------------------------------------
#
# Every function below takes a *stack* of problems along a leading axis ``S`` (the folds or block
# replicates of one window, :mod:`servoid.core.trust`). The fits themselves (steps 4–5, :func:`fit_order`)
# are compiled loops over the members (:mod:`servoid.core.kernels`).


def observability_powers(a: np.ndarray, c: np.ndarray, count: int) -> np.ndarray:
    """``C Aⁱ`` for ``i < count``: ``a (S, n, n)``, ``c (S, n_y, n)`` → ``(S, count, n_y, n)`` (repeated squaring)."""
    out = np.empty(a.shape[:-2] + (count,) + c.shape[-2:])
    if count == 0:
        return out
    out[..., 0, :, :] = c
    power, m = a, 1
    with np.errstate(over="ignore", invalid="ignore"):
        while m < count:
            k = min(m, count - m)
            out[..., m:m + k, :, :] = out[..., :k, :, :] @ power[..., None, :, :]
            power = power @ power
            m *= 2
    return out


def markov_parameters(powers: np.ndarray, b: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``D, CB, CAB, …`` from ``powers = C Aⁱ`` (:func:`observability_powers`, ``(…, L, n_y, n)``), ``b (…, n, n_u)``
    and ``d (…, n_y, n_u)``: the first ``L`` Markov parameters, ``(…, L, n_y, n_u)``."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.concatenate([d[..., None, :, :], powers[..., :-1, :, :] @ b[..., None, :, :]], axis=-3)


def _rfft_len(length: int) -> int:
    return sfft.next_fast_len(max(2 * length - 1, 1), real=True)


#: Why a window whose projected output Hankel matrix vanishes has no model (:func:`no_dynamics`).
NO_DYNAMICS = ("the projected output Hankel matrix is numerically zero: once the input's part is removed no "
               "dynamics are left (is y a copy or a static function of u? check the mapping)")


def no_dynamics(proj: "Projection") -> bool:
    """The largest singular value is rounding (below 1e-12 of the output Hankel norm): nothing to identify."""
    return bool(proj.singular_values[0][0] <= 1e-12 * max(float(proj.hy_norm[0]), np.finfo(float).tiny))


def causal_matmul(h: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``out[..., i, :, :] = Σ_{k≤i} h[..., i−k, :, :] @ x[..., k, :, :]`` (lags on axis −3; FFT)."""
    length = h.shape[-3]
    nfft = _rfft_len(length)
    hf = sfft.rfft(h, nfft, axis=-3)
    xf = sfft.rfft(x, nfft, axis=-3)
    return sfft.irfft(hf @ xf, nfft, axis=-3)[..., :length, :, :]


def correlation_regressors(a: np.ndarray, c: np.ndarray, r_ur: np.ndarray) -> np.ndarray:
    """Regressor of the correlation initial state ``θ = vec R_xr(τ0)`` in the instrument equation (one problem or
    a stack): ``R_yr(τ0+i) = C Aⁱ R_xr(τ0) + (the response to R_ur)``.

    Returns ``Φ`` of shape ``([S,] L·n_r·n_y, n·n_r)``, rows ordered (τ, r-channel, y-channel), ``vec``
    column-major. (With ``B`` and ``D`` as unknowns too: :func:`fit_order`.)
    """
    single = a.ndim == 2
    if single:
        a, c, r_ur = a[None], c[None], r_ur[None]
    s_count, n_lags, n_u, n_r = r_ur.shape
    n, n_y = a.shape[-1], c.shape[-2]
    powers = observability_powers(a, c, n_lags)  # (S, L, n_y, n)
    out = np.einsum("siyn,rq->siryqn", powers, np.eye(n_r)).reshape(s_count, n_lags * n_r * n_y, n_r * n)
    return out[0] if single else out


# --- structures ---------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class Projection:
    """LQ and SVD of one horizon for a stack of correlation sets: what every order shares.

    u_svd ``(S, f n_y, f n_y)``, singular_values ``(S, f n_y)`` of ``L22``; hu_singular_values
    ``(S, ·)`` of ``H^u``; r_ur, r_yr ``(S, L, ·, n_r)``: the lag window ``[τ0, τ0 + f + j − 1]``.
    """

    horizon: int
    columns: int
    tau0: int
    u_svd: np.ndarray
    singular_values: np.ndarray
    hu_singular_values: np.ndarray
    hy_norm: np.ndarray
    r_ur: np.ndarray
    r_yr: np.ndarray

    @property
    def size(self) -> int:
        return self.u_svd.shape[0]


def _window_of(corr: Correlations, t0: int, t1: int) -> tuple[np.ndarray, np.ndarray]:
    if corr.lags[0] > t0 or corr.lags[-1] < t1:
        raise DataShapeError(f"correlations cover lags [{corr.lags[0]}, {corr.lags[-1]}], the method needs [{t0}, {t1}]")
    k = slice(t0 - int(corr.lags[0]), t1 - int(corr.lags[0]) + 1)
    return corr.r_ur[k], corr.r_yr[k]


def project(corrs: Correlations | list[Correlations], horizon: int, columns: int | None = None,
            tau0: int | None = None, *, hu_singular_values: bool = True) -> Projection:
    """Steps 2–4 up to the SVD at one horizon, for one :class:`Correlations` or a list (a stack);
    ``hu_singular_values=False`` skips the SVD of ``H^u`` (its conditioning is a diagnostic of the final
    model only; replicates and folds do not need it)."""
    corrs = [corrs] if isinstance(corrs, Correlations) else list(corrs)
    n_r, n_u, n_y = corrs[0].channels
    f = horizon
    j = default_columns(f, n_r, n_u, n_y) if columns is None else columns
    t0 = -f if tau0 is None else tau0
    t1 = t0 + f + j - 1
    pairs = [_window_of(c, t0, t1) for c in corrs]
    r_ur = np.stack([p[0] for p in pairs])
    r_yr = np.stack([p[1] for p in pairs])
    idx = np.arange(f + 1)[:, None] + np.arange(j)[None, :]
    s_count = len(corrs)
    h_u = r_ur[:, idx].transpose(0, 1, 3, 2, 4).reshape(s_count, (f + 1) * n_u, j * n_r)
    h_y = r_yr[:, idx[:f]].transpose(0, 1, 3, 2, 4).reshape(s_count, f * n_y, j * n_r)
    rows_u = h_u.shape[1]
    if j * n_r < rows_u + f * n_y:
        raise DataShapeError(f"columns j={j} too few: need j*n_r >= {(rows_u + f * n_y)}")
    lower = np.swapaxes(np.linalg.qr(np.swapaxes(np.concatenate([h_u, h_y], axis=1), 1, 2), mode="r"), 1, 2)
    l22 = lower[:, rows_u:rows_u + f * n_y, rows_u:rows_u + f * n_y]
    u_svd, sv, _ = np.linalg.svd(l22)
    hu_sv = np.linalg.svd(h_u, compute_uv=False) if hu_singular_values else np.zeros((s_count, 0))
    return Projection(f, j, t0, u_svd, sv, hu_sv, np.linalg.norm(h_y, axis=(1, 2)), r_ur, r_yr)


@dataclass(frozen=True, slots=True, eq=False)
class Fit:
    """Models of one structure for a stack: ``a (S, n, n)``, ``b (S, n, n_u)``, ``c (S, n_y, n)``,
    ``d (S, n_y, n_u)``, the correlation initial state ``x0 (S, n, n_r)``, the in-sample fit [%]
    ``(S,)`` and ``valid (S,)`` (finite matrices, full-rank least squares)."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    x0: np.ndarray
    fit_pct: np.ndarray
    valid: np.ndarray

    @property
    def order(self) -> int:
        return self.a.shape[-1]

    def __getitem__(self, i: int) -> "Fit":
        """The ``i``-th model as a stack of one."""
        k = slice(i, i + 1)
        return Fit(self.a[k], self.b[k], self.c[k], self.d[k], self.x0[k], self.fit_pct[k], self.valid[k])


def fit_order(proj: Projection, order: int, estimate_d: bool = False) -> Fit | None:
    """Steps 4–5 at one order for every member of the stack; ``None`` when the order does not fit the horizon.
    The loops are compiled (:func:`servoid.core.kernels.fit_members`)."""
    n_y = proj.r_yr.shape[2]
    n = order
    if n < 1 or n > proj.horizon * n_y - n_y or n > proj.singular_values.shape[1]:
        return None
    from servoid.core.kernels import fit_members  # numba loads with the first fit (docs/dependencies.md)

    return Fit(*fit_members(proj.u_svd, proj.singular_values, proj.r_ur, proj.r_yr, n, estimate_d))


def _failed(status, message, corr: Correlations, **kw) -> Model:
    return Model.failed(status, message, ts=corr.ts, n_u=corr.r_ur.shape[1], n_y=corr.r_yr.shape[1],
                        method="corr", **kw)


#: A channel whose variance is below this fraction of its mean square is constant (centring a
#: constant leaves only rounding, ~1e-32 of the mean square).
CONSTANT_RELATIVE_VARIANCE = 1e-20


def check_excitation(corr: Correlations) -> str | None:
    """Why these correlations cannot identify anything, or ``None`` when they can."""
    if corr.weight <= 0:
        return "no samples"
    for name, var, mean in (("r", corr.var_r, corr.mean_r), ("u", corr.var_u, corr.mean_u),
                            ("y", corr.var_y, corr.mean_y)):
        constant = var <= CONSTANT_RELATIVE_VARIANCE * (var + mean * mean) + np.finfo(float).tiny
        if constant.any():
            idx = int(np.argmax(constant))
            return f"{name}[{idx}] is constant (value {float(mean[idx]):.6g})"
    rho = np.abs(corr.r_ur) / np.sqrt(np.outer(corr.var_u, corr.var_r))[None]
    limit = EXCITATION_SIGMAS / math.sqrt(corr.weight)
    worst = rho.max(axis=(0, 1))  # per r channel
    if np.all(worst < limit):
        return (f"r does not reach u: max normalised correlation {float(worst.max()):.3g} "
                f"< {limit:.3g} ({EXCITATION_SIGMAS:g}/sqrt(N))")
    return None


def identify_correlations(corr: Correlations, config: CorrConfig = CorrConfig()) -> Model:
    """Identify ``(A, B, C, D)`` from correlation sequences at one structure (module docstring).

    ``corr`` must cover ``config.lag_window(...)``; larger windows are cut to it. Only the plain
    checks apply here (constant signals, ``r`` not reaching ``u``, too few samples, numerical
    failure); :func:`servoid.core.trust.identify_window` judges the data and the model.
    """
    n_r, n_u, n_y = corr.channels
    f = config.horizon
    j = config.columns_for(n_r, n_u, n_y)
    tau0, tau1 = config.lag_window(n_r, n_u, n_y)
    info = {"horizon": f, "columns": j, "tau0": tau0, "tau1": tau1, "samples": corr.samples,
            "segments": corr.segments}
    if corr.lags[0] > tau0 or corr.lags[-1] < tau1:
        raise DataShapeError(
            f"correlations cover lags [{corr.lags[0]}, {corr.lags[-1]}], the method needs [{tau0}, {tau1}]"
        )
    n_lags = tau1 - tau0 + 1
    needed = MIN_SAMPLES_PER_LAG * n_lags
    if corr.weight < needed:
        return _failed("insufficient_data",
                       f"{corr.samples} samples (effective {corr.weight:.0f}) are too few for the lag window "
                       f"[{tau0}, {tau1}]: need at least {needed}", corr, info=info)
    why = check_excitation(corr)
    if why:
        return _failed("insufficient_excitation", why, corr, info=info)
    proj = project(corr, f, j, tau0)
    hu = proj.hu_singular_values[0]
    info["hu_condition"] = float(hu[0] / max(hu[-1], np.finfo(float).tiny))
    sv = proj.singular_values[0]
    max_order = min(config.max_order or max(1, (f * n_y) // 2), f * n_y - 1, f - 1)
    if no_dynamics(proj):
        return _failed("ill_conditioned", NO_DYNAMICS, corr, singular_values=sv, info=info)
    if config.order == "auto":
        n = select_order(sv, max_order)
        selection = f"auto: largest log gap of singular values 1..{max_order}"
    else:
        n = config.order
        selection = "fixed"
    if n > f * n_y - n_y:
        return _failed("ill_conditioned", f"order {n} needs horizon > {n // n_y + 1}", corr,
                       singular_values=sv, info=info)
    fit = fit_order(proj, n, config.estimate_d)
    if fit is None or not fit.valid[0]:
        return _failed("ill_conditioned", "non-finite model matrices or rank-deficient least squares for B/D",
                       corr, singular_values=sv, info=info)
    return Model(fit.a[0], fit.b[0], fit.c[0], fit.d[0], corr.ts, method="corr", singular_values=sv,
                 order_selection=selection, fit={"correlation_fit_pct": float(fit.fit_pct[0])}, info=info)
