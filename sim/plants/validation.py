"""Closed loops the trust pipeline is judged on (docs/trust.md): none is a plant of :mod:`.plants` or
:mod:`.flight_plants`, and they are split in two.

* :data:`TUNING` — the loops the defaults of :mod:`servoid.core.trust` and :mod:`servoid.core.judge`
  were chosen on (structure-selection rule, band, thresholds).
* :data:`HELD_OUT` — loops built after the defaults were fixed and never used to change them: the
  figures in docs/trust.md and the README come from both sets, reported separately.

Each entry is a factory of a :class:`~servoid.sim.plants.specs.PlantSpec`; :func:`case_data` simulates one
with its excitation. :func:`outer_loop` builds the failure the feedback test exists for: a rate loop
whose reference is the output of an attitude loop that feeds back the measured rate (``r`` is not
exogenous).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import scipy.signal

from servoid.core.lti import from_continuous
from servoid.core.signals import Signals

from servoid.sim.plants.closed_loop import ClosedLoopData, simulate_closed_loop
from servoid.sim.plants.excitation import filtered_white_noise, log_chirp, square_wave
from servoid.sim.plants.flight import quad_roll_rate
from servoid.sim.plants.specs import Controller, PlantSpec


def _second_order(wn: float, zeta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (np.array([[0.0, 1.0], [-wn * wn, -2 * zeta * wn]]), np.array([[0.0], [wn * wn]]),
            np.array([[1.0, 0.0]]))


def _spec(name, a, b, c, d, ts, controller, **noise) -> PlantSpec:
    truth = from_continuous(a, b, c, d, ts, method="truth")
    return PlantSpec(name, name, truth, controller, **noise)


# --- tuning set ----------------------------------------------------------------------------------


def roll_fast(ts: float = 0.001) -> PlantSpec:
    """Integrating roll-rate axis at 1 kHz: 20 ms motor lag, authority 120 rad/s²; PI 0.12 / 0.2 /s."""
    a = np.array([[0.0, 120.0], [0.0, -50.0]])
    return _spec("roll-fast", a, np.array([[0.0], [50.0]]), np.array([[1.0, 0.0]]), np.zeros((1, 1)), ts,
                 Controller.pi(0.12, 0.2 * ts), output_noise_std=0.05, output_noise_pole=0.95, input_noise_std=0.01,
                 excitation_std=0.5)


def resonant_2ms(ts: float = 0.002) -> PlantSpec:
    """5 Hz / ζ 0.7 actuator driving a 25 Hz / ζ 0.08 structural mode, 500 Hz (4 states)."""
    a1, b1, c1 = _second_order(2 * np.pi * 5, 0.7)
    a2, b2, c2 = _second_order(2 * np.pi * 25, 0.08)
    a = np.block([[a1, np.zeros((2, 2))], [b2 @ c1, a2]])
    return _spec("resonant-2ms", a, np.vstack([b1, np.zeros((2, 1))]), np.hstack([np.zeros((1, 2)), c2]),
                 np.zeros((1, 1)), ts, Controller.pi(0.6, 0.03), output_noise_std=0.1)


def mimo_lag_servo(ts: float = 0.004) -> PlantSpec:
    """2×2: a 40 ms lag and a 7 Hz / ζ 0.5 servo, cross-coupled (−40 %, +25 %); 3 states."""
    a2, b2, c2 = _second_order(2 * np.pi * 7, 0.5)
    a = np.block([[np.array([[-25.0]]), np.zeros((1, 2))], [np.zeros((2, 1)), a2]])
    b = np.block([[np.array([[25.0, -10.0]])], [0.25 * b2, b2]])
    c = np.block([[np.ones((1, 1)), np.zeros((1, 2))], [np.zeros((1, 1)), c2]])
    return _spec("mimo-lag-servo", a, b, c, np.zeros((2, 2)), ts, Controller.pi(0.5, 0.05, channels=2),
                 output_noise_std=0.2)


def lead_lag(ts: float = 0.005) -> PlantSpec:
    """Lead-lag with feedthrough: ``0.2 (s + 20)/(s + 5)`` (``D = 0.2``); identify with ``estimate_d``."""
    return _spec("lead-lag", np.array([[-5.0]]), np.array([[1.0]]), np.array([[3.0]]), np.array([[0.2]]), ts,
                 Controller.pi(0.5, 0.1), output_noise_std=0.1)


def esc_slow(ts: float = 0.02) -> PlantSpec:
    """ESC/motor at 50 Hz telemetry: first order, 80 ms."""
    return _spec("esc-slow", np.array([[-12.5]]), np.array([[12.5]]), np.eye(1), np.zeros((1, 1)), ts,
                 Controller.pi(0.5, 0.2), output_noise_std=0.05, output_noise_pole=0.7)


# --- held-out set --------------------------------------------------------------------------------


def tilt_servo(ts: float = 0.0025) -> PlantSpec:
    """Tilt-rotor servo at 400 Hz: a 15 ms lag in front of a 9 Hz / ζ 0.45 mechanism (3 states)."""
    a1, b1, c1 = _second_order(2 * np.pi * 9, 0.45)
    a = np.block([[np.array([[-1 / 0.015]]), np.zeros((1, 2))], [b1, a1]])
    return _spec("tilt-servo", a, np.vstack([[[1 / 0.015]], np.zeros((2, 1))]), np.hstack([np.zeros((1, 1)), c1]),
                 np.zeros((1, 1)), ts, Controller.pi(0.7, 0.04), output_noise_std=0.15)


def pitch_two_lags(ts: float = 0.002) -> PlantSpec:
    """Integrating pitch-rate axis at 500 Hz with two lags (ESC 8 ms, rotor 30 ms): 3 states."""
    a = np.array([[0.0, 90.0, 0.0], [0.0, -1 / 0.03, 1 / 0.03], [0.0, 0.0, -1 / 0.008]])
    return _spec("pitch-2lag", a, np.array([[0.0], [0.0], [1 / 0.008]]), np.array([[1.0, 0.0, 0.0]]),
                 np.zeros((1, 1)), ts, Controller.pi(0.1, 0.15 * ts), output_noise_std=0.04, output_noise_pole=0.9,
                 input_noise_std=0.005, excitation_std=0.6)


def mimo_resonant(ts: float = 0.003) -> PlantSpec:
    """2×2 servo pair, 6 Hz / ζ 0.35 and 14 Hz / ζ 0.6, coupled in input and output (4 states)."""
    a1, b1, c1 = _second_order(2 * np.pi * 6, 0.35)
    a2, b2, c2 = _second_order(2 * np.pi * 14, 0.6)
    a = np.block([[a1, np.zeros((2, 2))], [np.zeros((2, 2)), a2]])
    b = np.block([[b1, 0.5 * b1], [-0.3 * b2, b2]])
    c = np.block([[c1, 0.2 * c2], [np.zeros((1, 2)), c2]])
    return _spec("mimo-resonant", a, b, c, np.zeros((2, 2)), ts, Controller.pi(0.5, 0.04, channels=2),
                 output_noise_std=0.2)


def esc_fast(ts: float = 0.0005) -> PlantSpec:
    """ESC at 2 kHz: first order, 30 ms, gain 2."""
    return _spec("esc-2khz", np.array([[-1 / 0.03]]), np.array([[2 / 0.03]]), np.eye(1), np.zeros((1, 1)), ts,
                 Controller.pi(0.3, 0.3 * ts / 0.03), output_noise_std=0.1, output_noise_pole=0.8)


TUNING: dict[str, Callable[[], PlantSpec]] = {
    "roll-fast": roll_fast, "resonant-2ms": resonant_2ms, "mimo-lag-servo": mimo_lag_servo, "lead-lag": lead_lag,
    "esc-slow": esc_slow,
}
HELD_OUT: dict[str, Callable[[], PlantSpec]] = {
    "tilt-servo": tilt_servo, "pitch-2lag": pitch_two_lags, "mimo-resonant": mimo_resonant, "esc-2khz": esc_fast,
}
#: Cases whose plant has a direct feedthrough (identified with ``estimate_d=True``).
FEEDTHROUGH = ("lead-lag",)


def case_data(spec: PlantSpec, n: int, seed: int, excitation: str = "noise") -> ClosedLoopData:
    """``n`` samples of the loop with ``seed``: the paper's filtered noise, or a square wave / log chirp."""
    rng = np.random.default_rng(seed)
    exc = None
    n_r = spec.truth.n_y
    if excitation == "square":
        exc = np.hstack([square_wave(n, spec.ts, period_s=1.0 + 0.3 * k, amplitude=spec.excitation_std)
                         for k in range(n_r)])
    elif excitation == "chirp":
        exc = np.hstack([log_chirp(n, spec.ts, f_start_hz=0.5, f_stop_hz=min(40.0, 0.4 / spec.ts),
                                   amplitude=spec.excitation_std) for _ in range(n_r)])
    elif excitation != "noise":
        raise ValueError(f"excitation must be noise, square or chirp, got {excitation!r}")
    return simulate_closed_loop(spec, n, rng, excitation=exc)


