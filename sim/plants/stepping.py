"""Sample-by-sample closed-loop simulation: for nonlinear plants and for real-time streaming.

:mod:`.closed_loop` simulates a linear loop in one batch; here the same loop (docs/method.md, paper
Fig. 1: ``y = P u + v``, ``u = r2 + C(r1 − y) + η_u``) advances one sample at a time, so the plant can
be anything with a state (:class:`PlantStepper`) and the emulators can produce data as they send it.
On a linear plant both give the same samples (``tests/sim/test_stepping.py``).

Within a sample the plant output is known before the command except for its feedthrough ``D``; the
algebraic loop ``u = M (… − Dk D u …)`` is solved exactly as in the batch simulator, so a nonlinear
plant must be strictly proper (``D = 0``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from servoid.core.model import Model

from servoid.sim.plants.excitation import FilteredNoiseExcitation
from servoid.sim.plants.specs import PlantSpec


class PlantStepper(Protocol):
    """A plant advanced one sample at a time.

    ``feedthrough (n_y, n_u)`` is the part of ``y(k)`` that depends on ``u(k)``; ``output()`` is the
    rest, known before ``u(k)`` is chosen.
    """

    feedthrough: np.ndarray

    def output(self) -> np.ndarray:
        """``y(k) − D u(k)``, ``(n_y,)``."""

    def advance(self, u: np.ndarray) -> None:
        """Apply ``u(k)`` ``(n_u,)`` and move to sample ``k + 1``."""


class LinearPlant:
    """``x(k+1) = A x + B u``, ``y = C x + D u`` of a :class:`~servoid.core.model.Model`."""

    def __init__(self, model: Model, x0=None) -> None:
        self.model = model
        self.feedthrough = model.d
        self.x = np.zeros(model.order) if x0 is None else np.array(x0, dtype=float).reshape(model.order)

    def output(self) -> np.ndarray:
        return self.model.c @ self.x

    def advance(self, u: np.ndarray) -> None:
        self.x = self.model.a @ self.x + self.model.b @ u


class RateLimitedPlant:
    """Travel saturation and slew-rate limit on the command, then a strictly proper linear plant.

    ``u_sat = clip(u, ±travel)``; the applied command moves towards ``u_sat`` by at most
    ``slew_rate · ts`` per sample; the linear plant sees the applied command. While neither limit is
    reached the applied command *is* ``u`` and the plant is exactly ``linear``: that is its
    small-signal (linearised) model.

    Parameters
    ----------
    linear : strictly proper model from applied command to output (``D = 0``)
    travel : float — command saturation, same unit as ``u`` (e.g. rad)
    slew_rate : float — largest command change per second (e.g. rad/s)
    """

    def __init__(self, linear: Model, *, travel: float, slew_rate: float) -> None:
        if np.any(linear.d):
            raise ValueError("a rate-limited plant must be strictly proper (D = 0)")
        if not (travel > 0 and slew_rate > 0):
            raise ValueError(f"travel and slew_rate must be positive, got {travel}, {slew_rate}")
        self._linear = LinearPlant(linear)
        self.feedthrough = linear.d
        self.travel, self.max_step = float(travel), float(slew_rate) * linear.ts
        self.applied = np.zeros(linear.n_u)

    def output(self) -> np.ndarray:
        return self._linear.output()

    def advance(self, u: np.ndarray) -> None:
        target = np.clip(u, -self.travel, self.travel)
        step = target - self.applied
        # Exactly the target when within reach (not applied + step): the small-signal plant is exact.
        self.applied = np.where(np.abs(step) <= self.max_step, target, self.applied + np.sign(step) * self.max_step)
        self._linear.advance(self.applied)


class ClosedLoopStepper:
    """The loop of a :class:`~servoid.sim.plants.specs.PlantSpec` advanced one sample per :meth:`step`.

    ``plant`` replaces the spec's linear ``truth`` (e.g. by a :class:`RateLimitedPlant`); the
    controller is always the spec's.
    """

    def __init__(self, spec: PlantSpec, plant: PlantStepper | None = None) -> None:
        self.spec = spec
        self.plant = LinearPlant(spec.truth) if plant is None else plant
        k = spec.controller
        self._k = k
        self._xk = np.zeros(k.a.shape[0])
        n_u = spec.truth.n_u
        # Exact solution of the algebraic loop u(k) ↔ y(k) through both feedthroughs.
        self._m = np.linalg.inv(np.eye(n_u) + k.d @ self.plant.feedthrough)

    def step(self, r1: np.ndarray, r2: np.ndarray, v: np.ndarray, eta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One sample: references ``r1 (n_y,)``, ``r2 (n_u,)``, output noise ``v (n_y,)``, input
        noise ``eta (n_u,)`` in; ``(u (n_u,), y (n_y,))`` out."""
        k = self._k
        y_free = self.plant.output() + v
        u = self._m @ (k.c @ self._xk + k.d @ (r1 - y_free) + r2 + eta)
        y = y_free + self.plant.feedthrough @ u
        self._xk = k.a @ self._xk + k.b @ (r1 - y)
        self.plant.advance(u)
        return u, y

    def run(self, r1: np.ndarray, r2: np.ndarray, v: np.ndarray, eta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`step` over whole arrays ``(n, channels)``; returns ``(u (n, n_u), y (n, n_y))``."""
        n = len(r1)
        u = np.empty((n, self.spec.truth.n_u))
        y = np.empty((n, self.spec.truth.n_y))
        for i in range(n):
            u[i], y[i] = self.step(r1[i], r2[i], v[i], eta[i])
        return u, y


@dataclass(frozen=True, slots=True, eq=False)
class LoopBlock:
    """Consecutive samples of a streaming loop, all ``(n, channels)``; ``r`` is what the identifier
    is given (``r1``, ``r2`` or both, as ``spec.excite`` says)."""

    r: np.ndarray
    u: np.ndarray
    y: np.ndarray
    r1: np.ndarray
    r2: np.ndarray


class ExcitationSource(Protocol):
    channels: int

    def take(self, n: int) -> np.ndarray: ...


class StreamingLoop:
    """A loop with its excitation and seeded noises, producing :class:`LoopBlock` s on demand.

    Noises follow the spec: output noise = white through ``1/(1 − p z⁻¹)`` scaled by
    ``output_noise_std``, input noise white ``input_noise_std``. The excitation source yields the
    channels of ``spec.excite`` (``n_y`` for ``r1``, ``n_u`` for ``r2``, ``n_y + n_u`` for both);
    ``None`` means the paper's filtered white noise of ``spec.excitation_std``.
    """

    def __init__(self, spec: PlantSpec, rng: np.random.Generator, *, excitation: ExcitationSource | None = None,
                 plant: PlantStepper | None = None) -> None:
        n_u, n_y = spec.truth.n_u, spec.truth.n_y
        self.spec = spec
        self._n_r1 = n_y if spec.excite in ("r1", "both") else 0
        self._n_r2 = n_u if spec.excite in ("r2", "both") else 0
        if excitation is None:
            excitation = FilteredNoiseExcitation(rng, std=spec.excitation_std, channels=self._n_r1 + self._n_r2)
        if excitation.channels != self._n_r1 + self._n_r2:
            raise ValueError(f"excitation has {excitation.channels} channel(s); excite={spec.excite!r} "
                             f"needs {self._n_r1 + self._n_r2}")
        self._excitation = excitation
        self._rng = rng
        self._loop = ClosedLoopStepper(spec, plant)
        self._v_state = np.zeros(n_y)

    def take(self, n: int) -> LoopBlock:
        """The next ``n`` samples of the loop."""
        spec = self.spec
        n_u, n_y = spec.truth.n_u, spec.truth.n_y
        r = self._excitation.take(n)
        r1 = r[:, :self._n_r1] if self._n_r1 else np.zeros((n, n_y))
        r2 = r[:, self._n_r1:] if self._n_r2 else np.zeros((n, n_u))
        white = self._rng.standard_normal((n, n_y))
        v = np.empty((n, n_y))
        for i in range(n):
            self._v_state = spec.output_noise_pole * self._v_state + white[i]
            v[i] = self._v_state
        v *= spec.output_noise_std
        eta = spec.input_noise_std * self._rng.standard_normal((n, n_u))
        u, y = self._loop.run(r1, r2, v, eta)
        return LoopBlock(r=r, u=u, y=y, r1=r1, r2=r2)
