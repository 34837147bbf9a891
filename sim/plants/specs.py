"""Simulated actuator plants with their controllers: the ground truth of servoid's tests.

Every plant is linear, discretised by zero-order hold at its ``ts``, and comes with a discrete
controller that stabilises it, the place where the excitation enters (``r1`` = reference,
``r2`` = added to the command) and the noise levels of the servo benchmark of docs/method.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from servoid.core.lti import from_continuous
from servoid.core.model import Model


@dataclass(frozen=True, slots=True, eq=False)
class Controller:
    """Discrete controller ``xk+ = Ak xk + Bk e``, ``u = Ck xk + Dk e`` with ``e = r1 − y``."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray

    @classmethod
    def pi(cls, kp: float, ki: float, channels: int = 1) -> "Controller":
        """``u(k) = kp e(k) + ki Σ_{i≤k} e(i)`` per channel (docs/method.md §9)."""
        eye = np.eye(channels)
        return cls(eye.copy(), eye.copy(), ki * eye, (kp + ki) * eye)


@dataclass(frozen=True, slots=True, eq=False)
class PlantSpec:
    """A plant, its loop and its disturbances.

    output_noise_std / output_noise_pole : white noise through ``1/(1 − p z⁻¹)`` scaled by std.
    input_noise_std : white noise added to the command.
    excite : where the exogenous signal enters: ``"r1"`` (reference), ``"r2"`` (command) or both.
    """

    name: str
    description: str
    truth: Model
    controller: Controller
    excite: Literal["r1", "r2", "both"] = "r1"
    excitation_std: float = 1.0
    output_noise_std: float = 0.5
    output_noise_pole: float = 0.9
    input_noise_std: float = 0.1

    @property
    def ts(self) -> float:
        return self.truth.ts


def _second_order(wn: float, zeta: float, gain: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous ``gain·wn²/(s² + 2ζwn s + wn²)`` in controllable form, output = position."""
    a = np.array([[0.0, 1.0], [-wn * wn, -2 * zeta * wn]])
    b = np.array([[0.0], [gain * wn * wn]])
    c = np.array([[1.0, 0.0]])
    return a, b, c


def servo(ts: float = 0.005) -> PlantSpec:
    """The servo benchmark of docs/method.md: ``ωn = 2π·8 rad/s``, ``ζ = 0.3``, ZOH at 5 ms, PI 0.8 / 0.05."""
    a, b, c = _second_order(2 * np.pi * 8, 0.3)
    truth = from_continuous(a, b, c, np.zeros((1, 1)), ts, method="truth")
    return PlantSpec("servo", "2nd-order servo, wn = 8 Hz, zeta = 0.3 (docs/method.md benchmark)", truth,
                     Controller.pi(0.8, 0.05))


def servo_resonant(ts: float = 0.005) -> PlantSpec:
    """4th-order servo: 6 Hz / ζ 0.6 actuator in series with a 30 Hz / ζ 0.05 structural resonance.

    At ``ts = 2 ms`` with the default horizon ``f = 10`` (20 ms of lags) this plant is *not*
    identified well (error 0.2–0.8 at N = 8e4): the horizon must span the slow mode; see docs/notes.md.
    """
    a1, b1, c1 = _second_order(2 * np.pi * 6, 0.6)
    a2, b2, c2 = _second_order(2 * np.pi * 30, 0.05)
    # Series connection: actuator position drives the structural mode.
    a = np.block([[a1, np.zeros((2, 2))], [b2 @ c1, a2]])
    b = np.vstack([b1, np.zeros((2, 1))])
    c = np.hstack([np.zeros((1, 2)), c2])
    truth = from_continuous(a, b, c, np.zeros((1, 1)), ts, method="truth")
    return PlantSpec("servo-resonant", "4th-order servo with a 30 Hz structural resonance", truth,
                     Controller.pi(0.8, 0.05), output_noise_std=0.2)


def mimo2x2(ts: float = 0.005) -> PlantSpec:
    """Two coupled servo channels (4 states): 8 Hz / ζ 0.3 and 12 Hz / ζ 0.4, 30 % / 20 % cross-coupling."""
    a1, b1, c1 = _second_order(2 * np.pi * 8, 0.3)
    a2, b2, c2 = _second_order(2 * np.pi * 12, 0.4)
    a = np.block([[a1, np.zeros((2, 2))], [np.zeros((2, 2)), a2]])
    b = np.block([[b1, 0.3 * b1], [0.2 * b2, b2]])
    c = np.block([[c1, np.zeros((1, 2))], [np.zeros((1, 2)), c2]])
    truth = from_continuous(a, b, c, np.zeros((2, 2)), ts, method="truth")
    return PlantSpec("mimo2x2", "2x2 coupled servo pair (4 states)", truth, Controller.pi(0.6, 0.04, channels=2))


def feedthrough(ts: float = 0.005) -> PlantSpec:
    """First-order lag (τ = 50 ms) in parallel with a direct feedthrough 0.5: ``D ≠ 0``."""
    a, b, c = np.array([[-20.0]]), np.array([[20.0]]), np.array([[1.0]])
    truth = from_continuous(a, b, c, np.array([[0.5]]), ts, method="truth")
    return PlantSpec("feedthrough", "first-order lag plus feedthrough D = 0.5", truth, Controller.pi(0.4, 0.05),
                     output_noise_std=0.2)


#: The benchmark plants (the flight-stack ones are in :mod:`servoid.sim.plants.flight`; both together:
#: :data:`servoid.sim.plants.registry.PLANTS`).
BENCHMARK_PLANTS = {"servo": servo, "servo-resonant": servo_resonant, "mimo2x2": mimo2x2, "feedthrough": feedthrough}