def outer_loop(n: int, seed: int, *, attitude_gain: float = 6.0, inner_excitation: float = 0.0,
               pilot: float = 0.0, spec: PlantSpec | None = None) -> Signals:
    """A rate loop under an attitude loop: ``r = k (θ_ref − θ) + e``, ``θ = Σ ts·y`` — the rate
    setpoint reacts to the measured rate, so ``r`` is **not** exogenous (hover: ``pilot = 0`` and
    ``inner_excitation = 0``, all of ``r`` is feedback of the noise). ``spec`` defaults to the
    quadrotor roll-rate loop of :func:`servoid.sim.plants.flight.quad_roll_rate`."""
    if spec is None:
        spec = quad_roll_rate().spec
    p, ctrl, ts = spec.truth, spec.controller, spec.ts
    rng = np.random.default_rng(seed)
    theta_ref = pilot * filtered_white_noise(rng, n, cutoff=0.05)[:, 0] if pilot else np.zeros(n)
    extra = inner_excitation * filtered_white_noise(rng, n)[:, 0] if inner_excitation else np.zeros(n)
    v = spec.output_noise_std * scipy.signal.lfilter([1.0], [1.0, -spec.output_noise_pole], rng.standard_normal(n))
    eta = spec.input_noise_std * rng.standard_normal(n)
    xp, xk, theta = np.zeros(p.order), np.zeros(ctrl.a.shape[0]), 0.0
    r, u, y = np.zeros(n), np.zeros(n), np.zeros(n)
    for k in range(n):
        y[k] = p.c[0] @ xp + v[k]
        r[k] = attitude_gain * (theta_ref[k] - theta) + extra[k]
        e = r[k] - y[k]
        u[k] = (ctrl.c @ xk)[0] + ctrl.d[0, 0] * e + eta[k]
        xk = ctrl.a @ xk + ctrl.b[:, 0] * e
        xp = p.a @ xp + p.b[:, 0] * u[k]
        theta += ts * y[k]
    return Signals(r=r, u=u, y=y, ts=ts)
