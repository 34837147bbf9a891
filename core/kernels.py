"""Compiled loops for the small least-squares problems of a judgement (docs/resources.md, "Compiled fits").

A judgement fits dozens of structures on stacks of 1–20 members whose matrices have tens to a few hundred
rows and at most a dozen columns. With numpy's stacked linear algebra such a fit is some forty calls of a
few microseconds each around a few microseconds of arithmetic; here each member is one pass of loops compiled
by numba (cached on disk after the first use): Householder least squares, and recursions over the lags where
the numpy code convolved with FFTs. The equations are those of :mod:`servoid.core.subspace` (steps 4–5 of
docs/method.md) and of the held-out score of :mod:`servoid.core.trust` (step 3 of docs/trust.md).

Every function takes and returns plain arrays; a member whose numbers are not finite is returned as not
valid (NaN matrices, infinite error) instead of raising, as the numpy versions did.
"""

from __future__ import annotations

import time

import numpy as np
from numba import njit


@njit(cache=True)
def _finite(x) -> bool:
    for v in x.ravel():
        if not np.isfinite(v):
            return False
    return True


@njit(cache=True)
def _reflect(r, j, v0, vv, target, col):
    """Apply the Householder reflection of column ``j`` (``v = [v0, r[j+1:, j]]``, ``‖v‖² = vv``) to
    ``target[j:, col]``."""
    m = r.shape[0]
    dot = v0 * target[j, col]
    for i in range(j + 1, m):
        dot += r[i, j] * target[i, col]
    f = 2.0 * dot / vv
    target[j, col] -= f * v0
    for i in range(j + 1, m):
        target[i, col] -= f * r[i, j]


@njit(cache=True)
def _solve_qr(a, b):
    """Least squares ``argmin ‖a x − b‖`` by Householder QR, ``a (m, p)`` with ``m ≥ p``, ``b (m, k)``:
    ``(x, |diag R|)``. A zero pivot (an exactly dependent column) leaves ``x`` NaN: the caller's member is then
    not valid."""
    m, p = a.shape
    k = b.shape[1]
    if m < p:  # fewer equations than unknowns: no least-squares solution of this kind (numba checks no bounds)
        return np.full((p, k), np.nan), np.zeros(p)
    r = a.copy()
    rhs = b.copy()
    diag = np.zeros(p)
    for j in range(p):
        norm = 0.0
        for i in range(j, m):
            norm += r[i, j] * r[i, j]
        norm = np.sqrt(norm)
        if norm == 0.0:
            continue
        alpha = -norm if r[j, j] >= 0 else norm
        v0 = r[j, j] - alpha
        vv = v0 * v0 + norm * norm - r[j, j] * r[j, j]  # ‖v‖² with v = x − α e₁
        r[j, j] = alpha
        diag[j] = norm
        if vv == 0.0:
            continue
        for col in range(j + 1, p):
            _reflect(r, j, v0, vv, r, col)
        for col in range(k):
            _reflect(r, j, v0, vv, rhs, col)
    x = np.empty((p, k))
    for col in range(k):
        for i in range(p - 1, -1, -1):
            acc = rhs[i, col]
            for q in range(i + 1, p):
                acc -= r[i, q] * x[q, col]
            x[i, col] = acc / r[i, i] if diag[i] > 0 else np.nan
    return x, diag


@njit(cache=True)
def _powers(a, c, count):
    """``C Aⁱ`` for ``i < count``, flat: row ``i n_y + y`` is ``(C Aⁱ)[y]`` (``(count n_y, n)``)."""
    n_y, n = c.shape
    out = np.empty((count * n_y, n))
    for y in range(n_y):
        for j in range(n):
            out[y, j] = c[y, j]
    for i in range(1, count):
        for y in range(n_y):
            for j in range(n):
                acc = 0.0
                for m in range(n):
                    acc += out[(i - 1) * n_y + y, m] * a[m, j]
                out[i * n_y + y, j] = acc
    return out


