"""Seeded closed-loop simulation of a :class:`~servoid.sim.plants.specs.PlantSpec`.

Loop (docs/method.md, paper Fig. 1): ``y = P u + v``, ``u = r2 + C(r1 − y) + η_u`` with coloured output
noise ``v`` and white input noise ``η_u``. Algebraic loops (plant and controller both with
feedthrough) are solved exactly. The closed loop is one LTI system from ``(r1, r2, v, η_u)`` to
``(u, y)``, simulated mode by mode with ``scipy.signal.lfilter``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.signal

from servoid.core.signals import Signals

from servoid.sim.plants.excitation import filtered_white_noise
from servoid.sim.plants.specs import PlantSpec


@dataclass(frozen=True, slots=True, eq=False)
class ClosedLoopData:
    """Simulated data: ``signals`` (r, u, y as the identifier sees them) plus the parts behind them."""

    signals: Signals
    r1: np.ndarray
    r2: np.ndarray
    output_noise: np.ndarray
    input_noise: np.ndarray


def closed_loop_matrices(spec: PlantSpec):
    """``(A, B, C, D)`` of the loop: inputs ``[r1, r2, v, η_u]``, outputs ``[u, y]``, states ``[x_p, x_k]``."""
    p, k = spec.truth, spec.controller
    n_u, n_y = p.n_u, p.n_y
    m = np.linalg.inv(np.eye(n_u) + k.d @ p.d)
    # u = M(−Dk Cp xp + Ck xk + Dk r1 + r2 − Dk v + η_u)
    u_x = m @ np.hstack([-k.d @ p.c, k.c])
    u_w = m @ np.hstack([k.d, np.eye(n_u), -k.d, np.eye(n_u)])
    # y = Cp xp + Dp u + v
    y_x = np.hstack([p.c, np.zeros((n_y, k.a.shape[0]))]) + p.d @ u_x
    y_w = p.d @ u_w + np.hstack([np.zeros((n_y, n_y + n_u)), np.eye(n_y), np.zeros((n_y, n_u))])
    # e = r1 − y
    e_x = -y_x
    e_w = np.hstack([np.eye(n_y), np.zeros((n_y, n_u + n_y + n_u))]) - y_w
    a = np.block([[p.a, np.zeros((p.order, k.a.shape[0]))], [np.zeros((k.a.shape[0], p.order)), k.a]])
    a = a + np.vstack([p.b @ u_x, k.b @ e_x])
    b = np.vstack([p.b @ u_w, k.b @ e_w])
    return a, b, np.vstack([u_x, y_x]), np.vstack([u_w, y_w])


def _lti_response(a, b, c, d, w: np.ndarray) -> np.ndarray:
    """Output of ``x+ = A x + B w``, ``y = C x + D w`` from ``x(0) = 0``, in modal coordinates.

    Each mode ``z_i+ = λ_i z_i + g_i`` is one first-order ``lfilter`` (C speed, no precision loss —
    a transfer-function route loses ~5 digits on stiff loops such as the induction motor's).
    """
    lam, v = np.linalg.eig(a)
    if np.linalg.cond(v) > 1e10:
        raise ValueError("closed-loop matrix is not diagonalisable enough for modal simulation")
    g = np.linalg.solve(v, b) @ w.T  # (n, N) modal inputs
    z = np.empty_like(g)
    for i, li in enumerate(lam):
        z[i] = scipy.signal.lfilter([0.0, 1.0], [1.0, -li], g[i])
    return (c @ v @ z).real.T + w @ d.T


def simulate_closed_loop(spec: PlantSpec, n_samples: int, rng: np.random.Generator, *,
                         excitation: np.ndarray | None = None, excite: str | None = None) -> ClosedLoopData:
    """Simulate ``n_samples`` of the loop with seeded noises.

    ``excitation (n, n_r)`` defaults to the paper's filtered white noise; ``excite`` overrides
    ``spec.excite`` (``"r1"``, ``"r2"`` or ``"both"``).
    """
    p = spec.truth
    n_u, n_y = p.n_u, p.n_y
    where = excite or spec.excite
    a, b, c, d = closed_loop_matrices(spec)
    if np.max(np.abs(np.linalg.eigvals(a))) >= 1:
        raise ValueError(f"the loop of plant {spec.name!r} is unstable")
    r1, r2 = np.zeros((n_samples, n_y)), np.zeros((n_samples, n_u))
    if where in ("r1", "both"):
        r1 = (filtered_white_noise(rng, n_samples, channels=n_y, std=spec.excitation_std)
              if excitation is None else np.asarray(excitation, float)[:, :n_y])
    if where in ("r2", "both"):
        r2 = (filtered_white_noise(rng, n_samples, channels=n_u, std=spec.excitation_std)
              if excitation is None or where == "both" else np.asarray(excitation, float)[:, :n_u])
    white = rng.standard_normal((n_samples, n_y))
    v = spec.output_noise_std * scipy.signal.lfilter([1.0], [1.0, -spec.output_noise_pole], white, axis=0)
    eta = spec.input_noise_std * rng.standard_normal((n_samples, n_u))
    out = _lti_response(a, b, c, d, np.hstack([r1, r2, v, eta]))
    u, y = out[:, :n_u], out[:, n_u:]
    r = {"r1": r1, "r2": r2, "both": np.hstack([r1, r2])}[where]
    return ClosedLoopData(Signals(r=r, u=u, y=y, ts=p.ts), r1, r2, v, eta)
