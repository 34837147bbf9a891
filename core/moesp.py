"""PO-MOESP on raw data (Verhaegen 1994; Verhaegen & Verdult 2007, §9.6): the open-loop reference.

Consistent in open loop; in closed loop the noise correlates with ``u`` and the estimate is biased,
and the bias does not shrink with ``N`` — the failure the correlation method exists to avoid.

Steps: block Hankel ``U_p, U_f, Y_p, Y_f`` with ``s`` block rows each; LQ of
``[U_f; U_p; Y_p; Y_f]``; SVD of the ``Y_f`` block explained by the past instruments ``L42``;
``A, C`` by shift invariance; ``B, D, x0`` by least squares on the raw time series.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.signal

from servoid.core.model import Model
from servoid.core.signals import Signals
from servoid.core.subspace import select_order


#: Largest ``N·ln ρ(A)`` for which simulating the estimated ``A`` over the data stays finite and useful.
MAX_GROWTH_LOG = 25.0


def _data_hankel(x: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """``H[a, b] = x[a + b]`` (block rows of ``n_ch``), ``(rows·n_ch, cols)``."""
    idx = np.arange(rows)[:, None] + np.arange(cols)[None, :]
    return x[idx].transpose(0, 2, 1).reshape(rows * x.shape[1], cols)


def state_regressors(a: np.ndarray, c: np.ndarray, u: np.ndarray, with_d: bool) -> np.ndarray:
    """Regressor ``Φ`` of ``y(k) = C A^k x0 + Σ_{i<k} C A^{k−1−i} B u(i) [+ D u(k)]`` for
    ``θ = [x0; vec B; vec D]`` (column-major ``vec``), rows ordered (k, output).

    Each column is the output of ``(A, e_i, C)`` driven by an impulse (for ``x0``) or by ``u_j``
    (for ``B[i, j]``), run through ``scipy.signal.lfilter``.
    """
    n, n_y, n_u, n_s = a.shape[0], c.shape[0], u.shape[1], len(u)
    cols = n + n * n_u + (n_y * n_u if with_d else 0)
    phi = np.empty((n_s, n_y, cols))
    impulse = np.zeros(n_s + 1)
    impulse[0] = 1.0
    for i in range(n):
        num, den = scipy.signal.ss2tf(a, np.eye(n)[:, [i]], c, np.zeros((n_y, 1)))
        for o in range(n_y):
            phi[:, o, i] = scipy.signal.lfilter(num[o], den, impulse)[1:]
            for j in range(n_u):
                phi[:, o, n + j * n + i] = scipy.signal.lfilter(num[o], den, u[:, j])
    if with_d:
        phi[:, :, n + n * n_u:] = np.einsum("ku,yz->kyuz", u, np.eye(n_y)).reshape(n_s, n_y, n_u * n_y)
    return phi.reshape(n_s * n_y, cols)


def identify_moesp(signals: Signals, *, order: int | str = "auto", horizon: int = 10,
                   estimate_d: bool = False, max_order: int | None = None) -> Model:
    """PO-MOESP with ``horizon`` block rows past and future; see the module docstring."""
    u = signals.u - signals.u.mean(axis=0)
    y = signals.y - signals.y.mean(axis=0)
    s, n_u, n_y = horizon, u.shape[1], y.shape[1]
    cols = len(u) - 2 * s + 1
    if cols < 2 * s * (n_u + n_y):
        return Model.failed("insufficient_data", f"{len(u)} samples are too few for horizon {s}", ts=signals.ts,
                            n_u=n_u, n_y=n_y, method="moesp")
    def failed(message: str, sv=()) -> Model:
        return Model.failed("ill_conditioned", message, ts=signals.ts, n_u=n_u, n_y=n_y, method="moesp",
                            singular_values=sv)

    up, uf = _data_hankel(u, s, cols), _data_hankel(u[s:], s, cols)
    yp, yf = _data_hankel(y, s, cols), _data_hankel(y[s:], s, cols)
    stacked = np.vstack([uf, up, yp, yf]) / np.sqrt(cols)
    try:
        lower = np.linalg.qr(stacked.T, mode="r").T
        k1, k2 = s * n_u, s * n_u + s * (n_u + n_y)
        u_svd, sv, _ = np.linalg.svd(lower[k2:, k1:k2])
    except np.linalg.LinAlgError as exc:
        return failed(f"LQ/SVD of the data Hankel matrices failed ({exc})")
    n = select_order(sv, min(max_order or s - 1, s * n_y - 1)) if order == "auto" else int(order)
    gamma = u_svd[:, :n] * np.sqrt(sv[:n])
    c = gamma[:n_y]
    a = np.linalg.lstsq(gamma[:-n_y], gamma[n_y:], rcond=None)[0]
    # B, D come from simulating A over all N samples: an unstable estimate overflows there.
    radius = float(np.max(np.abs(np.linalg.eigvals(a))))
    if radius > 1 and len(u) * np.log(radius) > MAX_GROWTH_LOG:
        return failed(f"estimated A is unstable (spectral radius {radius:.5f}): the B/D regression over "
                      f"{len(u)} samples diverges", sv)
    phi = state_regressors(a, c, u, estimate_d)
    theta = np.linalg.lstsq(phi, y.reshape(-1), rcond=None)[0]
    b = theta[n:n + n * n_u].reshape(n_u, n).T
    d = theta[n + n * n_u:].reshape(n_u, n_y).T if estimate_d else np.zeros((n_y, n_u))
    if not (np.isfinite(b).all() and np.isfinite(d).all()):
        return failed("non-finite B/D estimate", sv)
    return Model(a, b, c, d, signals.ts, method="moesp", singular_values=sv,
                 order_selection="fixed" if order != "auto" else "auto: largest log gap",
                 info={"horizon": s})
