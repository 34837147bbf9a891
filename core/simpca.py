"""SIMPCA — subspace identification in the parity space by principal component analysis
(Wang & Qin, *J. Process Control* 12(8):841–855, 2002, errors-in-variables; closed-loop version
*Automatica* 42(2):315–320, 2006), as reconstructed here.

The extended model ``Y_f = Γ_f X_f + H_f U_f + noise`` written as ``[I, −H_f] [Y_f; U_f] = Γ_f X_f
+ noise`` and multiplied by ``Γ_f^⊥`` (``Γ_f^⊥ Γ_f = 0``) gives the parity relation
``[Γ_f^⊥, −Γ_f^⊥ H_f] [Y_f; U_f] = Γ_f^⊥ · noise``. Instruments ``W`` uncorrelated with the future
noise remove the right-hand side. Implemented (``f`` = ``horizon``, ``p`` = ``past``)::

    M   = [Y_f; U_f] Wᵀ/N · (W Wᵀ/N)^{-½}      column-weighted (default) — the SVD of L21, the
                                               LQ block of [W; Y_f; U_f] (``weighting=False``:
                                               unweighted M = [Y_f; U_f] Wᵀ/N = L21 L11ᵀ)
    M   = U S Vᵀ                               PCA; the f n_y − n left singular vectors of the
    U_0ᵀ = [P_y, P_u] = T [Γ_f^⊥, −Γ_f^⊥ H_f]  smallest singular values span the parity space
    Γ_f = null(P_y)                            (right singular vectors of P_y for its n zero ones)
    A, C                                       shift invariance of Γ_f
    P_y H_f(B, D) = −P_u                       B (and D) by linear least squares

The rank of ``M`` is ``f n_u + n``: the state count is read from ``S[f n_u:]`` (the same gap rule
as :mod:`.sopim`). Column weighting follows She & Zhao's remark that SIMPCA (unlike SOPIM) uses
column weighting; its exact form in the papers (``(W Wᵀ)^{-½}`` here) is not verified.

**What could not be verified.** Neither paper was available to me (nor a public implementation);
the steps above are the parity-space/PCA structure described in docs/method.md §8,
in the standard form ``Γ_f^⊥`` / ``Γ_f^⊥ H_f`` of the EIV subspace literature. The instrument set is
the same open question as in :mod:`.sopim`:

* ``instruments="past"`` (``W = [Y_p; U_p]``, the published description, docs/method.md §8): in closed loop the left
  null space of ``M`` also contains the controller's parity vectors and the projected input is rank
  deficient, so the smallest singular vectors mix plant and controller (biased, not consistent);
  in open loop it needs an input whose future is predictable from its past (coloured, of order
  ``≥ f n_u``) — with the benchmark's nearly white excitation ``U_f Wᵀ`` has rank ≈ 4 and the
  parity space contains input-only vectors.
* ``instruments="past+r"`` (default): ``W`` also holds the known excitation ``r(k−p … k+f−1)``;
  the future ``r`` makes ``U_f Wᵀ`` full rank and keeps the controller's parity out of the null
  space (the controller relation involves ``r_f``, which is not in ``[Y_f; U_f]``).

Noise-model states are handled as in :mod:`.sopim` (``state_order`` states, then balanced
truncation to the plant ``order``), and so are units: every channel is scaled to unit variance
first — PCA is not scale invariant, and without the scaling rescaling u and y by 0.02 and 50 moved
the estimate by 0.3 relative FR error. Measured figures: ``tests/core/test_baselines.py``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from servoid.core.errors import DataShapeError
from servoid.core.model import Model
from servoid.core.signals import Signals
from servoid.core.sopim import (Instruments, instrument_layout, centred_segments, finish, parity_least_squares, prepare_iv,
                    select_state_order, shift_ac, window_r_factor)


def identify_simpca(signals: Signals, *, order: int | Literal["auto"] = "auto", horizon: int = 10,
                    past: int | None = None, instruments: Instruments = "past+r", weighting: bool = True,
                    estimate_d: bool = False, state_order: int | None = None,
                    noise_states: int | None = None, max_order: int | None = None) -> Model:
    """SIMPCA (module docstring): ``horizon`` = future block rows ``f``, ``past`` = ``p`` (default ``f``).

    ``order``, ``state_order``, ``noise_states``, ``max_order`` and ``instruments`` as in
    :func:`servoid.core.sopim.identify_sopim`; ``weighting``: column weighting (module docstring).
    ``singular_values`` are all ``f (n_y + n_u)`` singular values of the (weighted) PCA matrix.
    """
    p, failed = prepare_iv(signals, "simpca", order, horizon, past, instruments)
    if failed:
        return failed
    f = horizon
    n_r, n_u, n_y = signals.r.shape[1], signals.u.shape[1], signals.y.shape[1]
    noise_states = n_y if noise_states is None else noise_states
    idx_w, idx_u, idx_y = instrument_layout(n_r, n_u, n_y, p, f, instruments)
    segments, std = centred_segments(signals)
    r_factor, count = window_r_factor(segments, p + f, np.concatenate([idx_w, idx_y, idx_u]))
    lower = r_factor.T
    kw = len(idx_w)
    l11, l21 = lower[:kw, :kw], lower[kw:, :kw]
    info = {"horizon": f, "past": p, "instruments": instruments, "weighting": bool(weighting), "windows": count,
            "segments": len(signals.segment_bounds())}
    pca = l21 if weighting else l21 @ l11.T
    u_svd, sv_all, _ = np.linalg.svd(pca, full_matrices=True)
    rows = f * (n_y + n_u)
    sv = np.zeros(rows)
    sv[:len(sv_all)] = sv_all
    state_sv = sv[f * n_u:]
    bound = min(max_order or max(1 if order == "auto" else order, (f * n_y) // 2), (f - 1) * n_y)
    n_x, selection = select_state_order(state_sv, order, state_order, bound, noise_states)
    selection += f" (counted after the first {f * n_u} singular values, the input directions)"
    if n_x > (f - 1) * n_y:
        raise DataShapeError(f"state_order {n_x} needs horizon > {n_x // n_y + 1}")
    info["state_order"] = n_x
    q = f * n_y - n_x
    parity = u_svd[:, rows - q:].T  # left singular vectors of the q smallest singular values
    p_y, p_u = parity[:, :f * n_y], parity[:, f * n_y:]
    _, s_y, vt_y = np.linalg.svd(p_y, full_matrices=True)
    info["parity_rank_ratio"] = float(s_y[-1] / s_y[0]) if len(s_y) else 0.0
    gamma = vt_y[-n_x:].T
    a, c = shift_ac(gamma, n_y)
    b, d, rank, unknowns = parity_least_squares(a, c, p_y, np.eye(f * n_u), -p_u, f, n_u, estimate_d)
    if rank < unknowns:
        return Model.failed("ill_conditioned", f"least squares for B/D is rank deficient ({rank} < {unknowns})",
                            ts=signals.ts, n_u=n_u, n_y=n_y, method="simpca", singular_values=sv, info=info)
    return finish("simpca", a, b, c, d, signals.ts, order, n_x, singular_values=sv, selection=selection, info=info,
                  n_u=n_u, n_y=n_y, u_std=std[n_r:n_r + n_u], y_std=std[n_r + n_u:])

