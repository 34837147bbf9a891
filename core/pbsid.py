"""PBSID-opt — predictor-based subspace identification (Chiuso, *Automatica* 43(6), 2007;
van Wingerden & Verhaegen, *Automatica* 45(2), 2009): the modern closed-loop anchor.

The innovation model ``x⁺ = A x + B u + K e``, ``y = C x + D u + e`` has the predictor form
``x⁺ = Ã x + B̃ z``, ``z = [u; y]``, ``Ã = A − K C``, ``B̃ = [B − K D, K]``, whose Markov parameters
``C Ã^i B̃`` decay (``Ã`` is stable) and are estimated without bias by a VARX regression even in
closed loop — provided ``D = 0`` (no direct ``u(k) → y(k)``; with ``D`` estimated ``u(k)`` is a
regressor and, in a loop whose controller has feedthrough, correlated with ``e(k)``).

Implemented (``f`` = ``horizon``, ``p`` = ``past``, default ``4 f``), following the PBSID toolbox's
``dordvarx`` (weight 0) and ``dx2abck``:

1. VARX: ``y(k) = Σ_{i<p} Ξ_i z(k−p+i) [+ D u(k)] + e(k)`` by least squares,
   ``Ξ_i ≈ C Ã^{p−1−i} B̃``.
2. ``Γ K`` (the toolbox's ``LK``): block row ``i < f`` holds ``Ξ_0 … Ξ_{p−1−i}`` in block columns
   ``i … p−1``, so ``LK Z_p(k) ≈ Γ_f x(k)`` (``Z_p(k) = [z(k−p); …; z(k−1)]``; truncated where
   ``Ã^{p−i}`` is neglected).
3. SVD ``LK Z_p = U S Vᵀ``; state sequence ``X = S_n^½ V_nᵀ`` (``= S_n^{−½} U_nᵀ LK Z_p``).
4. ``C`` (and ``D``) by least squares of ``y(k)`` on ``x(k)`` [``u(k)``]; ``e = y − C x [− D u]``;
   ``[A, B, K]`` by least squares of ``x(k+1)`` on ``[x(k); u(k); e(k)]``.

Every product is evaluated through one blockwise LQ factor of the windows
``ψ(k) = [z(k−p); …; z(k)]`` (all regressions are linear maps of ``ψ``), so the Hankel matrices are
never formed whole. The exogenous ``r`` is not used: PBSID needs only ``u`` and ``y`` (``r`` and the
noise excite the loop through ``u``).

**Noise-model states.** ``x`` is the innovation model's state: plant plus noise model (3 on the
servo benchmark). With a fixed plant ``order``, ``state_order ≥ order`` states are kept (default:
largest log gap of ``S`` at or above ``order``) and ``(A, B, C)`` is reduced to ``order`` by balanced
truncation (:func:`servoid.core.sopim.balanced_reduction`) — an addition of ours, not of the
papers; ``order="auto"`` returns the innovation model's deterministic part unreduced.

**What could not be verified.** Steps 1–4 were checked against a public Python port of the PBSID
toolbox (``dordvarx.py``, ``dx2abck.py`` in github.com/akpamososuryo/Predictor-Based-Subspace-
IDentification-toolbox); the papers themselves were not available. Not implemented: the
toolbox's optional left weighting (``weight=1``, "behaves more like CVA"), regularised VARX
(Tikhonov / truncated SVD), and ``K`` from a Riccati equation (``K`` here is the least-squares one
and only reported through ``info["predictor_spectral_radius"]``).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from servoid.core.errors import DataShapeError
from servoid.core.model import Model
from servoid.core.signals import Signals
from servoid.core.sopim import (centred_segments, check_order, constant_channel, finish, select_state_order, window_index,
                    window_r_factor, windows_available)

#: Default past window ``p = PAST_PER_HORIZON · f``. On the servo benchmark (f = 10, 8 seeds)
#: p = 10 / 20 / 40 / 80 gave median FR error 0.51 / 0.14 / 0.041 / 0.036 at N = 8e4 and
#: 0.51 / 0.19 / 0.18 / 0.16 at N = 5e3: ``Ã^p`` must be negligible (slowest predictor pole
#: |z| = 0.927, 0.927^40 ≈ 0.05); 80 costs twice the time for little.
PAST_PER_HORIZON = 4


def identify_pbsid(signals: Signals, *, order: int | Literal["auto"] = "auto", horizon: int = 10,
                   past: int | None = None, estimate_d: bool = False, state_order: int | None = None,
                   noise_states: int | None = None, max_order: int | None = None) -> Model:
    """PBSID-opt (module docstring): ``horizon`` = future window ``f``, ``past`` = VARX order ``p``
    (default ``4 f``, must be ``≥ f``).

    ``order`` is the plant order of the returned model; ``state_order`` the innovation-model order
    kept by the SVD (default: chosen from the singular values between ``order`` and ``order +
    noise_states``, ``noise_states`` default ``n_y``; see
    :func:`servoid.core.sopim.select_state_order`); ``max_order`` bounds that choice and the
    ``"auto"`` search (default ``max(order, ⌊f n_y / 2⌋)``, at most ``f n_y − 1``).
    """
    check_order(order)
    if not isinstance(horizon, (int, np.integer)) or horizon < 2:
        raise DataShapeError(f"horizon must be an integer >= 2, got {horizon!r}")
    f = int(horizon)
    p = PAST_PER_HORIZON * f if past is None else past
    if not isinstance(p, (int, np.integer)) or p < f:
        raise DataShapeError(f"past must be an integer >= horizon ({f}), got {past!r}")
    n_r, n_u, n_y = signals.r.shape[1], signals.u.shape[1], signals.y.shape[1]
    noise_states = n_y if noise_states is None else noise_states
    if order != "auto" and order >= f * n_y:
        raise DataShapeError(f"order {order} needs horizon > {order // n_y} for {n_y} output(s)")
    m = n_u + n_y
    width = (p + 1) * m
    have = windows_available(signals, p + 1)
    if have < 2 * width:
        return Model.failed("insufficient_data", f"{have} windows of {p + 1} samples are too few: need at least "
                            f"{2 * width} (past window {p})", ts=signals.ts, n_u=n_u, n_y=n_y, method="pbsid")
    why = constant_channel(signals, ("u", "y"))
    if why:
        return Model.failed("insufficient_excitation", why, ts=signals.ts, n_u=n_u, n_y=n_y, method="pbsid")
    n_ch = n_r + m
    # ψ(k) = [z(k−p); …; z(k)], z = [u; y]: time-major, u before y (positions in the [r, u, y] window).
    index = window_index(n_ch, range(p + 1), range(n_r, n_ch))
    segments, std = centred_segments(signals)
    r_factor, count = window_r_factor(segments, p + 1, index)
    info = {"horizon": f, "past": p, "windows": count, "segments": len(signals.segment_bounds())}
    kz = p * m
    diag = np.abs(np.diag(r_factor))
    if diag.min() <= 1e-12 * diag.max():
        return Model.failed("ill_conditioned", "the past data are rank deficient (a linear combination of u, y "
                            "is constant or repeats)", ts=signals.ts, n_u=n_u, n_y=n_y, method="pbsid", info=info)
    # 1. VARX: the last n_y columns of ψ on the first kz (+ n_u for D) columns.
    k_reg = kz + (n_u if estimate_d else 0)
    xi = np.linalg.solve(r_factor[:k_reg, :k_reg], r_factor[:k_reg, -n_y:]).T  # (n_y, k_reg)
    # 2. Γ K from the VARX Markov parameters.
    lk = np.zeros((f * n_y, kz))
    for i in range(f):
        lk[i * n_y:(i + 1) * n_y, i * m:] = xi[:, :(p - i) * m]
    # 3. SVD of LK Z_p through the LQ factor: LK Z_p = LK R[:, :kz]ᵀ Qᵀ.
    u_svd, sv, _ = np.linalg.svd(lk @ r_factor[:, :kz].T, full_matrices=False)
    if sv[0] <= 0 or not np.isfinite(sv).all():
        return Model.failed("ill_conditioned", "the predicted future is numerically zero", ts=signals.ts, n_u=n_u,
                            n_y=n_y, method="pbsid", singular_values=sv, info=info)
    bound = min(max_order or max(1 if order == "auto" else order, (f * n_y) // 2), f * n_y - 1)
    n_x, selection = select_state_order(sv, order, state_order, bound, noise_states)
    if n_x >= f * n_y:
        raise DataShapeError(f"state_order {n_x} must be < horizon * n_y = {f * n_y}")
    info["state_order"] = n_x
    # x(k) = T Z_p(k), T = S^{-1/2} U_nᵀ LK; as linear maps of ψ(k):
    t = (u_svd[:, :n_x] / np.sqrt(sv[:n_x])).T @ lk
    x0 = np.hstack([t, np.zeros((n_x, m))])  # x(k)
    x1 = np.hstack([np.zeros((n_x, m)), t])  # x(k+1) from z(k−p+1 … k)
    sel_u = np.zeros((n_u, width))
    sel_u[:, kz:kz + n_u] = np.eye(n_u)
    sel_y = np.zeros((n_y, width))
    sel_y[:, kz + n_u:] = np.eye(n_y)
    # 4. C (and D), innovations, then [A B K] — least squares in the metric of ψ (‖R v‖ = ‖Ψᵀ v‖/√N).
    reg = np.vstack([x0, sel_u]) if estimate_d else x0
    cd = np.linalg.lstsq(r_factor @ reg.T, r_factor @ sel_y.T, rcond=None)[0].T
    c = cd[:, :n_x]
    d = cd[:, n_x:] if estimate_d else np.zeros((n_y, n_u))
    innov = sel_y - c @ x0 - d @ sel_u
    reg = np.vstack([x0, sel_u, innov])
    abk, _, rank, _ = np.linalg.lstsq(r_factor @ reg.T, r_factor @ x1.T, rcond=None)
    abk = abk.T
    if rank < reg.shape[0]:
        return Model.failed("ill_conditioned", f"least squares for A/B/K is rank deficient ({rank} < {reg.shape[0]})",
                            ts=signals.ts, n_u=n_u, n_y=n_y, method="pbsid", singular_values=sv, info=info)
    a, b, k = abk[:, :n_x], abk[:, n_x:n_x + n_u], abk[:, n_x + n_u:]
    info["predictor_spectral_radius"] = float(np.max(np.abs(np.linalg.eigvals(a - k @ c))))
    return finish("pbsid", a, b, c, d, signals.ts, order, n_x, singular_values=sv, selection=selection, info=info,
                  n_u=n_u, n_y=n_y, u_std=std[n_r:n_r + n_u], y_std=std[n_r + n_u:])