@njit(cache=True)
def _fit_members(u_svd, singular_values, r_ur, r_yr, n, estimate_d):
    """Steps 4–5 at order ``n`` per stack member: ``A`` from the shift of ``Γ = U₁ Σ₁^½``, ``C`` its first block
    row, then ``[vec R_xr(τ0); vec B; vec D]`` from the instrument equation by column-equilibrated least squares.

    ``u_svd (S, f n_y, f n_y)``, ``singular_values (S, f n_y)``, ``r_ur (S, L, n_u, n_r)``, ``r_yr (S, L, n_y, n_r)``.
    Returns ``a, b, c, d, x0, fit_pct, valid`` as :class:`servoid.core.subspace.Fit` holds them."""
    s_count, n_lags, n_u, n_r = r_ur.shape
    n_y = r_yr.shape[2]
    rows_gamma = u_svd.shape[1]
    k0, kb = n * n_r, n * n_r + n * n_u
    cols = kb + (n_y * n_u if estimate_d else 0)
    rows = n_lags * n_r * n_y
    a_out = np.full((s_count, n, n), np.nan)
    b_out = np.full((s_count, n, n_u), np.nan)
    c_out = np.full((s_count, n_y, n), np.nan)
    d_out = np.zeros((s_count, n_y, n_u))
    x0_out = np.full((s_count, n, n_r), np.nan)
    fit_out = np.zeros(s_count)
    valid = np.zeros(s_count, np.bool_)
    for s in range(s_count):
        gamma = np.empty((rows_gamma, n))
        for i in range(rows_gamma):
            for j in range(n):
                gamma[i, j] = u_svd[s, i, j] * np.sqrt(singular_values[s, j])
        c = gamma[:n_y].copy()
        c_out[s] = c
        if not _finite(gamma):
            continue
        a = _solve_qr(gamma[:-n_y].copy(), gamma[n_y:].copy())[0]
        a_out[s] = a
        if not _finite(a):
            continue
        powers = _powers(a, c, n_lags)
        # Row (i, r, y) of R_yr(τ0+i) = C Aⁱ R_xr(τ0) + Σ_{k<i} C A^{i−1−k} B R_ur(τ0+k) + D R_ur(τ0+i); the
        # coefficient of B[m, u] is C Z_i[:, m, u, r] with Z_i = Σ_{k<i} A^{i−1−k} e_m R_ur(τ0+k)[u, r].
        phi = np.zeros((rows, cols))
        target = np.empty((rows, 1))
        z = np.zeros((n, n, n_u, n_r))
        z_next = np.empty((n, n, n_u, n_r))
        for i in range(n_lags):
            for r in range(n_r):
                for y in range(n_y):
                    row = (i * n_r + r) * n_y + y
                    target[row, 0] = r_yr[s, i, y, r]
                    for m in range(n):
                        phi[row, r * n + m] = powers[i * n_y + y, m]
                        for u in range(n_u):
                            acc = 0.0
                            for j in range(n):
                                acc += c[y, j] * z[j, m, u, r]
                            phi[row, k0 + u * n + m] = acc
                    if estimate_d:
                        for u in range(n_u):
                            phi[row, kb + u * n_y + y] = r_ur[s, i, u, r]
            for j in range(n):
                for m in range(n):
                    for u in range(n_u):
                        for r in range(n_r):
                            acc = r_ur[s, i, u, r] if j == m else 0.0
                            for p in range(n):
                                acc += a[j, p] * z[p, m, u, r]
                            z_next[j, m, u, r] = acc
            z, z_next = z_next, z
        if not _finite(phi):
            continue
        scaled = np.empty((rows, cols))
        scale = np.empty(cols)
        for j in range(cols):
            norm = 0.0
            for i in range(rows):
                norm += phi[i, j] * phi[i, j]
            norm = np.sqrt(norm)
            scale[j] = norm if norm > 0 and np.isfinite(norm) else 1.0
            for i in range(rows):
                scaled[i, j] = phi[i, j] / scale[j]
        theta, diag = _solve_qr(scaled, target)
        if not diag.min() > 1e-12 * max(diag.max(), 1e-300):
            continue  # rank-deficient: no B worth the name (the judge refuses the model with a status)
        for j in range(cols):
            theta[j, 0] /= scale[j]
        if not _finite(theta):
            continue
        for m in range(n):
            for r in range(n_r):
                x0_out[s, m, r] = theta[r * n + m, 0]
            for u in range(n_u):
                b_out[s, m, u] = theta[k0 + u * n + m, 0]
        if estimate_d:
            for y in range(n_y):
                for u in range(n_u):
                    d_out[s, y, u] = theta[kb + u * n_y + y, 0]
        energy, resid = 0.0, 0.0
        for i in range(rows):
            e = target[i, 0]
            for j in range(cols):
                e -= phi[i, j] * theta[j, 0]
            energy += target[i, 0] * target[i, 0]
            resid += e * e
        fit_out[s] = 100.0 * (1.0 - np.sqrt(resid) / np.sqrt(energy)) if energy > 0 else 0.0
        valid[s] = True
    return a_out, b_out, c_out, d_out, x0_out, fit_out, valid


