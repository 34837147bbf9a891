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


def frequency_responses(a, b, c, d, ts: float, freqs_hz) -> np.ndarray:
    """:func:`frequency_response` of a stack ``a (S, n, n)``, ``b (S, n, n_u)``, …: ``(S, n_freq, n_y, n_u)``
    (one eigendecomposition call for the stack; a badly conditioned member is solved on its own)."""
    a, b, c, d = (np.asarray(m, dtype=float) for m in (a, b, c, d))
    z = np.exp(1j * 2 * np.pi * np.asarray(freqs_hz, dtype=float).reshape(-1) * ts)
    if a.shape[-1] == 0 or len(a) == 0:
        return np.broadcast_to(d[:, None], (len(d), len(z)) + d.shape[1:]).astype(complex)
    lam, v = np.linalg.eig(a)
    good = np.linalg.cond(v) < 1e8
    out = np.empty((len(a), len(z), c.shape[-2], b.shape[-1]), dtype=complex)
    if good.any():
        vg = v[good]
        cv, vib = c[good] @ vg, np.linalg.solve(vg, b[good].astype(complex))
        out[good] = np.einsum("syk,sfk,sku->sfyu", cv, 1.0 / (z[None, :, None] - lam[good][:, None, :]), vib) + d[good][
            :, None]
    for i in np.flatnonzero(~good):
        out[i] = frequency_response(a[i], b[i], c[i], d[i], ts, freqs_hz)
    return out
