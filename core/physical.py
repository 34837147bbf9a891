"""Physical (grey-box) parameters from an identified model's frequency response.

The state basis of an identified model is arbitrary, so physical parameters are never read off
its matrices: a physical *template* (a continuous-time model with named parameters) is
discretised exactly as the data were sampled — zero-order hold at the model's ``ts``, with a
fractional input delay where the template has one — and its frequency response is fitted to the
identified model's over a frequency grid by :func:`scipy.optimize.least_squares`, known parameters
held fixed (docs/method.md §9, "The paper's Table 1").

Templates (:data:`TEMPLATES`)::

    dc-motor        voltage → speed (or position): L di/dt = V − R i − Kt ω, J dω/dt = Kt i − b ω
                    parameters R [Ω], L [H], Kt [N·m/A = V·s/rad], J [kg·m²], b [N·m·s/rad]
                    (the response depends on 3 combinations only: fix at least 2 of the 5)
    first-order     gain / (tau s + 1) · e^{−s·delay}                 (ESC/motor speed, servo rate)
    second-order    gain · wn² / (s² + 2 ζ wn s + wn²) · e^{−s·delay}; wn = 2π·wn_hz  (position servo)
    integrator-lag  gain / (s (tau s + 1)) · e^{−s·delay}             (rate axis)
    induction-motor stator voltage → stator current, stationary frame (She & Zhao 2018 eq. 34–36,
                    the model of :func:`servoid.sim.plants.flight.induction_motor_matrices`):
                    Rr [Ω], Lm [H] fitted; Rs [Ω], Ls, Lr [H], pole_pairs, omega_r [rad/s] known

Misfit (``residual=``): ``"complex"`` (default) — ``(G_θ − G) / ‖G‖`` stacked real/imag, the same
relative error as :func:`servoid.core.lti.frequency_response_error`, so the reported ``residual``
is that error of the fitted template; ``"log"`` — ``log|G_θ/G|`` and the wrapped phase difference
per entry (every frequency weighs alike; entries crossing zero make it ill-posed).

Uncertainty: :func:`jackknife_physical` — the correlation sums are additive over segments
(:func:`servoid.core.correlation.combine_correlations`): the data are cut into ``K`` contiguous
parts, each part's correlations computed once, the model re-identified by
:func:`servoid.core.subspace.identify_correlations` from the sums of all parts but one and the
template re-fitted; the jackknife variance ``(K−1)/K Σ (θ_(i) − θ̄)²`` of the ``K`` leave-one-out
estimates gives every free parameter's standard error (fixed parameters: 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable, Literal, Sequence

import numpy as np
import scipy.optimize
import scipy.stats

from servoid.core.correlation import Correlations, combine_correlations, correlations
from servoid.core.errors import DataShapeError
from servoid.core.lti import frequency_grid, pole_summary
from servoid.core.model import Characteristics, Estimate, Model, Physical
from servoid.core.resample import jackknife
from servoid.core.signals import Signals
from servoid.core.statespace import frequency_responses
from servoid.core.subspace import (CorrConfig, causal_matmul, identify_correlations, markov_parameters,
                                   observability_powers)

Residual = Literal["complex", "log"]


# --- templates -----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Parameter:
    """One template parameter: fitted in log space when ``positive``, else linearly."""

    name: str
    unit: str
    default: float
    positive: bool = True
    description: str = ""


@dataclass(frozen=True, slots=True, eq=False)
class Template:
    """A continuous-time physical model ``ẋ = A x + B u(t − delay)``, ``y = C x + D u(t − delay)``.

    ``build(values) -> (A, B, C, D, delay)`` from a dict of every parameter's value;
    ``guess(model, values)`` improves the initial values of the free parameters from the
    identified model (e.g. wn, ζ from its dominant pole); ``bounds(values)`` gives ``(lo, hi)``
    per parameter where the physics needs them (e.g. ``Lm < √(Ls Lr)``); ``starts`` are extra
    initial points (free-parameter multipliers) tried when the fit may have local minima.
    """

    name: str
    description: str
    parameters: tuple[Parameter, ...]
    build: Callable[[dict], tuple]
    fixed_by_default: tuple[str, ...] = ()
    guess: Callable[[Model, dict], dict] | None = None
    bounds: Callable[[dict], dict] | None = None
    starts: tuple[dict, ...] = ()

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    def defaults(self) -> dict[str, float]:
        return {p.name: float(p.default) for p in self.parameters}


def _dc_motor(output: str) -> Callable[[dict], tuple]:
    def build(v):
        r, l, kt, j, b = v["R"], v["L"], v["Kt"], v["J"], v["b"]
        a = np.array([[-r / l, -kt / l], [kt / j, -b / j]])
        bb = np.array([[1.0 / l], [0.0]])
        if output == "speed":
            return a, bb, np.array([[0.0, 1.0]]), np.zeros((1, 1)), 0.0
        a3 = np.zeros((3, 3))
        a3[:2, :2], a3[2, 1] = a, 1.0
        return a3, np.vstack([bb, [[0.0]]]), np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 1)), 0.0
    return build


def _second_order(v):
    wn = 2 * np.pi * v["wn_hz"]
    a = np.array([[0.0, 1.0], [-wn * wn, -2 * v["zeta"] * wn]])
    return a, np.array([[0.0], [v["gain"] * wn * wn]]), np.array([[1.0, 0.0]]), np.zeros((1, 1)), v["delay"]


def _second_order_guess(model: Model, values: dict) -> dict:
    out = {}
    pairs = [p for p in pole_summary(model) if abs(p.z.imag) > 1e-12]
    if pairs:  # the least damped complex pair
        p = min(pairs, key=lambda q: q.damping)
        out["wn_hz"], out["zeta"] = p.natural_frequency_hz, min(max(p.damping, 1e-3), 5.0)
    dc = _dc_gain(model)
    if dc is not None and dc != 0:
        out["gain"] = dc
    return out


def _integrator_lag(v):
    tau = v["tau"]
    a = np.array([[0.0, 1.0], [0.0, -1.0 / tau]])
    return a, np.array([[0.0], [v["gain"] / tau]]), np.array([[1.0, 0.0]]), np.zeros((1, 1)), v["delay"]


def _first_order(v):
    tau = v["tau"]
    return np.array([[-1.0 / tau]]), np.array([[v["gain"] / tau]]), np.array([[1.0]]), np.zeros((1, 1)), v["delay"]


def _first_order_guess(model: Model, values: dict) -> dict:
    out = {}
    real = [p for p in pole_summary(model) if abs(p.z.imag) < 1e-12 and 0 < p.z.real < 1]
    if real:  # the slowest real pole
        out["tau"] = -model.ts / math.log(max(p.z.real for p in real))
    dc = _dc_gain(model)
    if dc is not None and dc != 0:
        out["gain"] = dc
    return out


def _integrator_lag_guess(model: Model, values: dict) -> dict:
    # gain / (s (tau s + 1)): the low-frequency asymptote gain/s of the model gives the gain.
    f = 0.01 / model.ts / 2
    g = model.frequency_response([f])[0, 0, 0]
    return {"gain": float(abs(g) * 2 * np.pi * f)} if np.isfinite(g) and g != 0 else {}


def _dc_gain(model: Model) -> float | None:
    eye = np.eye(model.order)
    try:
        g = model.c @ np.linalg.solve(eye - model.a, model.b) + model.d
    except np.linalg.LinAlgError:
        return None
    return float(g[0, 0]) if np.isfinite(g).all() else None


def induction_motor_continuous(*, rs: float, rr: float, ls: float, lr: float, lm: float, pole_pairs: float,
                               omega_r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous ``(A, B, C)`` of the induction motor in real form (She & Zhao 2018 eq. 34–36).

    States ``[i_sα, i_sβ, ψ_rα, ψ_rβ]``, inputs the stator voltages, outputs the stator currents;
    ``σ = 1 − Lm²/(Ls Lr)``, ``τs = Ls/Rs``, ``τr = Lr/Rr``, ``ω = p ωr``::

        A = [[−(1/(σ τs) + (1−σ)/(σ τr)),  Lm/(σ Ls Lr τr) − j Lm ω/(σ Ls Lr)],
             [Lm/τr,                        −1/τr + j ω                     ]],  B = [I/(σ Ls); 0]

    each complex entry ``a + jb`` as ``[[a, −b], [b, a]]`` — the same model (and sign choices) as
    ``servoid.sim.plants.flight.induction_motor_matrices``, restated here because the core may not
    import the simulator.
    """
    sigma = 1 - lm * lm / (ls * lr)
    tau_s, tau_r, omega = ls / rs, lr / rr, pole_pairs * omega_r
    entries = [[-(1 / (sigma * tau_s) + (1 - sigma) / (sigma * tau_r)),
                lm / (sigma * ls * lr * tau_r) - 1j * lm * omega / (sigma * ls * lr)],
               [lm / tau_r, -1 / tau_r + 1j * omega]]
    a = np.block([[np.array([[z.real, -z.imag], [z.imag, z.real]]) for z in map(complex, row)] for row in entries])
    b = np.vstack([np.eye(2) / (sigma * ls), np.zeros((2, 2))])
    c = np.hstack([np.eye(2), np.zeros((2, 2))])
    return a, b, c


