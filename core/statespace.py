"""Matrix-level state-space arithmetic shared by :class:`~servoid.core.model.Model` and its views."""

from __future__ import annotations

import numpy as np


def frequency_response(a, b, c, d, ts: float, freqs_hz) -> np.ndarray:
    """``C (zI − A)⁻¹ B + D`` at ``z = exp(j 2π f ts)``; returns ``(n_freq, n_y, n_u)`` complex."""
    a, b, c, d = (np.asarray(m, dtype=float) for m in (a, b, c, d))
    z = np.exp(1j * 2 * np.pi * np.asarray(freqs_hz, dtype=float).reshape(-1) * ts)
    n = a.shape[0]
    if n == 0:
        return np.broadcast_to(d, (len(z),) + d.shape).astype(complex)
    # Diagonalise when well conditioned (fast for many frequencies), else solve per frequency.
    lam, v = np.linalg.eig(a)
    if np.linalg.cond(v) < 1e8:
        cv = c @ v
        vib = np.linalg.solve(v, b)
        return np.einsum("yk,fk,ku->fyu", cv, 1.0 / (z[:, None] - lam[None, :]), vib) + d
    resolvent = z[:, None, None] * np.eye(n) - a
    return c @ np.linalg.solve(resolvent, np.broadcast_to(b, (len(z),) + b.shape)) + d
