"""Flight-stack plants: the loops the MAVLink and CAN emulators run, with their true linear models.

Each factory returns a :class:`FlightPlant`: a :class:`~servoid.sim.plants.specs.PlantSpec` (true linear
model, discrete controller, noises, where the excitation enters) plus what an emulator needs to run
and publish it — the excitation a flight stack would use, operating-point offsets, the actuator name,
the MAVLink profile and, for a nonlinear plant, its stepping dynamics. ``spec.truth`` is always the
model an identifier should find: for the rate-limited servo that is the small-signal (linearised)
model, exact while neither limit is reached.

========================  ======  =====  =========================================================
name                      ts [s]  I/O    loop
========================  ======  =====  =========================================================
``quad-roll-rate``        0.004   1×1    PX4-style roll-rate PI (P 0.14, I 0.1 /s) on motor lag +
                                         inertia (integrating); excitation: PX4-autotune-style
                                         square wave on the rate setpoint
``esc-rpm``               0.0025  1×1    rpm governor PI on a first-order motor/ESC; ArduPilot
                                         SystemID-style log chirp on the rpm setpoint
``servo-ratelimited``     0.005   1×1    position loop on a servo with travel saturation and slew
                                         limit (**nonlinear**); truth = small-signal model;
                                         filtered white noise
``induction-motor``       1e-4    2×2    the paper's induction motor (§4.1, eq. 35–36), stator
                                         current loop PI; filtered white noise (the paper's)
========================  ======  =====  =========================================================

The earlier benchmark plants of :data:`~servoid.sim.plants.specs.BENCHMARK_PLANTS` are wrapped by
:func:`flight_plant` too (linear, filtered white noise).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np

from servoid.core.lti import from_continuous

from servoid.sim.plants.excitation import (FilteredNoiseExcitation, PeriodicExcitation, log_chirp, prbs, square_wave,
                         stagger)
from servoid.sim.plants.specs import BENCHMARK_PLANTS, Controller, PlantSpec
from servoid.sim.plants.stepping import ExcitationSource, PlantStepper, RateLimitedPlant, StreamingLoop

#: How a flight stack publishes the loop signals over MAVLink (see :mod:`.mavlink_emulator`).
Profile = Literal["rate", "named", "array"]
ExcitationKind = Literal["chirp", "square", "noise", "prbs"]
EXCITATION_KINDS: tuple[str, ...] = ("chirp", "square", "noise", "prbs")


@dataclass(frozen=True, slots=True)
class ExcitationSpec:
    """The exogenous signal, described as the flight stacks describe theirs.

    kind : ``"chirp"`` (ArduPilot SystemID log sweep ``f_start_hz → f_stop_hz`` over ``period_s``,
        faded in and out over ``fade_s``, then repeated), ``"square"`` (PX4 autotune, period
        ``period_s``), ``"noise"`` (the paper's white noise through a 4th-order Butterworth at
        0.8·Nyquist) or ``"prbs"`` (random ±amplitude, periodic over ``period_s``).
    amplitude : peak value (chirp, square, prbs) or standard deviation (noise), in the unit of the
        reference (rad/s, rpm, rad, A).
    """

    kind: ExcitationKind = "noise"
    amplitude: float = 1.0
    period_s: float = 20.0
    f_start_hz: float = 0.5
    f_stop_hz: float = 40.0
    fade_s: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in EXCITATION_KINDS:
            raise ValueError(f"excitation must be one of {', '.join(EXCITATION_KINDS)}, got {self.kind!r}")
        if not self.amplitude > 0 or not self.period_s > 0:
            raise ValueError(f"excitation amplitude and period must be positive, got {self.amplitude}, "
                             f"{self.period_s}")
        if not 0 < self.f_start_hz < self.f_stop_hz:
            raise ValueError(f"chirp needs 0 < f_start_hz < f_stop_hz, got {self.f_start_hz}, {self.f_stop_hz}")

    def source(self, rng: np.random.Generator, ts: float, channels: int) -> ExcitationSource:
        """An endless stream of this excitation at sample period ``ts``."""
        if self.kind == "noise":
            return FilteredNoiseExcitation(rng, std=self.amplitude, channels=channels)
        n = max(2, int(round(self.period_s / ts)))
        if self.kind == "chirp":
            f_stop = min(self.f_stop_hz, 0.4 / ts)
            period = log_chirp(n, ts, f_start_hz=min(self.f_start_hz, f_stop / 2), f_stop_hz=f_stop,
                               amplitude=self.amplitude, fade_s=min(self.fade_s, self.period_s / 4))
        elif self.kind == "square":
            period = square_wave(n, ts, period_s=self.period_s, amplitude=self.amplitude)
        else:
            return PeriodicExcitation(prbs(rng, n, amplitude=self.amplitude, channels=channels))
        return PeriodicExcitation(stagger(period, channels))


@dataclass(frozen=True, slots=True, eq=False)
class FlightPlant:
    """A plant as an emulator runs and publishes it.

    Attributes
    ----------
    name : registry name (``--plant NAME``)
    spec : loop, noises and the true linear (or linearised) model ``spec.truth``
    actuator : actuator name for mapping files and truth JSON (``roll``, ``esc1``, …)
    profile : default MAVLink profile (``rate``: attitude/actuator messages; ``named``:
        NAMED_VALUE_FLOAT ``SID_R/SID_U/SID_Y``; ``array``: DEBUG_FLOAT_ARRAY ``SID``)
    excitation : default excitation
    u_offset, y_offset : (n_u,), (n_y,) operating point added to published commands and outputs
        (the reference shares the output's offset); the models work on deviations
    stepper : builds the plant's stepping dynamics when they are not ``spec.truth`` (nonlinear)
    """

    name: str
    spec: PlantSpec
    actuator: str
    profile: Profile
    excitation: ExcitationSpec
    u_offset: np.ndarray = field(default_factory=lambda: np.zeros(1))
    y_offset: np.ndarray = field(default_factory=lambda: np.zeros(1))
    stepper: Callable[[], PlantStepper] | None = None

    def __post_init__(self) -> None:
        for attr, n in (("u_offset", self.spec.truth.n_u), ("y_offset", self.spec.truth.n_y)):
            value = np.broadcast_to(np.asarray(getattr(self, attr), dtype=float).reshape(-1), (n,)).copy()
            value.setflags(write=False)
            object.__setattr__(self, attr, value)

    @property
    def ts(self) -> float:
        return self.spec.ts

    @property
    def nonlinear(self) -> bool:
        return self.stepper is not None

    def loop(self, rng: np.random.Generator, excitation: ExcitationSpec | None = None) -> StreamingLoop:
        """A seeded streaming loop of this plant (its own dynamics, nonlinear ones included)."""
        exc = excitation or self.excitation
        n_r = {"r1": self.spec.truth.n_y, "r2": self.spec.truth.n_u}.get(
            self.spec.excite, self.spec.truth.n_y + self.spec.truth.n_u)
        return StreamingLoop(self.spec, rng, excitation=exc.source(rng, self.ts, n_r),
                             plant=None if self.stepper is None else self.stepper())


# --- the plants ---------------------------------------------------------------------------------


def quad_roll_rate(ts: float = 0.004, *, motor_lag_s: float = 0.025, roll_authority: float = 150.0,
                   p_gain: float = 0.14, i_gain: float = 0.1) -> FlightPlant:
    """Quadrotor roll-rate axis: normalised roll torque command → body roll rate [rad/s].

    Continuous plant ``p(s)/u(s) = K / (s (τ s + 1))``: the motors follow the torque command with a
    first-order lag ``τ = motor_lag_s``; inertia integrates torque to rate, ``K = roll_authority``
    [rad/s² per unit command] (full differential thrust over roll inertia). The rate controller is
    PX4's PI (``MC_ROLLRATE_P``, ``MC_ROLLRATE_I``; the D term is left out), discretised at ``ts``
    with the integral ``i_gain · ts · Σ e``. With the defaults the crossover is ≈ 21 rad/s with
    ≈ 60° phase margin. Excitation: PX4-autotune-style square wave of 0.7 rad/s (``MC_AT_SYSID_AMP``),
    period 1 s, on the rate setpoint (``r1``); gyro noise (coloured 0.05 rad/s) and a torque
    disturbance (0.01).

    Median frequency-response error of ``identify(order=2)`` over 8 seeds, 60 s (15 000 samples),
    0.7 rad/s of each excitation: square wave 0.018 (``horizon=10``) / 0.019 (20); log chirp
    0.5 → 40 Hz over 20 s 0.81 / 0.16 / 0.10 (``horizon=10/20/40``; the short lag window sees the slow
    part of the sweep as a constant); filtered white noise 0.21 / 0.05 (10 / 20).
    """
    a = np.array([[0.0, roll_authority], [0.0, -1.0 / motor_lag_s]])  # x = [rate, motor torque]
    b = np.array([[0.0], [1.0 / motor_lag_s]])
    c = np.array([[1.0, 0.0]])
    truth = from_continuous(a, b, c, np.zeros((1, 1)), ts, method="truth")
    spec = PlantSpec("quad-roll-rate", f"quadrotor roll rate: motor lag {motor_lag_s * 1e3:g} ms + inertia "
                     f"(integrating), PX4 rate PI P {p_gain:g} I {i_gain:g}", truth,
                     Controller.pi(p_gain, i_gain * ts), excite="r1", excitation_std=1.0,
                     output_noise_std=0.05, output_noise_pole=0.9, input_noise_std=0.01)
    return FlightPlant("quad-roll-rate", spec, "roll", "rate", ExcitationSpec("square", amplitude=0.7, period_s=1.0))


def esc_motor(ts: float = 0.0025, *, time_constant_s: float = 0.05, rpm_per_unit: float = 20000.0,
              rpm0: float = 10000.0) -> FlightPlant:
    """ESC + motor speed: throttle deviation → rpm deviation, first order ``K/(τ s + 1)``.

    ``τ = time_constant_s`` (rotor + propeller inertia against drag), ``K = rpm_per_unit``. An rpm
    governor PI with the integral zero on the motor pole and 40 rad/s crossover closes the loop.
    Published around ``rpm0`` at throttle ``rpm0 / K``. Excitation: ArduPilot-SystemID-style log
    chirp 0.5 → 40 Hz of 500 rpm over 20 s on the rpm setpoint; 30 rpm coloured measurement noise.
    """
    a, b, c = np.array([[-1.0 / time_constant_s]]), np.array([[rpm_per_unit / time_constant_s]]), np.eye(1)
    truth = from_continuous(a, b, c, np.zeros((1, 1)), ts, method="truth")
    kp = 40.0 * time_constant_s / rpm_per_unit
    spec = PlantSpec("esc-rpm", f"ESC/motor rpm, first order tau {time_constant_s * 1e3:g} ms, rpm governor PI",
                     truth, Controller.pi(kp, kp * ts / time_constant_s), excite="r1", excitation_std=500.0,
                     output_noise_std=30.0, output_noise_pole=0.8, input_noise_std=0.002)
    return FlightPlant("esc-rpm", spec, "esc1", "named", ExcitationSpec("chirp", amplitude=500.0, period_s=20.0),
                       u_offset=rpm0 / rpm_per_unit, y_offset=rpm0)


def position_servo(ts: float = 0.005, *, wn_hz: float = 10.0, zeta: float = 0.6, travel: float = 0.6,
                   slew_rate: float = 6.0) -> FlightPlant:
    """Position servo with travel saturation and slew-rate limit — a **nonlinear** plant.

    Command → surface angle [rad]: ``clip(u, ±travel)``, slew-limited to ``slew_rate`` [rad/s]
    (≈ 0.17 s/60°, a typical digital servo), then a second-order actuator ``wn_hz``, ``zeta``. The
    flight controller closes a position loop with the PI of docs/method.md §9 (0.8 / 0.05). ``spec.truth`` is the
    small-signal model (the second-order actuator alone), which the stepping dynamics follow exactly
    while the command stays within both limits.

    Default excitation: filtered white noise of 0.02 rad on the position reference; the slew limit
    then acts on ≈ 12 % of the samples and models identified from 80 s are within ≈ 0.06 of the
    truth (linear plant: ≈ 0.05). At 0.05 rad it acts on half the samples and the error grows to
    ≈ 0.23 while the linear plant's shrinks to ≈ 0.02: the nonlinearity, not the noise, dominates.
    """
    wn = 2 * np.pi * wn_hz
    a = np.array([[0.0, 1.0], [-wn * wn, -2 * zeta * wn]])
    b = np.array([[0.0], [wn * wn]])
    c = np.array([[1.0, 0.0]])
    truth = from_continuous(a, b, c, np.zeros((1, 1)), ts, method="truth")
    spec = PlantSpec("servo-ratelimited", f"position servo {wn_hz:g} Hz / zeta {zeta:g} with travel ±{travel:g} "
                     f"and slew {slew_rate:g}/s (nonlinear; truth and batch simulation are linearised)",
                     truth, Controller.pi(0.8, 0.05), excite="r1", excitation_std=0.1,
                     output_noise_std=0.005, output_noise_pole=0.9, input_noise_std=0.002)
    return FlightPlant("servo-ratelimited", spec, "servo1", "named",
                       ExcitationSpec("noise", amplitude=0.02),
                       stepper=lambda: RateLimitedPlant(truth, travel=travel, slew_rate=slew_rate))


def induction_motor_matrices(*, rs: float = 10.0, rr: float = 6.58, ls: float = 0.31, lr: float = 0.31,
                             lm: float = 0.27, pole_pairs: int = 2, omega_r: float = 157.08):
    """Continuous ``(A, B, C)`` of the paper's induction motor in real form (She & Zhao 2018, eq. 34–36).

    States ``[i_sα, i_sβ, ψ_rα, ψ_rβ]`` (stationary frame), inputs the stator voltages, outputs the
    stator currents. Complex model (σ = 1 − Lm²/(Ls Lr), τs = Ls/Rs, τr = Lr/Rr, ω = p ωr)::

        A = [[−(1/(σ τs) + (1−σ)/(σ τr)),  Lm/(σ Ls Lr τr) − j Lm ω/(σ Ls Lr)],
             [Lm/τr,                        −1/τr + j ω                     ]]

    B = [1/(σ Ls); 0], C = [1, 0]; each complex entry ``a + jb`` becomes ``[[a, −b], [b, a]]``.
    Eq. 35 prints ``+j`` in ``A12`` and ``1/(σ τs)`` in ``B``; the physical signs above give
    eq. 36's magnitudes (−200.32, 247.02, 3656.16, 5.73, −21.23, 314.16) *and* eq. 37's
    cond(A) = 322.47, whereas the printed ``+j`` gives an unstable motor with cond 161.6. ``B`` follows
    docs/method.md §9 (``1/(σ Ls)``, the voltage equation).
    """
    sigma = 1 - lm * lm / (ls * lr)
    tau_s, tau_r, omega = ls / rs, lr / rr, pole_pairs * omega_r
    a_complex = np.array([[-(1 / (sigma * tau_s) + (1 - sigma) / (sigma * tau_r)),
                           lm / (sigma * ls * lr * tau_r) - 1j * lm * omega / (sigma * ls * lr)],
                          [lm / tau_r, -1 / tau_r + 1j * omega]])
    a = np.block([[_real_form(a_complex[i, j]) for j in range(2)] for i in range(2)])
    b = np.vstack([np.eye(2) / (sigma * ls), np.zeros((2, 2))])
    c = np.hstack([np.eye(2), np.zeros((2, 2))])
    return a, b, c


def _real_form(z: complex) -> np.ndarray:
    return np.array([[z.real, -z.imag], [z.imag, z.real]])


def induction_motor(ts: float = 1e-4, *, kp: float = 50.0, ki: float = 1.0) -> FlightPlant:
    """The paper's induction motor (MIMO 2×2, 4 states, ``ts = 1e-4`` s) in a stator-current loop.

    Plant: :func:`induction_motor_matrices`, ZOH at ``ts``. Current controller: a decoupled PI per
    axis, ``u = kp e + ki Σ e`` with ``kp = 50 V/A`` (crossover ≈ kp/(σ Ls) ≈ 670 rad/s) and
    ``ki = 1.0 V/A`` per sample (integral zero ≈ 200 rad/s, the stator pole). Excitation: the paper's
    filtered white noise, 1 A on each current reference; 0.05 A coloured current-sensor noise and
    1 V white voltage noise. Ill-conditioned (cond(A) ≈ 322; slow flux mode ≈ 470 samples open loop):
    the correlation method needs a long lag window — relative frequency-response error ≈ 0.6 with
    ``horizon=10``, ≈ 0.4 with 20, ≈ 0.08 with 40 at N = 5e4 (≈ 0.35 / 0.2 / 0.06 at N = 2e5).
    """
    a, b, c = induction_motor_matrices()
    truth = from_continuous(a, b, c, np.zeros((2, 2)), ts, method="truth")
    spec = PlantSpec("induction-motor", "paper's induction motor (She & Zhao 2018 §4.1), 2x2 stator-current "
                     f"loop, PI kp {kp:g} ki {ki:g}/sample", truth, Controller.pi(kp, ki, channels=2),
                     excite="r1", excitation_std=1.0, output_noise_std=0.05, output_noise_pole=0.9,
                     input_noise_std=1.0)
    return FlightPlant("induction-motor", spec, "motor", "array", ExcitationSpec("noise", amplitude=1.0))


#: Emulator plants by name (each factory takes ``ts`` as an optional keyword).
FLIGHT_PLANTS: dict[str, Callable[..., FlightPlant]] = {
    "quad-roll-rate": quad_roll_rate,
    "esc-rpm": esc_motor,
    "servo-ratelimited": position_servo,
    "induction-motor": induction_motor,
}


def _spec_factory(factory: Callable[..., FlightPlant]) -> Callable[..., PlantSpec]:
    def make(**kwargs) -> PlantSpec:
        return factory(**kwargs).spec

    make.__doc__ = f"The :class:`PlantSpec` of :func:`{factory.__name__}` (linear; linearised if nonlinear)."
    return make


#: The same plants as :class:`PlantSpec` factories (:data:`servoid.sim.plants.registry.PLANTS` has them all).
PLANT_SPECS: dict[str, Callable[..., PlantSpec]] = {name: _spec_factory(f) for name, f in FLIGHT_PLANTS.items()}


def plant_names() -> list[str]:
    """Every name :func:`flight_plant` accepts."""
    return sorted(set(FLIGHT_PLANTS) | set(BENCHMARK_PLANTS))


def flight_plant(name: str, ts: float | None = None) -> FlightPlant:
    """The emulator plant ``name``, re-discretised at ``ts`` when given.

    Names of :data:`FLIGHT_PLANTS` come with their flight-stack excitation and profile; the other
    :data:`~servoid.sim.plants.specs.BENCHMARK_PLANTS` are wrapped as linear servos published as NAMED_VALUE_FLOAT
    (SISO) or DEBUG_FLOAT_ARRAY (MIMO) with the paper's filtered white noise.

    Raises
    ------
    KeyError — unknown name (the message lists the known ones).
    """
    kwargs = {} if ts is None else {"ts": ts}
    if name in FLIGHT_PLANTS:
        return FLIGHT_PLANTS[name](**kwargs)
    if name not in BENCHMARK_PLANTS:
        raise KeyError(f"unknown plant {name!r}; choose from {', '.join(plant_names())}")
    spec = BENCHMARK_PLANTS[name](**kwargs)
    siso = spec.truth.n_u == spec.truth.n_y == 1
    return FlightPlant(name, spec, "servo1" if siso else "servos", "named" if siso else "array",
                       ExcitationSpec("noise", amplitude=spec.excitation_std))