def _induction_motor(v):
    a, b, c = induction_motor_continuous(rs=v["Rs"], rr=v["Rr"], ls=v["Ls"], lr=v["Lr"], lm=v["Lm"],
                                         pole_pairs=v["pole_pairs"], omega_r=v["omega_r"])
    return a, b, c, np.zeros((2, 2)), 0.0


def _induction_motor_bounds(v):
    return {"Lm": (1e-6 * math.sqrt(v["Ls"] * v["Lr"]), (1 - 1e-6) * math.sqrt(v["Ls"] * v["Lr"]))}


_DC_MOTOR_PARAMETERS = (
    Parameter("R", "ohm", 2.0, description="armature resistance"),
    Parameter("L", "H", 1e-3, description="armature inductance"),
    Parameter("Kt", "N m/A", 0.05, description="torque (= back-EMF) constant"),
    Parameter("J", "kg m^2", 1e-5, description="rotor + load inertia"),
    Parameter("b", "N m s/rad", 1e-5, description="viscous friction"),
)
_DELAY = Parameter("delay", "s", 0.0, positive=False, description="input (transport) delay, >= 0")
_DC_MOTOR_STARTS = ({}, {"Kt": 3.0, "J": 0.3}, {"Kt": 0.3, "J": 3.0}, {"b": 10.0})

TEMPLATES: dict[str, Template] = {
    "dc-motor": Template(
        "dc-motor", "DC-motor servo, armature voltage -> shaft speed [rad/s]",
        _DC_MOTOR_PARAMETERS, _dc_motor("speed"), fixed_by_default=("R", "L"), starts=_DC_MOTOR_STARTS),
    "dc-motor-position": Template(
        "dc-motor-position", "DC-motor servo, armature voltage -> shaft angle [rad]",
        _DC_MOTOR_PARAMETERS, _dc_motor("position"), fixed_by_default=("R", "L"), starts=_DC_MOTOR_STARTS),
    "first-order": Template(
        "first-order", "first-order lag with input delay gain/(tau s + 1) e^{-s delay} (ESC/motor speed, servo rate)",
        (Parameter("gain", "-", 1.0, positive=False, description="static gain [output unit per input unit]"),
         Parameter("tau", "s", 0.05, description="time constant (bandwidth 1/(2 pi tau) Hz)"),
         _DELAY),
        _first_order, guess=_first_order_guess,
        starts=({"tau": 0.3}, {"tau": 3.0})),
    "second-order": Template(
        "second-order", "second-order servo gain wn^2/(s^2 + 2 zeta wn s + wn^2) e^{-s delay}",
        (Parameter("gain", "-", 1.0, positive=False, description="static gain"),
         Parameter("wn_hz", "Hz", 5.0, description="natural frequency"),
         Parameter("zeta", "-", 0.5, description="damping ratio"),
         _DELAY),
        _second_order, guess=_second_order_guess),
    "integrator-lag": Template(
        "integrator-lag", "integrator with a first-order lag and input delay gain/(s (tau s + 1)) e^{-s delay} "
        "(rate axis: torque lag, then the airframe integrates)",
        (Parameter("gain", "1/s", 1.0, positive=False, description="integrator gain [output rate per input unit]"),
         Parameter("tau", "s", 0.05, description="time constant of the lag"),
         _DELAY),
        _integrator_lag, guess=_integrator_lag_guess,
        starts=({"tau": 0.1}, {"tau": 10.0})),
    "induction-motor": Template(
        "induction-motor", "induction motor stator voltage -> stator current (She & Zhao 2018 eq. 34-36)",
        (Parameter("Rr", "ohm", 5.0, description="rotor resistance"),
         Parameter("Lm", "H", 0.2, description="magnetising inductance"),
         Parameter("Rs", "ohm", 10.0, description="stator resistance"),
         Parameter("Ls", "H", 0.31, description="stator inductance"),
         Parameter("Lr", "H", 0.31, description="rotor inductance"),
         Parameter("pole_pairs", "-", 2.0, description="pole pairs"),
         Parameter("omega_r", "rad/s", 157.08, positive=False, description="rotor (mechanical) speed")),
        _induction_motor, fixed_by_default=("Rs", "Ls", "Lr", "pole_pairs", "omega_r"),
        bounds=_induction_motor_bounds,
        starts=({}, {"Rr": 0.2, "Lm": 1.3}, {"Rr": 3.0, "Lm": 0.6}, {"Rr": 0.5, "Lm": 0.5})),
}


