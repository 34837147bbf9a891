"""SOPIM — closed-loop subspace identification by orthogonal projections (Huang, Ding & Qin,
*J. Process Control* 15(1):53–66, 2005), and the helpers the instrumental-variable baselines share
(:mod:`.simpca`, :mod:`.pbsid`).

What is implemented (block rows ``f`` = ``horizon`` future, ``p`` = ``past``; columns are the
time instants ``k`` of every contiguous segment, each segment centred on its own mean)::

    W   = [Y_p; U_p]                      instruments "past"   (the published description)
    W   = [Y_p; U_p; R_{p+f}]             instruments "past+r" (default, see below)
    Ŷ_f = Y_f / W,   Û_f = U_f / W        first orthogonal projection (onto the instruments)
    G   = Ŷ_f Π⊥(Û_f)                     second orthogonal projection (removes the projected input)
    G   = U S Vᵀ,  Γ_f = U_n S_n^½         SVD; ``A``, ``C`` from the shift invariance of ``Γ_f``
    Γ⊥ Ŷ_f = Γ⊥ H_f(B, D) Û_f             ``B`` (and ``D``) by linear least squares, ``Γ⊥ = U_{n+1:}ᵀ``

All projections are taken from one LQ factor of ``[W; U_f; Y_f]`` (``Ŷ_f = L31 Q1``,
``Û_f = L21 Q1``), computed blockwise (:func:`window_r_factor`: Gram + Cholesky, or TSQR when
ill-conditioned) without ever forming the Hankel matrices whole.

**What could not be verified.** The original paper was not available to me (nor any public
implementation); the steps above follow the published descriptions (docs/method.md §8) and
the She & Zhao (2018) description ("adopts the EIV model structure of SIMPCA and proposes an
orthogonal projection approach to avoid identifying the parity space of the feedback
controller"). The instrument set in particular is unverified:

* ``instruments="past"`` (``W = [Y_p; U_p]``, exactly the published description, docs/method.md §8) **cannot work in
  closed loop**: ``Û_f`` and the projected plant state ``X̂_f`` both lie in the row space of the
  closed-loop state predicted from the past (plant + controller + noise-model + excitation-filter
  states), so once ``f·n_u`` is at least that dimension, ``Π⊥(Û_f)`` removes ``X̂_f`` entirely and
  the SVD sees only noise. In open loop it needs an input whose future is predictable from its past
  (a high-order coloured input, the EIV papers' "coloured input excitation"): with the benchmark's
  nearly white excitation ``U_f/W`` is almost zero and ``B`` is undetermined.
* ``instruments="past+r"`` (default) adds the known excitation over the whole window
  ``r(k−p … k+f−1)`` to the instruments. ``r`` is independent of the noise, and the future ``r``
  makes ``Û_f`` full rank without containing ``X̂_f`` — the form under which an orthogonal-projection
  EIV method is consistent in closed loop, and my best reading of "avoid identifying the parity
  space of the controller". It is the baseline worth comparing against; use ``"past"`` to see
  the literal reconstruction (docs/method.md §8) fail.

**Noise-model states.** Past outputs predict the coloured output noise, so ``Ŷ_f`` contains the
states of the innovation model (plant + noise model), e.g. 3 on the servo benchmark (2 plant + the
noise pole 0.9). With a fixed plant ``order`` the SVD keeps ``state_order ≥ order`` states (default:
the largest log gap of the singular values at or above ``order``) and the deterministic part
``(A, B, C)`` is then reduced to ``order`` by balanced truncation (:func:`balanced_reduction`);
with ``order="auto"`` the innovation order is returned unreduced. This reduction is not part of the
original method; without it a 2-state fit of a 3-state subspace mixes noise and plant. (Balanced
truncation beat modal truncation on every benchmark plant tried; a spurious near-unit-circle noise
state can still be kept instead of a plant mode — seen once, simpca on the feedthrough plant.)

**Units.** Every channel is scaled to unit variance before the subspace steps and the model is
scaled back at the end (PCA and SVD truncation are not scale invariant), so the result does not
depend on the units of ``r``, ``u``, ``y``; ``info["hankel_singular_values"]`` refer to the
normalised model.

Measured (servo benchmark, order 2, 8 seeds, defaults): see ``tests/core/test_baselines.py``.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import scipy.linalg
from numpy.lib.stride_tricks import sliding_window_view

from servoid.core.errors import DataShapeError
from servoid.core.model import Model
from servoid.core.signals import Signals
from servoid.core.subspace import CONSTANT_RELATIVE_VARIANCE, select_order

Instruments = Literal["past", "past+r"]
INSTRUMENTS: tuple[str, ...] = ("past", "past+r")
#: Windows per block in :func:`window_r_factor`.
CHUNK = 8192
#: Largest condition number of ``R`` for which :func:`window_r_factor` uses the Gram matrix.
GRAM_CONDITION = 1e5
#: Balanced truncation integrates the Gramians over this many samples (doubling), enough for the
#: slowest mode of the plants here (induction-motor flux ≈ 470 samples).
GRAMIAN_SAMPLES = 4096


# --- shared helpers (sopim, simpca, pbsid) ----------------------------------------------------


def centred_segments(signals: Signals) -> tuple[list[np.ndarray], np.ndarray]:
    """Each contiguous segment as ``(n_k, n_r + n_u + n_y)`` = ``[r, u, y]``, minus its own mean and
    divided by the channel's standard deviation over all segments; returns ``(segments, stds)``.

    Unit variance per channel makes every baseline independent of the units of ``r``, ``u``, ``y``
    (PCA and SVD truncation are not scale invariant; SIMPCA's estimate changed by ≈ 0.3 relative FR
    when u and y were rescaled by 0.02 and 50); :func:`finish` maps the model back to the units.
    """
    out = []
    for start, stop in signals.segment_bounds():
        seg = np.hstack([signals.r[start:stop], signals.u[start:stop], signals.y[start:stop]])
        if len(seg):
            out.append(seg - seg.mean(axis=0))
    stacked = np.vstack(out)
    std = np.sqrt(np.mean(stacked * stacked, axis=0))
    std[~(std > 0)] = 1.0
    return [seg / std for seg in out], std


def constant_channel(signals: Signals, channels: tuple[str, ...] = ("r", "u", "y")) -> str | None:
    """Why the data cannot identify anything (a constant channel), or ``None``."""
    for name in channels:
        x = getattr(signals, name)
        var, mean = x.var(axis=0), x.mean(axis=0)
        constant = var <= CONSTANT_RELATIVE_VARIANCE * (var + mean * mean) + np.finfo(float).tiny
        if constant.any():
            idx = int(np.argmax(constant))
            return f"{name}[{idx}] is constant (value {float(mean[idx]):.6g})"
    return None


def window_index(n_channels: int, times, channels) -> np.ndarray:
    """Positions in a flattened window ``w[t, ch]`` (row-major) for ``times × channels``, time-major.

    The order matches :func:`servoid.core.moesp._data_hankel`: block row ``t``, channel ``ch``.
    """
    times = np.asarray(list(times), dtype=np.int64)
    channels = np.asarray(list(channels), dtype=np.int64)
    return (times[:, None] * n_channels + channels[None, :]).reshape(-1)


def window_r_factor(segments: list[np.ndarray], length: int, index: np.ndarray,
                    chunk: int = CHUNK) -> tuple[np.ndarray, int]:
    """Upper-triangular ``R`` with ``Rᵀ R = Ψ Ψᵀ / N`` for the stacked windows.

    Column ``k`` of ``Ψ`` is ``segment[k : k + length].ravel()[index]`` for every window that fits
    inside one segment (no window spans a gap); ``N`` is the number of windows. ``L = Rᵀ`` is the LQ
    factor of ``Ψ/√N``, built block by block so that the Hankel matrix is never formed whole: the
    Gram matrix ``Ψ Ψᵀ`` (one BLAS product per block) and its Cholesky factor when ``R`` is well
    conditioned (``cond R ≤`` :data:`GRAM_CONDITION`), else TSQR (QR of each block, then of the
    stacked factors). The Gram route loses ``cond(R)² ε`` relative accuracy (≤ 2e-6 at the
    threshold, far below the statistical error of any estimate from noisy data) and is several
    times faster; ill-conditioned data (e.g. heavily oversampled) take the exact route.
    """
    gram, count = np.zeros((len(index), len(index))), 0
    for block in _window_blocks(segments, length, index, chunk):
        gram += block.T @ block
        count += block.shape[0]
    if count == 0:
        return np.zeros((0, len(index))), 0
    try:
        r = np.linalg.cholesky(gram / count).T
        if np.linalg.cond(r) <= GRAM_CONDITION:
            return r, count
    except np.linalg.LinAlgError:
        pass
    factors = [_r_factor(block) for block in _window_blocks(segments, length, index, chunk)]
    r = factors[0] if len(factors) == 1 else _r_factor(np.asfortranarray(np.vstack(factors)))
    return r / math.sqrt(count), count


def _window_blocks(segments, length, index, chunk):
    """Blocks of rows ``ψ(k)ᵀ`` (Fortran order), ``chunk`` windows at a time, segment by segment."""
    for seg in segments:
        n_win = seg.shape[0] - length + 1
        if n_win <= 0:
            continue
        view = sliding_window_view(seg, (length, seg.shape[1]))[:, 0]  # (n_win, length, n_ch)
        for start in range(0, n_win, chunk):
            flat = view[start:start + chunk].reshape(-1, length * seg.shape[1])
            yield flat.T[index].T


def _r_factor(block: np.ndarray) -> np.ndarray:
    """``R`` of the QR of ``block`` (overwritten), ``(min(rows, cols), cols)``."""
    qr, _, _, info = scipy.linalg.lapack.dgeqrf(block, overwrite_a=True)
    if info != 0:
        raise np.linalg.LinAlgError(f"dgeqrf failed (info {info})")
    return np.triu(qr[:min(block.shape)])


def windows_available(signals: Signals, length: int) -> int:
    """Number of windows of ``length`` samples inside the segments."""
    return sum(max(0, stop - start - length + 1) for start, stop in signals.segment_bounds())


def innovation_order(singular_values: np.ndarray, order: int, bound: int) -> int:
    """Largest log gap ``σ_k / σ_{k+1}`` for ``order ≤ k ≤ bound`` (the plant states plus the
    noise-model states the past predicts)."""
    s = np.maximum(np.asarray(singular_values, float), np.finfo(float).tiny)
    bound = min(bound, len(s) - 1)
    if bound <= order:
        return order
    gaps = np.log(s[order - 1:bound]) - np.log(s[order:bound + 1])
    return order + int(np.argmax(gaps))


def shift_ac(gamma: np.ndarray, n_y: int) -> tuple[np.ndarray, np.ndarray]:
    """``C = Γ[:n_y]`` and ``A`` from the shift invariance ``Γ[n_y:] = Γ[:-n_y] A`` (least squares)."""
    return np.linalg.lstsq(gamma[:-n_y], gamma[n_y:], rcond=None)[0], gamma[:n_y].copy()


def toeplitz_markov(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, f: int) -> np.ndarray:
    """Block lower-triangular Toeplitz ``H_f``: ``D`` on the diagonal, ``C A^{i−j−1} B`` below."""
    n_y, n_u = d.shape
    h = np.zeros((f * n_y, f * n_u))
    markov = [d]
    m = c
    for _ in range(f - 1):
        markov.append(m @ b)
        m = m @ a
    for i in range(f):
        for j in range(i + 1):
            h[i * n_y:(i + 1) * n_y, j * n_u:(j + 1) * n_u] = markov[i - j]
    return h


def parity_least_squares(a: np.ndarray, c: np.ndarray, left: np.ndarray, right: np.ndarray,
                         target: np.ndarray, f: int, n_u: int, with_d: bool):
    """``B`` (and ``D``) minimising ``‖left · H_f(B, D) · right − target‖_F``.

    ``H_f`` is linear in ``(B, D)`` for known ``(A, C)``; each unknown's column of the regressor is
    ``left H_f(E_k) right`` for the unit matrix ``E_k``. Columns are equilibrated before solving.
    Returns ``(B, D, rank, n_unknowns)``.
    """
    n, n_y = a.shape[0], c.shape[0]
    cols = []
    zero_b, zero_d = np.zeros((n, n_u)), np.zeros((n_y, n_u))
    for j in range(n_u):
        for i in range(n):
            e = zero_b.copy()
            e[i, j] = 1.0
            cols.append((left @ toeplitz_markov(a, e, c, zero_d, f) @ right).reshape(-1))
    if with_d:
        for j in range(n_u):
            for i in range(n_y):
                e = zero_d.copy()
                e[i, j] = 1.0
                cols.append((left @ np.kron(np.eye(f), e) @ right).reshape(-1))
    phi = np.array(cols).T
    norm = np.linalg.norm(phi, axis=0)
    norm[norm == 0] = 1.0
    theta, _, rank, _ = np.linalg.lstsq(phi / norm, target.reshape(-1), rcond=None)
    theta = theta / norm
    b = theta[:n * n_u].reshape(n_u, n).T
    d = theta[n * n_u:].reshape(n_u, n_y).T if with_d else zero_d
    return b, d, int(rank), phi.shape[1]


def _psd_sqrt(w: np.ndarray) -> np.ndarray:
    """``F`` with ``F Fᵀ = w`` for a symmetric positive semi-definite ``w`` (negative rounding clipped)."""
    lam, v = np.linalg.eigh(0.5 * (w + w.T))
    return v * np.sqrt(np.clip(lam, 0.0, None))


def balanced_reduction(a: np.ndarray, b: np.ndarray, c: np.ndarray, order: int,
                       samples: int = GRAMIAN_SAMPLES):
    """Square-root balanced truncation of ``(A, B, C)`` to ``order`` states.

    Gramians over ``samples`` steps, ``W_c = Σ A^k B Bᵀ A^kᵀ`` and ``W_o = Σ A^kᵀ Cᵀ C A^k`` by
    doubling: the infinite-horizon Gramians for a stable ``A``, finite-horizon ones for an
    integrator, and for an unstable estimate only as many steps as its fastest-growing mode takes
    to grow tenfold (so that a spurious unstable mode does not dominate the ranking). Modes that
    ``u`` does not reach (the noise-model states of an innovation model) have Hankel singular
    value ≈ 0 and are removed. Returns ``(A_r, B_r, C_r, hankel_singular_values)``;
    ``order ≥ n`` returns the input unchanged.
    """
    n = a.shape[0]
    if order >= n:
        return a, b, c, np.zeros(0)
    rho = float(np.max(np.abs(np.linalg.eigvals(a))))
    if rho > 1.0:  # an unstable (usually spurious) mode: integrate only while it grows at most 10x
        samples = min(samples, max(2 * n, int(math.log(10.0) / math.log(rho))))
    wc, wo, ak = b @ b.T, c.T @ c, a.copy()
    for _ in range(max(1, int(math.log2(samples)))):  # 2^k <= samples steps
        wc = wc + ak @ wc @ ak.T
        wo = wo + ak.T @ wo @ ak
        ak = ak @ ak
    r, s = _psd_sqrt(wc), _psd_sqrt(wo)
    u, hsv, vt = np.linalg.svd(s.T @ r)
    if not hsv[order - 1] > 1e-12 * hsv[0]:
        raise np.linalg.LinAlgError(f"only {int(np.sum(hsv > 1e-12 * hsv[0]))} Hankel singular values are "
                                    f"non-zero, cannot keep {order} states")
    scale = hsv[:order] ** -0.5
    t_right = (r @ vt[:order].T) * scale
    t_left = scale[:, None] * (u[:, :order].T @ s.T)
    return t_left @ a @ t_right, t_left @ b, c @ t_right, hsv


def check_order(order) -> None:
    if order != "auto" and (isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 1):
        raise DataShapeError(f"order must be a positive integer or 'auto', got {order!r}")


def finish(method: str, a, b, c, d, ts: float, order, n_x: int, *, singular_values, selection: str,
           info: dict, n_u: int, n_y: int, u_std: np.ndarray, y_std: np.ndarray) -> Model:
    """Reduce an ``n_x``-state estimate to the plant ``order`` (when fixed and smaller; in the
    normalised units, so that the truncation does not depend on the data's units), go back to the
    data's units (the estimate is for unit-variance ``u``, ``y``: ``B → B/σ_u``, ``C → σ_y C``,
    ``D → σ_y D/σ_u``) and wrap it."""
    if order != "auto" and n_x > order:
        try:
            a, b, c, hsv = balanced_reduction(a, b, c, int(order))
        except np.linalg.LinAlgError as exc:
            return Model.failed("ill_conditioned", f"reduction to order {order} failed: {exc}", ts=ts, n_u=n_u,
                                n_y=n_y, method=method, singular_values=singular_values, info=info)
        info["hankel_singular_values"] = [float(v) for v in hsv]
        selection += f"; reduced {n_x} -> {order} states by balanced truncation"
    b, c, d = b / u_std[None, :], y_std[:, None] * c, y_std[:, None] * d / u_std[None, :]
    if not all(np.isfinite(m).all() for m in (a, b, c, d)):
        return Model.failed("ill_conditioned", "non-finite model matrices", ts=ts, n_u=n_u, n_y=n_y,
                            method=method, singular_values=singular_values, info=info)
    return Model(a, b, c, d, ts, method=method, singular_values=singular_values, order_selection=selection,
                 info=info)


def select_state_order(sv: np.ndarray, order, state_order: int | None, bound: int,
                       noise_states: int) -> tuple[int, str]:
    """The number of states the subspace step keeps, and how it was chosen.

    ``state_order`` fixed: that. ``order="auto"``: the largest log gap up to ``bound``. A fixed plant
    ``order``: the largest log gap for ``order ≤ k ≤ min(bound, order + noise_states)`` — the plant
    plus at most ``noise_states`` noise-model states (default ``n_y``: one per output, the
    first-order coloured noise of the benchmarks). More freedom lets noise pick spurious states
    (on the servo at N = 5e3, 1 seed of 8 picked 4 states, one of them an unstable mode at −1.01).
    """
    if state_order is not None:
        if not isinstance(state_order, (int, np.integer)) or state_order < 1:
            raise DataShapeError(f"state_order must be a positive integer, got {state_order!r}")
        if order != "auto" and state_order < order:
            raise DataShapeError(f"state_order ({state_order}) must be >= order ({order})")
        return int(state_order), f"fixed: {state_order} states"
    if order == "auto":
        n = select_order(sv, bound)
        return n, f"auto: largest log gap of singular values 1..{bound}"
    bound = min(bound, int(order) + noise_states)
    n = innovation_order(sv, int(order), bound)
    return n, f"fixed plant order {order}; {n} states (largest log gap of singular values {order}..{bound})"


# --- SOPIM -----------------------------------------------------------------------------------


def instrument_layout(n_r: int, n_u: int, n_y: int, p: int, f: int, instruments: str):
    """Window positions of ``W``, ``U_f``, ``Y_f`` in a window of ``p + f`` samples of ``[r, u, y]``."""
    n_ch = n_r + n_u + n_y
    ch_r, ch_u, ch_y = range(n_r), range(n_r, n_r + n_u), range(n_r + n_u, n_ch)
    parts = [window_index(n_ch, range(p), ch_y), window_index(n_ch, range(p), ch_u)]
    if instruments == "past+r":
        parts.append(window_index(n_ch, range(p + f), ch_r))
    w = np.concatenate(parts)
    return w, window_index(n_ch, range(p, p + f), ch_u), window_index(n_ch, range(p, p + f), ch_y)


def prepare_iv(signals: Signals, method: str, order, horizon: int, past: int | None, instruments: str):
    """Shared validation of sopim/simpca; returns ``(p, failure_model_or_None)``."""
    check_order(order)
    if not isinstance(horizon, (int, np.integer)) or horizon < 2:
        raise DataShapeError(f"horizon must be an integer >= 2, got {horizon!r}")
    p = horizon if past is None else past
    if not isinstance(p, (int, np.integer)) or p < 1:
        raise DataShapeError(f"past must be a positive integer, got {past!r}")
    if instruments not in INSTRUMENTS:
        raise DataShapeError(f"instruments must be one of {INSTRUMENTS}, got {instruments!r}")
    n_r, n_u, n_y = signals.r.shape[1], signals.u.shape[1], signals.y.shape[1]
    if order != "auto" and order > (horizon - 1) * n_y:
        raise DataShapeError(f"order {order} needs horizon > {order // n_y + 1} for {n_y} output(s)")
    rows = p * (n_u + n_y) + (p + horizon) * n_r * (instruments == "past+r") + horizon * (n_u + n_y)
    have = windows_available(signals, p + horizon)
    if have < 2 * rows:
        return p, Model.failed("insufficient_data", f"{have} windows of {p + horizon} samples are too few: need "
                               f"at least {2 * rows} (past {p}, horizon {horizon})", ts=signals.ts, n_u=n_u,
                               n_y=n_y, method=method)
    why = constant_channel(signals, ("r", "u", "y") if instruments == "past+r" else ("u", "y"))
    if why:
        return p, Model.failed("insufficient_excitation", why, ts=signals.ts, n_u=n_u, n_y=n_y, method=method)
    return p, None


def identify_sopim(signals: Signals, *, order: int | Literal["auto"] = "auto", horizon: int = 10,
                   past: int | None = None, instruments: Instruments = "past+r", estimate_d: bool = False,
                   state_order: int | None = None, noise_states: int | None = None,
                   max_order: int | None = None) -> Model:
    """SOPIM (module docstring): ``horizon`` = future block rows ``f``, ``past`` = ``p`` (default ``f``).

    ``order`` is the plant order of the returned model; ``state_order`` the number of states kept
    by the SVD (default: chosen from the singular values between ``order`` and ``order +
    noise_states``, ``noise_states`` default ``n_y``; see :func:`select_state_order`); ``max_order``
    bounds that choice and the ``"auto"`` search (default ``max(order, ⌊f n_y / 2⌋)``, at most
    ``(f − 1) n_y``). ``instruments``: ``"past+r"`` (default) or ``"past"`` (module docstring).
    """
    p, failed = prepare_iv(signals, "sopim", order, horizon, past, instruments)
    if failed:
        return failed
    f = horizon
    n_r, n_u, n_y = signals.r.shape[1], signals.u.shape[1], signals.y.shape[1]
    noise_states = n_y if noise_states is None else noise_states
    idx_w, idx_u, idx_y = instrument_layout(n_r, n_u, n_y, p, f, instruments)
    segments, std = centred_segments(signals)
    r_factor, count = window_r_factor(segments, p + f, np.concatenate([idx_w, idx_u, idx_y]))
    lower = r_factor.T
    kw, ku = len(idx_w), len(idx_u)
    l21, l31 = lower[kw:kw + ku, :kw], lower[kw + ku:, :kw]
    info = {"horizon": f, "past": p, "instruments": instruments, "windows": count,
            "segments": len(signals.segment_bounds())}
    # Second projection: remove the row space of Û_f = L21 Q1 from Ŷ_f = L31 Q1.
    _, su, vt_u = np.linalg.svd(l21, full_matrices=False)
    keep = su > 1e-10 * max(su[0], np.finfo(float).tiny)
    basis = vt_u[keep]
    g = l31 - (l31 @ basis.T) @ basis
    info["projected_input_rank"] = int(keep.sum())
    u_svd, sv, _ = np.linalg.svd(g)
    if sv[0] <= 1e-12 * max(np.linalg.norm(l31), np.finfo(float).tiny):
        return Model.failed("ill_conditioned", "the projected output is numerically zero", ts=signals.ts, n_u=n_u,
                            n_y=n_y, method="sopim", singular_values=sv, info=info)
    bound = min(max_order or max(1 if order == "auto" else order, (f * n_y) // 2), (f - 1) * n_y)
    n_x, selection = select_state_order(sv, order, state_order, bound, noise_states)
    if n_x > (f - 1) * n_y:
        raise DataShapeError(f"state_order {n_x} needs horizon > {n_x // n_y + 1}")
    info["state_order"] = n_x
    gamma = u_svd[:, :n_x] * np.sqrt(sv[:n_x])
    a, c = shift_ac(gamma, n_y)
    gperp = u_svd[:, n_x:].T
    b, d, rank, unknowns = parity_least_squares(a, c, gperp, l21, gperp @ l31, f, n_u, estimate_d)
    if rank < unknowns:
        return Model.failed("ill_conditioned", f"least squares for B/D is rank deficient ({rank} < {unknowns})",
                            ts=signals.ts, n_u=n_u, n_y=n_y, method="sopim", singular_values=sv, info=info)
    return finish("sopim", a, b, c, d, signals.ts, order, n_x, singular_values=sv, selection=selection, info=info,
                  n_u=n_u, n_y=n_y, u_std=std[n_r:n_r + n_u], y_std=std[n_r + n_u:])
