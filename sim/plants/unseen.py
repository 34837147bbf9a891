"""Random actuator loops that nothing was tuned on: the trust study's unseen cases (docs/trust.md §9).

:func:`random_loop` draws, from a seed alone, one closed loop of the kinds an actuator flies — an ESC or a
motor (first-order lag), a servo (second order), a body-rate axis (integrator and lag) — with a transport
delay of 0–4.5 samples, a PI loop, output noise of any colour, input noise, and one of the excitations users
bring: the paper's filtered noise, a square wave (a step test, PX4 autotune) or a log chirp (ArduPilot
SystemID). Loops whose closed loop is unstable are not drawn (``None``). ``benchmarks/unseen_loops.py``
identifies them with the defaults and counts the ``ok`` models that are wrong.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from servoid.core.physical import template_model
from servoid.sim.plants.closed_loop import ClosedLoopData
from servoid.sim.plants.specs import Controller, PlantSpec
from servoid.sim.plants.validation import case_data

KINDS = ("first-order", "second-order", "integrator-lag")
EXCITATIONS = ("noise", "square", "chirp")
SAMPLE_PERIODS = (0.001, 0.002, 0.004)

#: A closed loop whose largest pole is nearer the unit circle than this is not drawn (it barely settles).
MAX_CLOSED_LOOP_RADIUS = 0.9995


@dataclass(frozen=True, slots=True)
class UnseenLoop:
    """One drawn loop: its seed, its template and parameters, its excitation and the loop to simulate."""

    seed: int
    kind: str
    params: dict
    excitation: Literal["noise", "square", "chirp"]
    spec: PlantSpec

    @property
    def name(self) -> str:
        return f"{self.kind}-{self.seed}"

    def data(self, samples: int) -> ClosedLoopData:
        """``samples`` samples of the loop (the same for the same seed)."""
        return case_data(self.spec, samples, self.seed, excitation=self.excitation)


def closed_loop_radius(truth, controller: Controller) -> float:
    """Largest pole magnitude of the plant in its PI loop (``u = C(r − y)``)."""
    a, b, c = truth.a, truth.b, truth.c
    a_cl = np.block([[a - b @ controller.d @ c, b @ controller.c], [-controller.b @ c, controller.a]])
    return float(np.abs(np.linalg.eigvals(a_cl)).max())


def random_loop(seed: int) -> UnseenLoop | None:
    """The loop of ``seed``, or ``None`` when its closed loop is not stable."""
    rng = np.random.default_rng(seed)
    kind = str(rng.choice(KINDS))
    ts = float(rng.choice(SAMPLE_PERIODS))
    delay = float(rng.choice([0, 1, 2, 3])) * ts * float(rng.choice([1.0, 1.5]))
    if kind == "first-order":
        params = {"gain": rng.uniform(0.5, 3.0), "tau": rng.uniform(0.005, 0.08), "delay": delay}
        kp = rng.uniform(0.2, 1.0) / params["gain"]
        ki = kp * ts / params["tau"] * rng.uniform(0.3, 1.0)
    elif kind == "second-order":
        params = {"gain": rng.uniform(0.5, 2.0), "wn_hz": rng.uniform(3.0, 30.0), "zeta": rng.uniform(0.15, 0.9),
                  "delay": delay}
        kp = rng.uniform(0.1, 0.6) / params["gain"]
        ki = kp * ts * rng.uniform(5.0, 40.0)
    else:
        params = {"gain": rng.uniform(20.0, 200.0), "tau": rng.uniform(0.01, 0.05), "delay": delay}
        kp = rng.uniform(0.1, 0.35) / (params["gain"] * params["tau"])
        ki = kp * ts * rng.uniform(1.0, 8.0)
    params = {k: float(v) for k, v in params.items()}
    truth = template_model(kind, params, ts)
    controller = Controller.pi(float(kp), float(ki))
    if closed_loop_radius(truth, controller) > MAX_CLOSED_LOOP_RADIUS:
        return None
    spec = PlantSpec(f"{kind}-{seed}", f"{kind} {params}", truth, controller,
                     output_noise_std=float(rng.uniform(0.005, 0.1)), output_noise_pole=float(rng.uniform(0.0, 0.95)),
                     input_noise_std=float(rng.uniform(0.0, 0.05)), excitation_std=float(rng.uniform(0.3, 2.0)))
    return UnseenLoop(seed, kind, params, str(rng.choice(EXCITATIONS)), spec)