def template(name: str | Template) -> Template:
    """The template registered under ``name`` (or ``name`` itself when already a :class:`Template`)."""
    if isinstance(name, Template):
        return name
    try:
        return TEMPLATES[name]
    except KeyError:
        raise DataShapeError(f"unknown template {name!r}; choose from {', '.join(TEMPLATES)}") from None


def check_template(name: str, fixed: dict[str, float] | None = None) -> tuple[Template, ...]:
    """The templates ``name`` stands for (``"auto"``: :data:`AUTO_TEMPLATES`), with ``fixed`` checked
    against the parameters of each: a ``DataShapeError`` naming the problem. The one check of a template
    name and its known parameters (CLI, service config, mapping files, :func:`identify_window`)."""
    if not isinstance(name, str) or not (name == "auto" or name in TEMPLATES):
        raise DataShapeError(f"unknown template {repr(name)[:60]}; choose from auto, {', '.join(TEMPLATES)} "
                             "(servoid templates lists them)")
    out = tuple(template(n) for n in (AUTO_TEMPLATES if name == "auto" else (name,)))
    for k, v in (fixed or {}).items():
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise DataShapeError(f"fixed {str(k)[:60]} must be a finite number, got {repr(v)[:60]}")
        for t in out:
            if k not in t.names:
                tries = f"template auto tries {', '.join(AUTO_TEMPLATES)}: " if name == "auto" else ""
                raise DataShapeError(f"{tries}template {t.name} has no parameter {repr(k)[:60]}; its parameters: "
                                     f"{', '.join(t.names)}")
    return out


# --- exact sampled response ----------------------------------------------------------------------


