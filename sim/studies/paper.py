"""The paper's studies (She & Zhao 2018, §4), as pure computation: the Monte Carlo comparison of
Figs. 3–9 and the Table 1 convergence experiment. ``servoid paper …`` (:mod:`servoid.paper_cmd`)
draws the figures and prints the tables; the numbers and why they were chosen: ``docs/REPORT.md``.

**Monte Carlo** (:func:`monte_carlo`). The paper's induction motor (§4.1, eq. 34–36) in its stator
current loop (:func:`servoid.sim.plants.flight.induction_motor`: ``ts = 1e-4`` s, decoupled PI
``kp = 50``, ``ki = 1``/sample, 1 A of Butterworth-filtered white noise (4th order, 0.8·Nyquist) on
each current reference, 0.05 A coloured sensor noise, 1 V white voltage noise). Run ``k`` simulates
``samples`` samples with ``numpy.random.default_rng(k)`` and identifies a 4-state model with every
method, each at its own horizon (:data:`METHOD_SETTINGS`, the best of a sweep for each method).
Per run and method: the amplitude ``|G(e^{jωts})|`` on a log-spaced Bode grid, the poles, the
relative frequency-response error (:func:`servoid.core.lti.frequency_response_error`, 200 linear
frequencies up to Nyquist) and the pole error (:func:`servoid.core.lti.pole_distance`: largest
distance, in the z-plane, from a true pole to its matched estimate).

**Table 1** (:func:`table1_experiment`). Same loop; the rotor speed steps from 750 to 1200 r/min at
``t = 8`` s (pole pairs 2, so the electrical speed ``p ωr`` in ``A`` goes from 157.08 to 251.33 rad/s;
:func:`simulate_speed_step` switches the plant's ``A`` with the loop state carried across). The
correlations are streamed block by block into a :class:`~servoid.core.correlation.CorrelationAccumulator`
that is **restarted at the step** (strategy ``"restart"``, the default): the speed is measured — the
grey-box fit needs it anyway — so the step time is known, and after it every sample is a sample of
the new plant: equal weights on all of them is the minimum-variance unbiased choice while the plant
stays constant. Exponential forgetting (``"forgetting"``) keeps a decaying share of the old plant
(bias) and throws away new samples (variance); never restarting (``"none"``) mixes both plants
for good. Both are available for comparison. At ``t = 9, 13, 17, 21`` s the model is identified
from the accumulated correlations and Rr, Lm are fitted by the grey-box template (Rs, Ls, Lr, pole
pairs and the new speed known; :func:`servoid.core.physical.fit_physical`).

Pure numpy/scipy + :mod:`servoid.core` + :mod:`servoid.sim`; progress is reported through a callback.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.signal
from servoid.core import (
    CorrConfig,
    CorrelationAccumulator,
    Model,
    Signals,
    fit_physical,
    identify,
    identify_correlations,
    identify_pbsid,
    identify_simpca,
    identify_sopim,
)
from servoid.core.lti import frequency_response_error, from_continuous, pole_distance
from servoid.core.physical import induction_motor_continuous, sampled_response

from servoid.sim.plants.closed_loop import closed_loop_matrices, simulate_closed_loop
from servoid.sim.plants.excitation import filtered_white_noise
from servoid.sim.plants.flight import induction_motor, induction_motor_matrices
from servoid.sim.plants.specs import PlantSpec

#: The methods of the Monte Carlo study, in the order of the figures.
MC_METHODS: tuple[str, ...] = ("corr", "sopim", "simpca", "moesp", "pbsid")
#: Samples per Monte Carlo run (5 s at ts = 1e-4 s); see docs/REPORT.md for the sweep behind it.
MC_SAMPLES = 50_000
#: The induction motor's true order (2 complex states → 4 real).
MC_ORDER = 4
#: Per-method options, each the best of a sweep at N = 5e4 (docs/REPORT.md, "Choice of horizons").
#: ``horizon`` is the future window ``f``; ``past`` the past window ``p`` of the IV baselines.
METHOD_SETTINGS: dict[str, dict] = {
    "corr": {"horizon": 120},
    "sopim": {"horizon": 100, "past": 20},
    "simpca": {"horizon": 100, "past": 20},
    "moesp": {"horizon": 10},
    "pbsid": {"horizon": 60, "past": 120},
}
#: Bode grid of the figures: 240 log-spaced frequencies, 1 Hz … Nyquist (5 kHz).
BODE_POINTS = 240

# --- Table 1 ------------------------------------------------------------------------------------
#: The paper's Table 1 (identification error after the speed step at t = 8 s; read as percent).
PAPER_TABLE1: dict[str, list] = {"t": [9, 13, 17, 21], "rr_error_pct": [5.363, 2.585, 0.822, 0.287],
                                 "lm_error_pct": [8.351, 5.262, 2.185, 0.873]}
TABLE1_TIMES: tuple[float, ...] = (9.0, 13.0, 17.0, 21.0)
#: Horizon of the correlation method in the Table 1 experiment (docs/REPORT.md, "Table 1").
TABLE1_HORIZON = 200
POLE_PAIRS = 2
#: The motor's true parameters (docs/method.md §9; Rs, Ls, Lr are the known ones of the grey-box fit).
MOTOR = {"Rs": 10.0, "Rr": 6.58, "Ls": 0.31, "Lr": 0.31, "Lm": 0.27}
STRATEGIES: tuple[str, ...] = ("restart", "forgetting", "none")

Progress = Callable[[str], None]


def rpm_to_rad_s(rpm: float) -> float:
    """Mechanical speed r/min → rad/s."""
    return float(rpm) * 2.0 * math.pi / 60.0


def induction_motor_spec(omega_r: float | None = None, *, output_noise_std: float | None = None) -> PlantSpec:
    """The Monte Carlo loop (:func:`servoid.sim.plants.flight.induction_motor`) at mechanical rotor
    speed ``omega_r`` [rad/s] (default: the paper's 157.08), optionally with another sensor-noise
    standard deviation [A]. Controller, excitation and the other noises are unchanged."""
    spec = induction_motor().spec
    changes = {}
    if omega_r is not None:
        a, b, c = induction_motor_matrices(omega_r=float(omega_r), pole_pairs=POLE_PAIRS)
        changes["truth"] = from_continuous(a, b, c, np.zeros((2, 2)), spec.ts, method="truth")
        changes["name"] = f"{spec.name}@{omega_r:.2f}rad/s"
    if output_noise_std is not None:
        changes["output_noise_std"] = float(output_noise_std)
    return dataclasses.replace(spec, **changes) if changes else spec


def identify_method(signals: Signals, method: str, order: int = MC_ORDER, settings: dict | None = None) -> Model:
    """Identify with ``method`` and its options (``settings``: ``horizon``, ``past``, ``columns``)."""
    s = dict(METHOD_SETTINGS.get(method, {}) if settings is None else settings)
    horizon = int(s.get("horizon", 10))
    if method == "corr":
        # The paper's method at the study's fixed structure (the plain fit, as every baseline is).
        return identify(signals, order=order, horizon=horizon, columns=s.get("columns"), trust=None)
    if method == "sopim":
        return identify_sopim(signals, order=order, horizon=horizon, past=s.get("past"))
    if method == "simpca":
        return identify_simpca(signals, order=order, horizon=horizon, past=s.get("past"))
    if method == "pbsid":
        return identify_pbsid(signals, order=order, horizon=horizon, past=s.get("past"))
    if method == "moesp":
        return identify(signals, order=order, horizon=horizon, method="moesp")
    raise ValueError(f"unknown method {method!r}; choose from {', '.join(MC_METHODS)}")


def bode_grid(ts: float, count: int = BODE_POINTS) -> np.ndarray:
    """Log-spaced frequencies from 1 Hz to Nyquist [Hz]."""
    return np.geomspace(1.0, 0.5 / ts, count)


# --- Monte Carlo --------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class MethodRuns:
    """One method's Monte Carlo results, run ``k`` at index ``k`` (seed ``seeds[k]``).

    amplitude : (runs, n_freq, n_y, n_u) — ``|G|`` on the Bode grid (NaN for a failed run)
    poles : (runs, order) complex — sorted as :meth:`Model.poles` (NaN for a failed run)
    fr_error, pole_error : (runs,) — ``inf`` for a failed run
    status : per run, the model's status (``"ok"`` or why not)
    seconds : (runs,) — identification time (simulation excluded)
    """

    method: str
    settings: dict
    amplitude: np.ndarray
    poles: np.ndarray
    fr_error: np.ndarray
    pole_error: np.ndarray
    status: tuple[str, ...]
    seconds: np.ndarray

    def summary(self) -> dict:
        ok = np.array([s == "ok" for s in self.status])
        fr, pe = self.fr_error, self.pole_error
        return {"method": self.method, "settings": dict(self.settings), "runs": len(fr), "ok": int(ok.sum()),
                "fr_error_median": _q(fr, 50), "fr_error_p90": _q(fr, 90),
                "pole_error_median": _q(pe, 50), "pole_error_p90": _q(pe, 90),
                "seconds_median": _q(self.seconds, 50), "seconds_total": float(np.sum(self.seconds))}


def _q(x: np.ndarray, q: float) -> float:
    """Percentile with failed runs (inf) counted as the worst (the median of 3 with 2 fails is inf)."""
    return float(np.percentile(np.asarray(x, float), q, method="linear")) if len(x) else float("nan")


@dataclass(frozen=True, slots=True, eq=False)
class MonteCarloResult:
    """Everything a figure or table of the Monte Carlo study needs."""

    samples: int
    order: int
    seeds: tuple[int, ...]
    ts: float
    freqs_hz: np.ndarray
    truth_amplitude: np.ndarray  # (n_freq, n_y, n_u)
    truth_poles: np.ndarray  # (order,) complex
    methods: dict[str, MethodRuns] = field(default_factory=dict)
    seconds: float = 0.0

    def summary(self) -> dict:
        """JSON-ready: the set-up and, per method, median / p90 of FR and pole error (plus per-run errors)."""
        return {
            "experiment": "induction motor Monte Carlo (She & Zhao 2018, Figs. 3-9)",
            "plant": induction_motor().spec.description,
            "samples": self.samples, "order": self.order, "ts": self.ts, "runs": len(self.seeds),
            "seeds": list(self.seeds),
            "fr_error": "||G_hat - G||_2 / ||G||_2 over 200 linear frequencies (0, Nyquist], all 4 channels",
            "pole_error": "largest z-plane distance from a true pole to its matched estimated pole",
            "truth_poles": [[float(p.real), float(p.imag)] for p in self.truth_poles],
            "methods": {m: {**r.summary(), "fr_error_runs": [_finite(v) for v in r.fr_error],
                            "pole_error_runs": [_finite(v) for v in r.pole_error],
                            "status_runs": list(r.status)} for m, r in self.methods.items()},
            "wall_seconds": self.seconds,
        }

    def markdown_table(self) -> str:
        lines = [f"Induction motor Monte Carlo: {len(self.seeds)} runs, N = {self.samples}, order {self.order}",
                 "",
                 ("| method | settings | ok | FR error median | FR error p90 | pole error median | pole error p90 "
                  "| s/run |"),
                 "|---|---|---|---|---|---|---|---|"]
        for m, r in self.methods.items():
            s = r.summary()
            opts = ", ".join(f"{k} {v}" for k, v in r.settings.items())
            lines.append(f"| {m} | {opts} | {s['ok']}/{s['runs']} | {s['fr_error_median']:.4f} | "
                         f"{s['fr_error_p90']:.4f} | {s['pole_error_median']:.2e} | {s['pole_error_p90']:.2e} | "
                         f"{s['seconds_median']:.2f} |")
        return "\n".join(lines)


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def monte_carlo(runs: int = 50, *, samples: int = MC_SAMPLES, methods: Sequence[str] = MC_METHODS,
                order: int = MC_ORDER, settings: dict[str, dict] | None = None, first_seed: int = 0,
                freqs_hz=None, progress: Progress | None = None) -> MonteCarloResult:
    """The Monte Carlo study (module docstring); run ``k`` uses seed ``first_seed + k``.

    ``settings`` overrides :data:`METHOD_SETTINGS` per method; ``progress(text)`` is called after
    every identification (``runs · len(methods)`` calls).
    """
    unknown = [m for m in methods if m not in MC_METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {', '.join(unknown)}; choose from {', '.join(MC_METHODS)}")
    if runs < 1 or samples < 1:
        raise ValueError(f"runs and samples must be positive, got {runs}, {samples}")
    t_start = time.perf_counter()
    spec = induction_motor_spec()
    truth = spec.truth
    freqs = bode_grid(truth.ts) if freqs_hz is None else np.asarray(freqs_hz, float)
    opts = {m: dict((settings or {}).get(m, METHOD_SETTINGS[m])) for m in methods}
    seeds = tuple(range(first_seed, first_seed + runs))
    n_f, n_y, n_u = len(freqs), truth.n_y, truth.n_u
    amp = {m: np.full((runs, n_f, n_y, n_u), np.nan) for m in methods}
    poles = {m: np.full((runs, order), np.nan + 1j * np.nan) for m in methods}
    fr = {m: np.full(runs, np.inf) for m in methods}
    pe = {m: np.full(runs, np.inf) for m in methods}
    status = {m: [""] * runs for m in methods}
    secs = {m: np.zeros(runs) for m in methods}
    for k, seed in enumerate(seeds):
        signals = simulate_closed_loop(spec, samples, np.random.default_rng(seed)).signals
        for m in methods:
            t0 = time.perf_counter()
            try:
                model = identify_method(signals, m, order, opts[m])
            except Exception as exc:  # noqa: BLE001 - a baseline that raises counts as a failed run, never stops the study
                model = Model.failed("error", f"{type(exc).__name__}: {exc}", ts=truth.ts, n_u=n_u, n_y=n_y, method=m)
            secs[m][k] = time.perf_counter() - t0
            status[m][k] = model.status if model.ok else f"{model.status}: {model.message}"
            if model.ok:
                amp[m][k] = np.abs(model.frequency_response(freqs))
                p = model.poles()
                poles[m][k, :min(order, len(p))] = p[:order]
                fr[m][k] = frequency_response_error(model, truth)
                pe[m][k] = pole_distance(model, truth)
            if progress is not None:
                progress(f"run {k + 1}/{runs} {m}")
    out = {m: MethodRuns(m, opts[m], amp[m], poles[m], fr[m], pe[m], tuple(status[m]), secs[m]) for m in methods}
    return MonteCarloResult(samples, order, seeds, truth.ts, freqs, np.abs(truth.frequency_response(freqs)),
                            truth.poles(), out, time.perf_counter() - t_start)


# --- Table 1: speed step -----------------------------------------------------------------------


def _modal_run(a, b, c, d, w: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Output of ``x+ = A x + B w``, ``y = C x + D w`` from ``x(0) = x0`` and the state after the
    last sample, mode by mode (as :func:`servoid.sim.plants.closed_loop.simulate_closed_loop`)."""
    lam, v = np.linalg.eig(a)
    if np.linalg.cond(v) > 1e10:
        raise ValueError("closed-loop matrix is not diagonalisable enough for modal simulation")
    g = np.linalg.solve(v, b) @ w.T  # (n, N)
    z0 = np.linalg.solve(v, x0.astype(complex))
    k = np.arange(w.shape[0])
    z = np.empty_like(g)
    for i, li in enumerate(lam):
        z[i] = scipy.signal.lfilter([0.0, 1.0], [1.0, -li], g[i]) + z0[i] * li ** k
    z_end = lam * z[:, -1] + g[:, -1] if w.shape[0] else z0
    return (c @ v @ z).real.T + w @ d.T, (v @ z_end).real


def simulate_speed_step(before: PlantSpec, after: PlantSpec, n_before: int, n_samples: int,
                        rng: np.random.Generator) -> Signals:
    """``n_samples`` of the loop of ``before`` that becomes the loop of ``after`` at sample ``n_before``.

    The two specs must share the controller and noises (only the plant's matrices change, e.g. with
    the rotor speed); plant and controller states carry across the switch. Noises are drawn exactly
    as :func:`~servoid.sim.plants.closed_loop.simulate_closed_loop` draws them, so with ``before == after``
    the result equals its output for the same generator.
    """
    if not 0 <= n_before <= n_samples:
        raise ValueError(f"need 0 <= n_before <= n_samples, got {n_before}, {n_samples}")
    if before.excite != "r1" or after.excite != "r1":
        raise ValueError("simulate_speed_step excites at r1 only")
    n_u, n_y = before.truth.n_u, before.truth.n_y
    r1 = filtered_white_noise(rng, n_samples, channels=n_y, std=before.excitation_std)
    r2 = np.zeros((n_samples, n_u))
    white = rng.standard_normal((n_samples, n_y))
    v = before.output_noise_std * scipy.signal.lfilter([1.0], [1.0, -before.output_noise_pole], white, axis=0)
    eta = before.input_noise_std * rng.standard_normal((n_samples, n_u))
    w = np.hstack([r1, r2, v, eta])
    x = np.zeros(closed_loop_matrices(before)[0].shape[0])
    outs = []
    for spec, part in ((before, slice(0, n_before)), (after, slice(n_before, n_samples))):
        a, b, c, d = closed_loop_matrices(spec)
        if np.max(np.abs(np.linalg.eigvals(a))) >= 1:
            raise ValueError(f"the loop of plant {spec.name!r} is unstable")
        out, x = _modal_run(a, b, c, d, w[part], x)
        outs.append(out)
    out = np.vstack(outs)
    return Signals(r=r1, u=out[:, :n_u], y=out[:, n_u:], ts=before.ts)


def physical_parameters(model: Model, omega_r: float) -> dict[str, float]:
    """Grey-box Rr, Lm of ``model`` (Rs, Ls, Lr, pole pairs and the speed ``omega_r`` [rad/s] known),
    their errors [%] against :data:`MOTOR` and the fit's residual."""
    fixed = {"Rs": MOTOR["Rs"], "Ls": MOTOR["Ls"], "Lr": MOTOR["Lr"], "pole_pairs": float(POLE_PAIRS),
             "omega_r": float(omega_r)}
    fit = fit_physical(model, "induction-motor", fixed=fixed)
    rr, lm = fit.values["Rr"], fit.values["Lm"]
    return {"Rr": rr, "Lm": lm, "rr_error_pct": 100.0 * abs(rr - MOTOR["Rr"]) / MOTOR["Rr"],
            "lm_error_pct": 100.0 * abs(lm - MOTOR["Lm"]) / MOTOR["Lm"], "residual": fit.residual,
            "success": fit.success}


@dataclass(frozen=True, slots=True)
class Table1Config:
    """The convergence experiment's set-up (module docstring; defaults = docs/REPORT.md's).

    horizon : ``f`` of the correlation method (``j = 4 f`` columns, lags ``[−f, 4f − 1]``)
    output_noise_std : current-sensor noise [A] (default: the Monte Carlo plant's 0.05)
    forgetting : λ of strategy ``"forgetting"`` (default: memory 2 s)
    block_s : length of the blocks pushed into the accumulator [s]
    """

    seed: int = 0
    speed_before_rpm: float = 750.0
    speed_after_rpm: float = 1200.0
    t_step: float = 8.0
    times: tuple[float, ...] = TABLE1_TIMES
    horizon: int = TABLE1_HORIZON
    order: int = MC_ORDER
    strategy: str = "restart"
    forgetting: float | None = None
    output_noise_std: float | None = None
    block_s: float = 0.1

    def __post_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {', '.join(STRATEGIES)}, got {self.strategy!r}")
        if not self.times or min(self.times) <= self.t_step or list(self.times) != sorted(self.times):
            raise ValueError(f"times must be increasing and after the step at {self.t_step} s, got {self.times}")

    def lam(self, ts: float) -> float:
        return self.forgetting if self.forgetting is not None else 1.0 - ts / 2.0


@dataclass(frozen=True, slots=True, eq=False)
class Table1Result:
    config: Table1Config
    times: tuple[float, ...]
    rr: tuple[float, ...]
    lm: tuple[float, ...]
    rr_error_pct: tuple[float, ...]
    lm_error_pct: tuple[float, ...]
    fr_error: tuple[float, ...]
    samples_used: tuple[int, ...]
    status: tuple[str, ...]
    seconds: float
    rr_interval: tuple[tuple[float, float], ...] = ()
    lm_interval: tuple[tuple[float, float], ...] = ()

    def contract(self) -> dict:
        """``{"t": [...], "rr_error_pct": [...], "lm_error_pct": [...]}`` (``servoid paper table1 --json``)."""
        return {"t": [int(t) if float(t).is_integer() else float(t) for t in self.times],
                "rr_error_pct": [_finite(v) for v in self.rr_error_pct],
                "lm_error_pct": [_finite(v) for v in self.lm_error_pct]}


def table1_experiment(config: Table1Config = Table1Config(), *, progress: Progress | None = None) -> Table1Result:
    """Run the speed-step experiment once (seed ``config.seed``); see the module docstring."""
    t_start = time.perf_counter()
    w1, w2 = rpm_to_rad_s(config.speed_before_rpm), rpm_to_rad_s(config.speed_after_rpm)
    before = induction_motor_spec(w1, output_noise_std=config.output_noise_std)
    after = induction_motor_spec(w2, output_noise_std=config.output_noise_std)
    ts = before.ts
    n_step = round(config.t_step / ts)
    stops = [round(t / ts) for t in config.times]
    signals = simulate_speed_step(before, after, n_step, stops[-1], np.random.default_rng(config.seed))
    corr_config = CorrConfig(horizon=config.horizon, order=config.order)
    tau0, tau1 = corr_config.lag_window(2, 2, 2)
    block = max(1, round(config.block_s / ts))
    forgetting = config.lam(ts) if config.strategy == "forgetting" else None

    def new_acc():
        return CorrelationAccumulator(tau0, tau1, n_r=2, n_u=2, n_y=2, ts=ts, forgetting=forgetting)

    acc, k, since = new_acc(), 0, 0
    rows = []
    marks = sorted(set([n_step] + stops))
    for mark in marks:
        while k < mark:
            e = min(k + block, mark)
            acc.push(signals.r[k:e], signals.u[k:e], signals.y[k:e])
            since += e - k
            k = e
        if mark == n_step and config.strategy == "restart":
            acc, since = new_acc(), 0
        if mark in stops:
            model = identify_correlations(acc.correlations(), corr_config)
            if model.ok:
                p = physical_parameters(model, w2)
                rows.append((p["Rr"], p["Lm"], p["rr_error_pct"], p["lm_error_pct"],
                             frequency_response_error(model, after.truth), since, "ok"))
            else:
                nan = float("nan")
                rows.append((nan, nan, nan, nan, float("inf"), since, f"{model.status}: {model.message}"))
            if progress is not None:
                progress(f"t = {mark * ts:g} s")
    cols = list(zip(*rows))
    return Table1Result(config, tuple(float(t) for t in config.times), *(tuple(c) for c in cols[:5]),
                        tuple(int(s) for s in cols[5]), tuple(cols[6]), time.perf_counter() - t_start)


def table1_study(seeds: int, config: Table1Config = Table1Config(), *, progress: Progress | None = None
                 ) -> list[Table1Result]:
    """:func:`table1_experiment` for seeds ``config.seed … config.seed + seeds − 1``."""
    return [table1_experiment(dataclasses.replace(config, seed=config.seed + i), progress=progress)
            for i in range(seeds)]


def rr_lm_information(samples: int, *, omega_r: float | None = None, output_noise_std: float | None = None,
                      points: int = 4000) -> dict[str, float]:
    """Cramér–Rao lower bound (1 σ, in %) on Rr and Lm from ``samples`` samples of the loop, for any
    unbiased estimator that uses only the part of ``u`` driven by the excitation ``r`` (IV type,
    as the correlation method and the baselines with ``r`` instruments)::

        I = (1/2π) ∫ Re tr(ψ_iᴴ Φ_v⁻¹ ψ_j Φ_u^r) dω,   ψ_i = ∂G/∂log θ_i,
        Φ_u^r = S K Φ_r Kᴴ Sᴴ,  S = (I + K G)⁻¹,  Φ_v = σ_v² / |1 − p e^{−jω}|²

    (asymptotic covariance of the optimal instrumental-variable estimator in closed loop); the
    bound is ``√(I⁻¹/N)`` relative. ``omega_r`` default: the step's final speed (1200 r/min).
    """
    spec = induction_motor_spec(omega_r, output_noise_std=output_noise_std)
    w_mech = rpm_to_rad_s(1200.0) if omega_r is None else float(omega_r)
    ts = spec.ts
    f = (np.arange(points) + 0.5) / points * 0.5 / ts
    z = np.exp(1j * 2 * np.pi * f * ts)

    def g_of(rr, lm):
        a, b, c = induction_motor_continuous(rs=MOTOR["Rs"], rr=rr, ls=MOTOR["Ls"], lr=MOTOR["Lr"], lm=lm,
                                             pole_pairs=POLE_PAIRS, omega_r=w_mech)
        return sampled_response(a, b, c, np.zeros((2, 2)), 0.0, ts, f)

    eps = 1e-6
    g = g_of(MOTOR["Rr"], MOTOR["Lm"])
    d_rr = (g_of(MOTOR["Rr"] * (1 + eps), MOTOR["Lm"]) - g_of(MOTOR["Rr"] * (1 - eps), MOTOR["Lm"])) / (2 * eps)
    d_lm = (g_of(MOTOR["Rr"], MOTOR["Lm"] * (1 + eps)) - g_of(MOTOR["Rr"], MOTOR["Lm"] * (1 - eps))) / (2 * eps)
    k = spec.controller
    # Controller response K(z) = Ck (zI − Ak)⁻¹ Bk + Dk (per frequency).
    n_k = k.a.shape[0]
    kz = k.c[None] @ np.linalg.solve(z[:, None, None] * np.eye(n_k) - k.a, np.broadcast_to(k.b, (points,) + k.b.shape)) + k.d
    bb, aa = scipy.signal.butter(4, 0.8)
    _, hr = scipy.signal.freqz(bb, aa, worN=2 * np.pi * f * ts)
    s = np.linalg.inv(np.eye(2) + kz @ g)
    t = s @ kz * (hr * spec.excitation_std)[:, None, None]
    phi_u = t @ np.conj(np.transpose(t, (0, 2, 1)))
    phi_v = spec.output_noise_std ** 2 / np.abs(1 - spec.output_noise_pole / z) ** 2
    psi = (d_rr, d_lm)
    info = np.zeros((2, 2))
    for i in range(2):
        for j in range(2):
            tr = np.trace(np.conj(np.transpose(psi[i], (0, 2, 1))) @ psi[j] @ phi_u, axis1=1, axis2=2)
            info[i, j] = float(np.mean(tr.real / phi_v))
    cov = np.linalg.inv(samples * info)
    return {"rr_std_pct": 100 * math.sqrt(cov[0, 0]), "lm_std_pct": 100 * math.sqrt(cov[1, 1])}