@njit(cache=True)
def _forced(a, b, c, d, r_ur):
    """The model's ``R_yr`` from a zero correlation state, driven by ``r_ur (L, n_u, n_r)``, flat: row ``i n_y + y``
    (``Σ_{k≤i} M_{i−k} R_ur(k)`` as the recursion ``x ← A x + B R_ur(i)``, ``L n²`` instead of ``L²`` products)."""
    length, n_u, n_r = r_ur.shape
    n_y, n = c.shape
    out = np.empty((length * n_y, n_r))
    x = np.zeros((n, n_r))
    nxt = np.empty((n, n_r))
    for i in range(length):
        for r in range(n_r):
            for y in range(n_y):
                acc = 0.0
                for m in range(n):
                    acc += c[y, m] * x[m, r]
                for u in range(n_u):
                    acc += d[y, u] * r_ur[i, u, r]
                out[i * n_y + y, r] = acc
            for m in range(n):
                acc = 0.0
                for j in range(n):
                    acc += a[m, j] * x[j, r]
                for u in range(n_u):
                    acc += b[m, u] * r_ur[i, u, r]
                nxt[m, r] = acc
        x, nxt = nxt, x
    return out


@njit(cache=True)
def _held_out_errors(a, b, c, d, valid, train_ur, train_yr, held_ur, held_yr):
    """``‖R_yr − R̂_yr‖²`` per member on the held-out correlations: the model driven by the held-out ``R_ur``,
    its correlation initial state fitted to the training correlations (``inf`` where that fails)."""
    s_count, length, n_y, n_r = held_yr.shape
    n = a.shape[-1]
    out = np.full(s_count, np.inf)
    for s in range(s_count):
        if not (valid[s] and _finite(a[s]) and _finite(b[s]) and _finite(c[s]) and _finite(d[s])):
            continue
        flat = _powers(a[s], c[s], length)
        if not _finite(flat):
            continue
        resid = _forced(a[s], b[s], c[s], d[s], train_ur[s])
        for i in range(length):
            for y in range(n_y):
                for r in range(n_r):
                    resid[i * n_y + y, r] = train_yr[s, i, y, r] - resid[i * n_y + y, r]
        x0 = _solve_qr(flat, resid)[0]
        pred = _forced(a[s], b[s], c[s], d[s], held_ur[s])
        err = 0.0
        for i in range(length):
            for y in range(n_y):
                for r in range(n_r):
                    e = held_yr[s, i, y, r] - pred[i * n_y + y, r]
                    for m in range(n):
                        e -= flat[i * n_y + y, m] * x0[m, r]
                    err += e * e
        if np.isfinite(err):
            out[s] = err
    return out



def _arg(x, dtype=np.float64) -> np.ndarray:
    """Every call with one array type (contiguous, writable, float64 or bool): one compiled signature, not one per
    layout (numba compiles again for a read-only or strided argument)."""
    if isinstance(x, np.ndarray) and x.dtype == dtype and x.flags.c_contiguous and x.flags.writeable:
        return x
    return np.require(x, dtype, "CW")


def fit_members(u_svd, singular_values, r_ur, r_yr, n: int, estimate_d: bool) -> tuple[np.ndarray, ...]:
    """:func:`_fit_members` (steps 4–5 per stack member) on any arrays."""
    return _fit_members(_arg(u_svd), _arg(singular_values), _arg(r_ur), _arg(r_yr), int(n), bool(estimate_d))


def held_out_errors(a, b, c, d, valid, train_ur, train_yr, held_ur, held_yr) -> np.ndarray:
    """:func:`_held_out_errors` (the held-out score per stack member) on any arrays."""
    return _held_out_errors(_arg(a), _arg(b), _arg(c), _arg(d), _arg(valid, np.bool_), _arg(train_ur),
                            _arg(train_yr), _arg(held_ur), _arg(held_yr))


def warm() -> float:
    """Compile (first use on a machine: ≈ 20 s) or load from numba's cache (≈ 0.3 s) every kernel, now rather
    than inside the first judgement; returns the seconds it took."""
    start = time.perf_counter()
    one = np.ones((1, 2, 2))
    ur, yr = np.ones((1, 3, 1, 1)), np.ones((1, 3, 1, 1))
    a, b, c, d, _, _, valid = fit_members(one, np.ones((1, 2)), ur, yr, 1, False)
    held_out_errors(a, b, c, d, valid, ur, yr, ur, yr)
    return time.perf_counter() - start