def _expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential of a small matrix: Taylor series (18 terms) with scaling and squaring.

    Accurate to rounding once ``‖m/2^s‖₁ ≤ 1/2`` (truncation < 1e-20); written out because
    :func:`scipy.linalg.expm` takes milliseconds on some small stiff matrices (the induction motor's),
    and the fit evaluates it thousands of times.
    """
    norm = float(np.abs(m).sum(axis=0).max())
    if not np.isfinite(norm):
        return np.full_like(m, np.nan)
    s = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    x = m / (2.0 ** s)
    term = np.eye(len(m))
    out = term.copy()
    for k in range(1, 19):
        term = term @ x / k
        out += term
    for _ in range(s):
        out = out @ out
    return out


def _zoh_delay(a, b, ts: float, phi: float):
    """``Φ = e^{A ts}``, ``Γ0 = ∫_0^{ts−φ} e^{Aσ} dσ B``, ``Γ1 = e^{A(ts−φ)} ∫_0^φ e^{Aσ} dσ B``."""
    n, m = b.shape

    def integral(t):
        big = np.zeros((n + m, n + m))
        big[:n, :n], big[:n, n:] = a * t, b * t
        e = _expm(big)
        return e[:n, :n], e[:n, n:]

    phi_full, g_full = integral(ts)
    if phi == 0:
        return phi_full, g_full, np.zeros((n, m))
    e_rest, g0 = integral(ts - phi)
    return phi_full, g0, e_rest @ integral(phi)[1]


def sampled_response(a, b, c, d, delay: float, ts: float, freqs_hz) -> np.ndarray:
    """Frequency response ``(n_freq, n_y, n_u)`` of the continuous model sampled with a zero-order hold
    at ``ts``, input delayed by ``delay ≥ 0`` (exact for fractional delays: the held input switches
    inside the sample, Åström & Wittenmark's ``Γ0``, ``Γ1``)."""
    a, b, c, d = (np.atleast_2d(np.asarray(x, float)) for x in (a, b, c, d))
    if delay < 0 or not np.isfinite(delay):
        raise DataShapeError(f"delay must be finite and >= 0, got {delay}")
    steps = math.floor(delay / ts + 1e-12)
    phi = max(0.0, delay - steps * ts)
    if phi < 1e-12 * ts:
        phi = 0.0
    big_phi, g0, g1 = _zoh_delay(a, b, ts, phi)
    z = np.exp(1j * 2 * np.pi * np.asarray(freqs_hz, float).reshape(-1) * ts)
    n = a.shape[0]
    resolvent_b = np.linalg.solve(z[:, None, None] * np.eye(n) - big_phi,
                                  g0[None] + g1[None] / z[:, None, None])
    feed = d[None] / z[:, None, None] if phi > 0 else np.broadcast_to(d, (len(z),) + d.shape)
    return (c[None] @ resolvent_b + feed) * (z ** -steps)[:, None, None]


def template_model(tmpl: str | Template, values: dict, ts: float) -> Model:
    """The template sampled at ``ts`` (zero-order hold) as a :class:`Model`; a delay becomes extra
    states holding past inputs (its frequency response equals :func:`sampled_response`)."""
    t = template(tmpl)
    full = t.defaults()
    full.update(values)
    a, b, c, d, delay = t.build(full)
    steps = math.floor(delay / ts + 1e-12)
    phi = max(0.0, delay - steps * ts)
    phi = 0.0 if phi < 1e-12 * ts else phi
    big_phi, g0, g1 = _zoh_delay(a, b, ts, phi)
    n, m = b.shape
    n_y = c.shape[0]
    # Inputs pass a line of `lag` registers (lag = steps, +1 with a fractional part).
    lag = steps + (1 if phi > 0 else 0)
    size = n + lag * m
    ad, bd = np.zeros((size, size)), np.zeros((size, m))
    cd, dd = np.zeros((n_y, size)), np.zeros((n_y, m))
    ad[:n, :n] = big_phi
    cd[:, :n] = c
    if lag == 0:
        bd[:n], dd[:] = g0, d
        return Model(ad, bd, cd, dd, ts, method=f"template:{t.name}")
    for k in range(1, lag):  # register k+1 <- register k (register 1 holds u(k−1))
        ad[n + k * m:n + (k + 1) * m, n + (k - 1) * m:n + k * m] = np.eye(m)
    bd[n:n + m] = np.eye(m)
    last = slice(n + (lag - 1) * m, n + lag * m)  # u(k − lag)
    if phi > 0:
        ad[:n, last] = g1
        if lag >= 2:
            ad[:n, n + (lag - 2) * m:n + (lag - 1) * m] = g0  # u(k − steps)
        else:
            bd[:n] = g0
        cd[:, last] = d
    else:
        ad[:n, last] = g0
        cd[:, last] = d
    return Model(ad, bd, cd, dd, ts, method=f"template:{t.name}")


# --- the fit -------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PhysicalFit:
    """Physical parameters fitted to an identified model.

    template : template name
    values : every parameter's value (fitted or fixed), in the template's units
    fixed : names held fixed (known)
    stderr : standard error of every parameter — jackknife over ``segments`` (0 for fixed
        parameters); NaN when not computed (a single :func:`fit_physical`)
    residual : relative frequency-response misfit ``‖G_θ − G‖ / ‖G‖`` of the fitted template
        against the model it was fitted to (the full-data model for a jackknife)
    uncertainty : how ``stderr`` was obtained (``"none"`` or ``"jackknife over K segments"``)
    replicates : the leave-one-out values per free parameter (jackknife), else empty
    success, message : optimiser outcome (every start), and why not when not
    n_freq : frequencies fitted
    model : the identified model the full-data fit used
    """

    template: str
    values: dict[str, float]
    fixed: tuple[str, ...]
    stderr: dict[str, float]
    residual: float
    uncertainty: str = "none"
    replicates: dict[str, tuple[float, ...]] = field(default_factory=dict)
    success: bool = True
    message: str = ""
    n_freq: int = 0
    model: Model | None = None

    @property
    def free(self) -> tuple[str, ...]:
        return tuple(k for k in self.values if k not in self.fixed)

    def relative_stderr(self, name: str) -> float:
        return float(self.stderr[name] / abs(self.values[name])) if self.values[name] else float("inf")


def _residual_vector(g_fit: np.ndarray, g_ref: np.ndarray, kind: str, scale: float, weights=None) -> np.ndarray:
    if kind == "complex":
        diff = (g_fit - g_ref).reshape(-1) / scale
        return np.concatenate([diff.real, diff.imag])
    ratio = (g_fit / g_ref).reshape(-1)
    w_mag, w_phase = (1.0, 1.0) if weights is None else (weights[0].reshape(-1), weights[1].reshape(-1))
    return np.concatenate([w_mag * np.log(np.abs(ratio)), w_phase * np.angle(ratio)]) / math.sqrt(len(ratio))


def fit_physical(model: Model, tmpl: str | Template, *, fixed: dict[str, float] | None = None,
                 initial: dict[str, float] | None = None, freqs_hz=None, residual: Residual = "complex",
                 max_nfev: int = 400, weights: tuple[np.ndarray, np.ndarray] | None = None,
                 limits: dict[str, tuple[float, float]] | None = None, multistart: bool = True,
                 tol: float = 1e-12) -> PhysicalFit:
    """Fit the template's sampled frequency response to ``model``'s.

    fixed : known parameters and their values (default: the template's ``fixed_by_default`` at their
        defaults, e.g. the induction motor's Rs, Ls, Lr, pole pairs and speed; pass ``{}`` to free
        them). Names listed here are held fixed; all others are fitted.
    initial : initial values of free parameters (default: the template's guess from ``model``, else
        its defaults); the template's extra ``starts`` are tried too and the lowest cost kept.
    freqs_hz : frequency grid (default :func:`servoid.core.lti.frequency_grid` of ``model.ts``).
    residual : ``"complex"`` or ``"log"`` (module docstring).
    weights : ``(magnitude, phase)`` weights per frequency and entry for the ``"log"`` misfit (e.g. the
        inverse half-widths of the model's band: frequencies the data pin down weigh more).
    limits : ``{name: (lo, hi)}`` bounds of free parameters on top of the template's (e.g. time
        constants the data resolve); a free ``delay`` is at most 50 samples unless given.
    multistart : try the template's extra starts and delays of 1 and 3 samples (off for refits that
        start at an earlier estimate).
    tol : ``ftol``/``xtol``/``gtol`` of the solver.

    Raises ``DataShapeError`` for an unknown template or parameter, a model without matrices, or
    channel counts that differ from the template's.
    """
    t = template(tmpl)
    if model.order == 0:
        raise DataShapeError(f"model status is {model.status!r}, nothing to fit")
    if residual not in ("complex", "log"):
        raise DataShapeError(f"residual must be 'complex' or 'log', got {residual!r}")
    values = t.defaults()
    fixed = {name: values[name] for name in t.fixed_by_default} if fixed is None else dict(fixed)
    for name in list(fixed) + list(initial or {}):
        if name not in values:
            raise DataShapeError(f"template {t.name!r} has no parameter {name!r}; it has {', '.join(t.names)}")
    values.update(fixed)
    free = [p for p in t.parameters if p.name not in fixed]
    if t.guess is not None:
        values.update({k: v for k, v in t.guess(model, values).items() if k not in fixed})
    values.update({k: float(v) for k, v in (initial or {}).items() if k not in fixed})
    _, b, c, _, _ = t.build(values)
    if (c.shape[0], b.shape[1]) != (model.n_y, model.n_u):
        raise DataShapeError(f"template {t.name!r} is {c.shape[0]}x{b.shape[1]}, the model "
                             f"{model.n_y}x{model.n_u}")
    freqs = frequency_grid(model.ts) if freqs_hz is None else np.asarray(freqs_hz, float).reshape(-1)
    g_ref = model.frequency_response(freqs)
    scale = float(np.linalg.norm(g_ref))
    if not scale > 0:
        raise DataShapeError("the model's frequency response is zero on the grid")
    def fun(vals):
        a, b, c, d, delay = t.build(vals)
        try:
            g = sampled_response(a, b, c, d, max(delay, 0.0), model.ts, freqs)
        except np.linalg.LinAlgError:
            g = np.full_like(g_ref, np.nan)
        return _residual_vector(g, g_ref, residual, scale, weights)

    if not free:
        return PhysicalFit(t.name, values, tuple(fixed), {k: 0.0 for k in values}, _misfit(t, values, model, freqs,
                           g_ref, scale), n_freq=len(freqs), model=model)
    fitted, success, message = _solve(t, values, free, fun, model.ts, limits, multistart, max_nfev, tol)
    return PhysicalFit(t.name, fitted, tuple(fixed), {k: (0.0 if k in fixed else float("nan")) for k in fitted},
                       _misfit(t, fitted, model, freqs, g_ref, scale) if success is not None else float("inf"),
                       success=bool(success), message=message, n_freq=len(freqs), model=model)


def _solve(t: Template, values: dict, free: list[Parameter], residual: Callable[[dict], np.ndarray], ts: float,
           limits: dict | None, multistart: bool, max_nfev: int, tol: float) -> tuple[dict, bool | None, str]:
    """Least squares of ``residual(values)`` over the free parameters (log scale for positive ones) from
    ``values`` (and, with ``multistart``, the template's extra starts and delays of 1 and 3 samples):
    ``(values, success — None when no start ran, message)``."""
    values = dict(values)
    limits = {"delay": (0.0, 50 * ts), **(limits or {})}
    for p in free:  # initial values inside the limits
        if p.name in limits:
            values[p.name] = min(max(values[p.name], limits[p.name][0]), limits[p.name][1])
    # Positive parameters stay within 1e±6 of their initial value (keeps the exponentials finite).
    bounds = {p.name: (abs(values[p.name]) * 1e-6, abs(values[p.name]) * 1e6) if p.positive
              else (-math.inf, math.inf) for p in free}
    for k, (b_lo, b_hi) in [*(t.bounds(values).items() if t.bounds else ()), *limits.items()]:
        if k in bounds:
            bounds[k] = (max(bounds[k][0], b_lo), min(bounds[k][1], b_hi))
    lo = np.array([(math.log(bounds[p.name][0]) if bounds[p.name][0] > 0 else -math.inf) if p.positive
                   else bounds[p.name][0] for p in free])
    hi = np.array([(math.log(bounds[p.name][1]) if np.isfinite(bounds[p.name][1]) else math.inf) if p.positive
                   else bounds[p.name][1] for p in free])

    def to_theta(vals):
        theta = np.array([math.log(max(vals[p.name], 1e-300)) if p.positive else float(vals[p.name]) for p in free])
        eps = 1e-6 * np.maximum(1.0, np.abs(theta))  # the trust-region solver starts strictly inside
        return np.minimum(np.maximum(theta, np.where(np.isfinite(lo), lo + eps, -np.inf)),
                          np.where(np.isfinite(hi), hi - eps, np.inf))

    def from_theta(theta):
        vals = dict(values)
        for p, x in zip(free, theta):
            vals[p.name] = math.exp(x) if p.positive else float(x)
        return vals

    def fun(theta):
        with np.errstate(all="ignore"):
            r = residual(from_theta(theta))
        return r if np.isfinite(r).all() else np.full_like(r, 1e6)

    fixed = {k for k in values if k not in {p.name for p in free}}
    starts = [values]
    if multistart:
        starts += [{**values, **{k: values[k] * m for k, m in s.items() if k in values and k not in fixed}}
                   for s in t.starts if s]
        if "delay" in values and "delay" not in fixed:
            starts += [{**start, "delay": k * ts} for start in list(starts) for k in (1.0, 3.0)]
    best, messages = None, []
    for start in starts:
        try:
            sol = scipy.optimize.least_squares(fun, to_theta(start), bounds=(lo, hi), method="trf",
                                               x_scale="jac", max_nfev=max_nfev, ftol=tol, xtol=tol, gtol=tol)
        except (ValueError, np.linalg.LinAlgError) as exc:
            messages.append(str(exc))
            continue
        if best is None or sol.cost < best.cost:
            best = sol
        messages.append(sol.message)
    if best is None:
        return values, None, "; ".join(messages)
    # The solver starts strictly inside the bounds and stops a hair short of an active one: a delay at 0
    # comes back as 1e-9 s. Put an estimate that close to a bound on it.
    with np.errstate(invalid="ignore"):
        x = np.where(np.isfinite(lo) & (np.abs(best.x - lo) <= 1e-6 * np.maximum(1.0, np.abs(lo))), lo, best.x)
        x = np.where(np.isfinite(hi) & (np.abs(x - hi) <= 1e-6 * np.maximum(1.0, np.abs(hi))), hi, x)
    return from_theta(x), bool(best.success), "" if best.success else str(best.message)


def correlation_residual(model: Model, r_ur: np.ndarray, r_yr: np.ndarray) -> np.ndarray:
    """``R_yr − R̂_yr`` over a lag window, relative to ``‖R_yr‖``: the model driven by ``R_ur`` from the
    window's first lag, its correlation state there fitted by least squares (the method's own equations,
    docs/physical.md)."""
    length, n_y, n_r = r_yr.shape
    a, b, c, d = (x[None] for x in (model.a, model.b, model.c, model.d))
    powers = observability_powers(a, c, length)
    markov = markov_parameters(powers, b, d)
    resid = (r_yr[None] - causal_matmul(markov, r_ur[None])).reshape(length * n_y, n_r)
    flat = powers.reshape(length * n_y, model.order)
    # Truncated SVD: a delay's registers are nearly unobservable when its fractional part is near 0 or 1,
    # and a QR solve there makes the residual jump between neighbouring parameter values.
    x0 = np.linalg.lstsq(flat, resid, rcond=1e-9)[0]
    return (resid - flat @ x0).reshape(-1) / max(float(np.linalg.norm(r_yr)), 1e-300)


def fit_correlations(t: Template, r_ur: np.ndarray, r_yr: np.ndarray, ts: float, start: dict[str, float],
                     fixed: Sequence[str] = (), *, limits: dict | None = None, multistart: bool = False,
                     max_nfev: int = 200, tol: float = 1e-10) -> tuple[dict[str, float], bool, float]:
    """The template fitted directly to a window's correlations (:func:`correlation_residual` of its sampled
    model), from ``start``: ``(values, success, relative residual)``."""
    free = [p for p in t.parameters if p.name not in fixed]

    def residual(vals):
        try:
            return correlation_residual(template_model(t, vals, ts), r_ur, r_yr)
        except (np.linalg.LinAlgError, ValueError):
            return np.full(r_yr.size, np.nan)
    if not free:
        return dict(start), True, float(np.linalg.norm(residual(start)))
    values, success, _ = _solve(t, start, free, residual, ts, limits, multistart, max_nfev, tol)
    return values, bool(success), float(np.linalg.norm(residual(values)))


def _misfit(t: Template, values: dict, model: Model, freqs, g_ref, scale) -> float:
    a, b, c, d, delay = t.build(values)
    g = sampled_response(a, b, c, d, max(delay, 0.0), model.ts, freqs)
    return float(np.linalg.norm(g - g_ref) / scale)


# --- jackknife over segments ---------------------------------------------------------------------


def segment_correlations(signals: Signals, parts: int, tau0: int, tau1: int) -> list[Correlations]:
    """Correlations of ``parts`` contiguous, nearly equal pieces of ``signals`` (each piece keeps
    the data's own segment boundaries; no pair spans two pieces)."""
    if not isinstance(parts, (int, np.integer)) or parts < 2:
        raise DataShapeError(f"parts must be an integer >= 2, got {parts!r}")
    edges = np.linspace(0, signals.n_samples, parts + 1).round().astype(int)
    return [correlations(signals[a:b], tau0, tau1) for a, b in zip(edges[:-1], edges[1:])]


def jackknife_physical(data: Signals | Sequence[Correlations], tmpl: str | Template, *,
                       config: CorrConfig = CorrConfig(order=2), segments: int = 10,
                       fixed: dict[str, float] | None = None, initial: dict[str, float] | None = None,
                       freqs_hz=None, residual: Residual = "complex") -> PhysicalFit:
    """Physical parameters with segment-wise jackknife standard errors (module docstring).

    data : closed-loop :class:`Signals` (cut into ``segments`` contiguous parts) or the per-part
        :class:`Correlations` themselves (e.g. from one accumulator per part), covering
        ``config.lag_window``.
    config : the correlation method's options (order, horizon, …) for every (re-)identification.
    fixed, initial, freqs_hz, residual : as in :func:`fit_physical`; leave-one-out fits start at the
        full-data estimate.

    The values are the full-data estimate; ``stderr[name] = √((K−1)/K Σ_i (θ_(i) − θ̄)²)`` over the
    ``K`` leave-one-out fits whose identification succeeded (NaN if fewer than 2). A failed
    full-data identification raises nothing: the fit has ``success=False`` and the model's message.
    """
    if isinstance(data, Signals):
        n_r, n_u, n_y = data.r.shape[1], data.u.shape[1], data.y.shape[1]
        tau0, tau1 = config.lag_window(n_r, n_u, n_y)
        parts = segment_correlations(data, segments, tau0, tau1)
    else:
        parts = list(data)
        if len(parts) < 2:
            raise DataShapeError("the jackknife needs at least 2 parts")
    t = template(tmpl)
    model = identify_correlations(combine_correlations(parts), config)
    if not model.ok:
        return PhysicalFit(t.name, t.defaults(), tuple(fixed or ()), {k: float("nan") for k in t.names},
                           float("inf"), success=False, message=f"identification failed: {model.message}",
                           model=model)
    full = fit_physical(model, t, fixed=fixed, initial=initial, freqs_hz=freqs_hz, residual=residual)
    free = full.free
    start = {k: full.values[k] for k in free}
    loo: list[dict] = []
    for i in range(len(parts)):
        m = identify_correlations(combine_correlations(parts[:i] + parts[i + 1:]), config)
        if not m.ok:
            continue
        loo.append(fit_physical(m, t, fixed={k: full.values[k] for k in full.fixed}, initial=start,
                                freqs_hz=freqs_hz, residual=residual).values)
    k = len(loo)
    stderr = {name: 0.0 for name in full.fixed}
    replicates = {}
    for name in free:
        reps = np.array([v[name] for v in loo])
        replicates[name] = tuple(float(x) for x in reps)
        stderr[name] = float(math.sqrt((k - 1) / k * np.sum((reps - reps.mean()) ** 2))) if k >= 2 else float("nan")
    message = full.message
    if k < len(parts):
        message = (message + "; " if message else "") + f"{len(parts) - k} leave-one-out identification(s) failed"
    return PhysicalFit(t.name, full.values, full.fixed, {name: stderr[name] for name in full.values},
                       full.residual, uncertainty=f"jackknife over {len(parts)} segments ({k} used)",
                       replicates=replicates, success=full.success, message=message, n_freq=full.n_freq,
                       model=model)


# --- on a judged window: intervals, held-out fit, automatic choice --------------------------------

#: Templates ``auto`` chooses among (the ones that need no known parameters).
AUTO_TEMPLATES: tuple[str, ...] = ("first-order", "integrator-lag", "second-order")
#: ``poor_fit``: the template's held-out error exceeds the model's by more than this factor plus 2 points (gross
#: misfits only: the true template's held-out error reached 1.8× the model's on the demo's emulated flight,
#: where an exact integrator carries its initial-state error to every lag; docs/physical.md).
POOR_FIT_RATIO = 2.5
#: ``poor_fit``: the template's response lies inside the model's band at fewer of the judged frequencies.
MIN_INSIDE_BAND = 0.8
#: ``uncertain``: a positive parameter's interval spans more than this factor (hi/lo), or a delay's half-width
#: exceeds this many samples.
MAX_SPAN_FACTOR = 3.0
MAX_DELAY_HALF_WIDTH_SAMPLES = 2.0
#: ``auto`` takes the template with the fewest free parameters whose held-out fit is within this many points
#: of the best.
AUTO_TIE_POINTS = 1.0


def _interval(center: float, reps: np.ndarray, positive: bool, level: float) -> tuple[float, float]:
    """Delete-one jackknife interval around ``center`` (log scale for positive quantities), Student-t
    quantile with ``K − 1`` degrees of freedom."""
    reps = reps[np.isfinite(reps) & ((reps > 0) if positive else True)]
    k = len(reps)
    if k < 3 or not np.isfinite(center) or (positive and center <= 0):
        return float("nan"), float("nan")
    _, se = jackknife(np.log(reps) if positive else reps)
    q = float(scipy.stats.t.ppf(0.5 + level / 2, k - 1)) * float(se)
    if positive:
        return center * math.exp(-q), center * math.exp(q)
    return center - q, center + q


#: Time constants longer than this many lag windows (``1/f_low``) are integrators to the data.
SLOWEST_WINDOWS = 3.0


def resolved_limits(t: Template, ts: float, f_low_hz: float) -> dict[str, tuple[float, float]]:
    """Bounds of the time constants [s] and frequencies [Hz] a window resolves: time constants between a
    twentieth of a sample and :data:`SLOWEST_WINDOWS` lag windows (``T = 1/f_low``; slower is an
    integrator to these data), natural frequencies between ``1/(2π·3T)`` and Nyquist."""
    slowest = SLOWEST_WINDOWS / f_low_hz
    out = {}
    for p in t.parameters:
        if p.unit == "s" and p.name != "delay":
            out[p.name] = (ts / 20, slowest)
        elif p.unit == "Hz":
            out[p.name] = (1.0 / (2 * math.pi * slowest), 0.5 / ts)
    return out


def _at_limit(value: float, bounds: tuple[float, float]) -> bool:
    lo, hi = bounds
    return value <= lo * 1.02 or value >= hi / 1.02


def estimate_physical(tmpl: str, model: Model, window: tuple[np.ndarray, np.ndarray],
                      replicates: Sequence[tuple[np.ndarray, np.ndarray] | None],
                      folds: Sequence[tuple[np.ndarray, np.ndarray] | None],
                      holdout: Callable[[Sequence[Model | None]], float], *, freqs_hz, f_low_hz: float,
                      weights=None, inside: Callable[[Model], float] | None = None,
                      fixed: dict[str, float] | None = None, level: float = 0.95) -> Physical:
    """One template on a judged window (docs/physical.md): started from a fit to the window model's frequency
    response, fitted to the window's correlations ``window = (R_ur, R_yr)`` over the model's lag window,
    refitted to each delete-one-group replicate's correlations (the intervals) and to each training fold's
    (the held-out fit).

    holdout(models per fold) -> held-out fit [%] of those models on the held-out folds; ``f_low_hz`` the
    lowest frequency the window resolves (:func:`resolved_limits`: a parameter at such a limit is
    ``uncertain`` and listed in ``at_limit``); ``inside(model)`` the fraction of judged frequencies where a
    model's response lies inside the window model's band (below :data:`MIN_INSIDE_BAND`: ``poor_fit``).
    """
    t = template(tmpl)
    if model.order == 0:
        return Physical(t.name, "not_identified", {}, message=f"no model to fit ({model.status}): {model.message}")
    try:
        limits = resolved_limits(t, model.ts, f_low_hz)
        guess = fit_physical(model, t, fixed=fixed, freqs_hz=freqs_hz, residual="log", weights=weights, limits=limits)
    except DataShapeError as exc:
        return Physical(t.name, "failed", {}, message=str(exc))
    ts, names = model.ts, guess.fixed
    # The frequency-response fit explored the starts; the correlation fit refines its best one.
    values, success, _ = fit_correlations(t, *window, ts, guess.values, names, limits=limits)

    def refit(corr) -> dict | None:
        if corr is None:
            return None
        v, _, res = fit_correlations(t, *corr, ts, values, names, limits=limits, max_nfev=30, tol=1e-6)
        return v if np.isfinite(res) else None
    holdout_pct = holdout([None if v is None else template_model(t, v, ts) for v in map(refit, folds)])
    freqs = np.asarray(freqs_hz, float)
    g_ref = model.frequency_response(freqs)
    residual = _misfit(t, values, model, freqs, g_ref, float(np.linalg.norm(g_ref)))
    free = [p for p in t.parameters if p.name not in names]
    at_limit = tuple(p.name for p in free if p.name in limits and _at_limit(values[p.name], limits[p.name]))
    inside_pct = float("nan") if inside is None else 100.0 * inside(template_model(t, values, ts))
    model_pct = model.fit.get("holdout_fit_pct", float("nan"))
    status, message = _fit_status(t, success, holdout_pct, model_pct, inside_pct, at_limit, limits)
    # Intervals only for a template that fits (the replicate refits are most of the cost).
    reps = [] if status in ("failed", "poor_fit") else [v for v in map(refit, replicates) if v is not None]
    params: dict[str, Estimate] = {}
    wide = []
    for p in t.parameters:
        value = values[p.name]
        if p.name in names:
            params[p.name] = Estimate(value, value, value, p.unit, p.description)
            continue
        positive = p.positive and value > 0
        lo, hi = _interval(value, np.array([r[p.name] for r in reps]), positive, level) if reps else (math.nan,) * 2
        if p.name == "delay":
            lo = max(lo, 0.0)
            too_wide = (hi - lo) / 2 > MAX_DELAY_HALF_WIDTH_SAMPLES * ts or not np.isfinite(hi)
        elif positive:
            too_wide = not hi / lo <= MAX_SPAN_FACTOR
        else:
            too_wide = not (np.isfinite(lo) and lo * hi > 0 and max(abs(lo), abs(hi)) / min(abs(lo), abs(hi))
                            <= MAX_SPAN_FACTOR)
        if too_wide:
            wide.append(p.name)
        params[p.name] = Estimate(value, lo, hi, p.unit, p.description)
    if status == "ok" and wide:
        status = "uncertain"
        message = f"the data do not pin down {', '.join(wide)} (95 % interval too wide): record longer or excite more"
    if status == "ok" and not model.ok:
        status, message = "not_identified", f"the model is {model.status}: parameters for inspection only"
    return Physical(t.name, status, params, holdout_pct, residual, level, message,
                    fixed=tuple(names), at_limit=at_limit, inside_band_pct=inside_pct)


def _fit_status(t: Template, success: bool, holdout_pct: float, model_pct: float, inside_pct: float,
                at_limit: tuple[str, ...], limits: dict) -> tuple[str, str]:
    """``failed`` / ``poor_fit`` / ``uncertain`` (a parameter at a limit) / ``ok`` before the intervals."""
    err_t, err_m = 1 - holdout_pct / 100, 1 - model_pct / 100
    if not success:
        return "failed", "the fit to the correlations did not converge"
    if not err_t <= POOR_FIT_RATIO * err_m + 0.02:
        return "poor_fit", (f"{t.name} predicts held-out data to {holdout_pct:.1f} % where the model reaches "
                            f"{model_pct:.1f} %: the actuator is not this template (try --template auto or another "
                            f"template)")
    if inside_pct < 100 * MIN_INSIDE_BAND:
        return "poor_fit", (f"{t.name}'s response leaves the model's 95 % band (inside at {inside_pct:.0f} % of the "
                            f"frequencies where its gain is within 40 dB of its peak, needs "
                            f"{100 * MIN_INSIDE_BAND:.0f} %): the actuator is not this template")
    if at_limit:
        units = {p.name: p.unit for p in t.parameters}
        return "uncertain", (f"{', '.join(at_limit)} at the edge of what the window resolves ("
                             + ", ".join(f"{limits[k][0]:.3g}..{limits[k][1]:.3g} {units[k]}" for k in at_limit)
                             + "): the data do not support this template")
    return "ok", ""


def _label(e: Physical) -> str:
    why = "" if e.status == "ok" else f" ({e.status}" + (f", {', '.join(e.at_limit)} at a limit" if e.at_limit
                                                         else "") + ")"
    return f"{e.template} {e.holdout_fit_pct:.1f} %{why}"


def choose_template(estimates: Sequence[Physical]) -> Physical:
    """``auto``: among the templates that fit (``ok``; else ``uncertain``/``not_identified`` with no parameter
    at a limit; else all), the one with the fewest free parameters whose held-out fit is within
    :data:`AUTO_TIE_POINTS` of the best of them."""
    finite = [e for e in estimates if np.isfinite(e.holdout_fit_pct)] or list(estimates)
    ok = [e for e in finite if e.status == "ok"]
    usable = ok or [e for e in finite if e.status in ("uncertain", "not_identified") and not e.at_limit]
    pool = usable or finite
    best = max((e.holdout_fit_pct for e in pool), default=float("nan"))
    tied = [e for e in pool if not e.holdout_fit_pct < best - AUTO_TIE_POINTS] or pool
    pick = min(tied, key=lambda e: (len(e.params) - len(e.fixed), -e.holdout_fit_pct))
    others = ", ".join(_label(e) for e in estimates if e is not pick)
    status, message = pick.status, pick.message
    if not usable:  # every template failed, fits poorly or sits at a limit: the pick keeps its own status
        reason = f"no template fits (held-out fit: {_label(pick)}, {others})"
    else:
        why = (f"the fewest parameters within {AUTO_TIE_POINTS:g} point of the best held-out fit" if len(tied) > 1
               else "the best held-out fit")
        if len(pool) < len(estimates):
            why += " of the templates that fit" if ok else " (no template is ok)"
        reason = f"auto: {pick.template} ({pick.holdout_fit_pct:.1f} %) has {why}; {others}"
    return replace(pick, status=status, message=message, reason=reason,
                   candidates=tuple((e.template, e.holdout_fit_pct) for e in estimates))


# --- bandwidth and phase delay of any model -------------------------------------------------------


#: A model's real pole with a time constant longer than this many lag windows counts as an integrator for
#: the bandwidth (within the window its response is a ramp; measured: docs/physical.md).
INTEGRATOR_WINDOWS = 1.0


def _integrating_poles(poles: np.ndarray, ts: float, f_low_hz: float) -> np.ndarray:
    """Real poles slower than :data:`INTEGRATOR_WINDOWS` lag windows (at most 2): integrators to the data."""
    real = poles[(np.abs(poles.imag) < 1e-9) & (poles.real > 0)].real
    slow = np.sort(real[1 - real < ts * f_low_hz / INTEGRATOR_WINDOWS])[::-1]
    return slow[:2]


def _bandwidth_delay(g: np.ndarray, freqs: np.ndarray, integrators: list[np.ndarray],
                     ts: float) -> np.ndarray:
    """``(M, 2)``: (−3 dB bandwidth [Hz], phase delay [s] there) of ``M`` SISO responses ``g (M, F)``, each with
    its ``integrators`` removed; NaN where there is no −3 dB point."""
    z = np.exp(2j * np.pi * freqs * ts)
    h = np.array(g, dtype=complex)
    for m, ints in enumerate(integrators):
        for p in ints:
            h[m] *= (z - p) / ts
    out = np.full((len(h), 2), np.nan)
    mag = np.abs(h)
    with np.errstate(divide="ignore", invalid="ignore"):
        usable = np.isfinite(mag).all(axis=1) & (mag[:, 0] != 0)
        below = mag < mag[:, :1] * 10 ** (-3 / 20)
    first = np.argmax(below, axis=1)  # the first frequency 3 dB down (0: none, or already at the first)
    rows = np.flatnonzero(usable & below.any(axis=1) & (first > 0))
    if not len(rows):
        return out
    i = first[rows]
    log_f = np.log(freqs)
    lm0, lm1 = np.log(mag[rows, i - 1]), np.log(mag[rows, i])
    target = np.log(mag[rows, 0]) - 3 / 20 * math.log(10)
    log_bw = log_f[i - 1] + (target - lm0) * (log_f[i] - log_f[i - 1]) / (lm1 - lm0)
    sign = np.sign(h[rows, 0].real)
    phase = np.unwrap(np.angle(h[rows] * np.where(sign != 0, sign, 1.0)[:, None]), axis=1)
    step = (log_bw - log_f[i - 1]) / (log_f[i] - log_f[i - 1])
    each = np.arange(len(rows))
    ph_bw = phase[each, i - 1] + step * (phase[each, i] - phase[each, i - 1])  # np.interp's line, per row
    f_bw = np.exp(log_bw)
    out[rows, 0], out[rows, 1] = f_bw, -ph_bw / (2 * np.pi * f_bw)
    return out


def characteristics(model: Model, replicates: Sequence[Model], *, f_low_hz: float,
                    level: float = 0.95) -> tuple[Characteristics, ...]:
    """Bandwidth (−3 dB) and phase delay at the bandwidth, per diagonal channel, with jackknife intervals over
    the replicates (docs/physical.md). Poles slower than ``f_low_hz`` (the lowest frequency the lag window
    resolves) count as integrators and are removed first, so a rate axis reports its lag, not its integrator."""
    if model.order == 0:
        return ()
    nyquist = 0.5 / model.ts
    freqs = np.logspace(math.log10(nyquist) - 4, math.log10(nyquist * 0.999), 400)
    k = len(_integrating_poles(model.poles(), model.ts, f_low_hz))
    every = [model, *replicates]
    same = all(m.a.shape == model.a.shape and m.b.shape == model.b.shape for m in every)
    responses = (frequency_responses(*(np.stack([getattr(m, x) for m in every]) for x in "abcd"), model.ts, freqs)
                 if same else [m.frequency_response(freqs) for m in every])
    integrators = []
    for m in every:
        poles = m.poles()
        ints = _integrating_poles(poles, m.ts, f_low_hz)
        if len(ints) != k:  # same number of integrators as the model (the slowest k poles)
            real = np.sort(poles[np.abs(poles.imag) < 1e-9].real)[::-1]
            ints = real[:k] if len(real) >= k else ints
        integrators.append(ints)
    out = []
    for ch in range(min(model.n_y, model.n_u)):
        with np.errstate(all="ignore"):
            both = _bandwidth_delay(np.stack([g[:, ch, ch] for g in responses]), freqs, integrators, model.ts)
        bw, delay = (float(x) for x in both[0])
        reps = both[1:]
        bw_lo, bw_hi = _interval(bw, reps[:, 0], True, level)
        d_lo, d_hi = _interval(delay, reps[:, 1], False, level)
        out.append(Characteristics(Estimate(bw, bw_lo, bw_hi, "Hz", "-3 dB bandwidth" + (
            f" (of s^{k} G: {k} integrator(s) removed)" if k else "")),
            Estimate(delay, d_lo, d_hi, "s", "phase delay at the bandwidth"), bw, k, (ch, ch)))
    return tuple(out)
