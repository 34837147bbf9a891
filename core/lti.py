"""Basis-independent views of a state-space model: frequency response, poles, simulation,
continuous-time equivalent. All functions are pure; shapes follow the package convention
(frequency responses ``(n_freq, n_y, n_u)`` complex, time series ``(n_samples, n_channels)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from servoid.core.errors import DataShapeError
from servoid.core.model import Model


def frequency_grid(ts: float, count: int = 200) -> np.ndarray:
    """``count`` linearly spaced frequencies (0, Nyquist] [Hz] — the benchmark grid of docs/method.md §9."""
    nyquist = 0.5 / ts
    return np.linspace(nyquist / count, nyquist, count)


def frequency_response_error(estimate: Model, truth: Model, freqs_hz=None) -> float:
    """Relative error ``‖Ĝ − G‖₂ / ‖G‖₂`` over a frequency grid (default :func:`frequency_grid`)."""
    if not estimate.ok:
        return float("inf")
    if (estimate.n_y, estimate.n_u) != (truth.n_y, truth.n_u):
        raise DataShapeError(
            f"models have different channel counts: {(estimate.n_y, estimate.n_u)} vs {(truth.n_y, truth.n_u)}"
        )
    f = frequency_grid(truth.ts) if freqs_hz is None else freqs_hz
    g_true = truth.frequency_response(f)
    return float(np.linalg.norm(estimate.frequency_response(f) - g_true) / np.linalg.norm(g_true))


def pole_distance(estimate: Model, truth: Model) -> float:
    """Largest distance from a true pole to its matched estimated pole (optimal assignment), in the z-plane.

    With fewer estimated than true poles the unmatched true poles count at their distance to 0.
    """
    from scipy.optimize import linear_sum_assignment

    p_true, p_est = truth.poles(), estimate.poles() if estimate.ok else np.zeros(0)
    if len(p_true) == 0:
        return 0.0
    cost = np.abs(p_true[:, None] - p_est[None, :]) if len(p_est) else np.zeros((len(p_true), 0))
    rows, cols = linear_sum_assignment(cost) if len(p_est) else (np.zeros(0, int), np.zeros(0, int))
    worst = float(cost[rows, cols].max()) if len(rows) else 0.0
    unmatched = np.setdiff1d(np.arange(len(p_true)), rows)
    if len(unmatched):
        worst = max(worst, float(np.abs(p_true[unmatched]).max()))
    return worst


@dataclass(frozen=True, slots=True)
class PoleSummary:
    """One discrete pole seen as continuous time: ``s = ln(z)/ts``."""

    z: complex
    s: complex
    natural_frequency_hz: float
    damping: float
    time_constant_s: float

    def describe(self) -> str:
        if abs(self.z.imag) > 1e-12:
            return f"wn={self.natural_frequency_hz:.3g} Hz, zeta={self.damping:.3g}"
        if abs(self.s.real) < 1e-12:
            return "integrator"
        if abs(self.time_constant_s) > 100:
            return f"≈ integrator (tau={self.time_constant_s:.3g} s)"
        return f"real, tau={self.time_constant_s:.3g} s"


def pole_summary(model: Model) -> list[PoleSummary]:
    """Natural frequency, damping and time constant of each pole (one per conjugate pair)."""
    out = []
    for z in model.poles():
        if z.imag < -1e-12:
            continue
        s = np.log(complex(z)) / model.ts if z != 0 else complex(-np.inf)
        wn = abs(s)
        out.append(PoleSummary(complex(z), complex(s), float(wn / (2 * np.pi)),
                               float(-s.real / wn) if wn > 0 else 1.0,
                               float(-1 / s.real) if s.real != 0 else float("inf")))
    return out


def pole_spreads(model: Model) -> list[tuple[PoleSummary, tuple[float, float] | None]]:
    """:func:`pole_summary` with each pole's standard deviations ``(real, imaginary)`` from the model's
    band, when it carries one."""
    poles = model.poles()
    std = model.uncertainty.poles_std if model.uncertainty is not None else None
    out = []
    for ps in pole_summary(model):
        sd = None
        if std is not None and len(std) == len(poles):
            row = std[int(np.argmin(np.abs(poles - ps.z)))]
            sd = (float(row[0]), float(row[1]))
        out.append((ps, sd))
    return out


def simulate(model: Model, u, x0=None) -> np.ndarray:
    """Output ``(n_samples, n_y)`` of the model driven by ``u (n_samples, n_u)`` from state ``x0``."""
    u = np.asarray(u, dtype=float).reshape(len(u), -1)
    if u.shape[1] != model.n_u:
        raise DataShapeError(f"u must have {model.n_u} channel(s), got {u.shape[1]}")
    x = np.zeros(model.order) if x0 is None else np.asarray(x0, dtype=float).reshape(model.order)
    a, b, c = model.a, model.b, model.c
    states = np.empty((len(u), model.order))
    bu = u @ b.T
    for k in range(len(u)):
        states[k] = x
        x = a @ x + bu[k]
    return states @ c.T + u @ model.d.T


@dataclass(frozen=True, slots=True, eq=False)
class ContinuousModel:
    """Continuous-time equivalent ``ẋ = A x + B u``, ``y = C x + D u`` (zero-order hold on the input)."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    warnings: tuple[str, ...] = ()

    def poles(self) -> np.ndarray:
        return np.linalg.eigvals(self.a)


def to_continuous(model: Model) -> ContinuousModel:
    """Zero-order-hold inverse: ``logm([[A, B], [0, I]]) / ts = [[Ac, Bc], [0, 0]]``.

    Works with integrators (``A − I`` singular). A pole on or near the negative real axis has no
    real logarithm; the result then carries a warning and the real part of the matrix log.
    """
    n, m = model.order, model.n_u
    warnings = []
    poles = model.poles()
    near_negative = poles[(poles.real < 0) & (np.abs(poles.imag) < 0.05 * np.abs(poles))]
    if len(near_negative):
        warnings.append(
            f"{len(near_negative)} pole(s) near the negative real axis ({near_negative.round(4).tolist()}): "
            "no exact continuous-time equivalent (sampling too slow for that mode?)"
        )
    big = np.zeros((n + m, n + m))
    big[:n, :n], big[:n, n:], big[n:, n:] = model.a, model.b, np.eye(m)
    log = scipy.linalg.logm(big) / model.ts
    if np.iscomplexobj(log):
        if np.abs(log.imag).max() > 1e-8 * max(1.0, np.abs(log).max()):
            warnings.append("matrix logarithm is complex; returned its real part")
        log = log.real
    return ContinuousModel(log[:n, :n], log[:n, n:], model.c.copy(), model.d.copy(), tuple(warnings))


def from_continuous(a, b, c, d, ts: float, **fields) -> Model:
    """Zero-order-hold discretisation of a continuous model."""
    a, b = np.atleast_2d(np.asarray(a, float)), np.atleast_2d(np.asarray(b, float))
    n, m = a.shape[0], b.shape[1]
    big = np.zeros((n + m, n + m))
    big[:n, :n], big[:n, n:] = a, b
    e = scipy.linalg.expm(big * ts)
    return Model(e[:n, :n], e[:n, n:], np.atleast_2d(np.asarray(c, float)), np.atleast_2d(np.asarray(d, float)),
                 ts, **fields)
