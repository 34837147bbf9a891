"""``identify(signals, order=…, method=…)``: the one entry point over all methods."""

from __future__ import annotations

import numpy as np

from servoid.core.correlation import Correlations, correlations
from servoid.core.errors import DataShapeError
from servoid.core.model import Model
from servoid.core.moesp import identify_moesp
from servoid.core.pbsid import identify_pbsid
from servoid.core.signals import Signals
from servoid.core.simpca import identify_simpca
from servoid.core.sopim import identify_sopim
from servoid.core.sliding import window_sums
from servoid.core.subspace import MIN_SAMPLES_PER_LAG, CorrConfig, correlation_regressors, identify_correlations
from servoid.core.trust import DEFAULT_TRUST, TrustConfig, identify_window, lag_window

METHODS = ("corr", "moesp", "sopim", "simpca", "pbsid")


#: Blocks a record is cut into for the block resampling (merged into 8–20 groups, :mod:`.trust`).
BLOCKS = 40


def identify(signals: Signals, order: int | str = "auto", method: str = "corr", *, horizon: int | None = None,
             columns: int | None = None, tau0: int | None = None, estimate_d: bool = False,
             max_order: int | None = None, trust: TrustConfig | None = DEFAULT_TRUST, blocks: int = BLOCKS,
             template: str | None = None, fixed_params: dict[str, float] | None = None) -> Model:
    """Identify the plant between ``signals.u`` and ``signals.y``.

    Parameters
    ----------
    signals : closed-loop data; ``r`` is the exogenous excitation.
    order : model order, or ``"auto"`` (all singular values are reported either way).
    method : ``"corr"`` (closed-loop correlation method, default), ``"moesp"`` (open-loop PO-MOESP),
        or the closed-loop baselines ``"sopim"``, ``"simpca"`` (instruments: past I/O and the
        excitation ``r``; :mod:`.sopim`, :mod:`.simpca`) and ``"pbsid"`` (PBSID-opt, :mod:`.pbsid`).
    horizon : ``f``, Hankel block rows (``i`` in the paper); ``None`` (``corr``): chosen from the data
        with the order; for ``sopim``/``simpca`` (default 10) the future and the past block rows
        (``p = f``), for ``pbsid`` the future window with VARX order ``p = 4 f``.
    columns, tau0 : Hankel block columns ``j`` and first lag (default ``−horizon``); ``corr`` with
        ``trust=None`` only.
    trust : ``corr``: judge the data, choose the structure by held-out prediction, bound the model
        (:func:`servoid.core.trust.identify_window`; the default); ``None``: one plain fit at
        ``horizon`` (default 10) with the order from the singular-value gap.
    blocks : ``corr`` with ``trust``: blocks the record is cut into for the resampling.
    template, fixed_params : ``corr`` with ``trust``: a physical template (or ``"auto"``) fitted to the model,
        its parameters with intervals in ``model.physical``; ``fixed_params`` are known parameters
        (docs/physical.md).
    estimate_d : estimate the feedthrough ``D`` (default: ``D = 0``; ``pbsid`` is consistent in
        closed loop only with ``D = 0``).
    max_order : upper bound of the ``"auto"`` order search (and, for the baselines, of the number of
        states kept before reduction to a fixed ``order``).

    Returns
    -------
    Model — check ``model.status``: only ``ok`` is to be used; weak data give another status with a
    ``message`` instead of raising (:data:`servoid.core.model.STATUSES`).

    Raises
    ------
    DataShapeError — malformed options.
    """
    if not isinstance(signals, Signals):
        raise DataShapeError(f"signals must be a servoid.core.Signals, got {type(signals).__name__}")
    if method == "corr" and trust is not None:
        if columns is not None or tau0 is not None or max_order is not None:
            raise DataShapeError("columns, tau0 and max_order apply to the plain fit (trust=None) only")
        n_r, n_u, n_y = signals.r.shape[1], signals.u.shape[1], signals.y.shape[1]
        lo, hi = lag_window(n_r, n_u, n_y, horizon, trust)
        if signals.n_samples < 2:
            return Model.failed("insufficient_data", f"{signals.n_samples} sample(s)", ts=signals.ts, n_u=n_u,
                                n_y=n_y, method="corr")
        window = window_sums(signals, lo, hi, blocks=min(blocks, signals.n_samples))
        return identify_window(window, order=order, horizon=horizon, estimate_d=estimate_d, config=trust,
                               template=template, fixed_params=fixed_params)
    if template is not None:
        raise DataShapeError("a template is fitted by the trusted correlation method only (method='corr', trust on)")
    horizon = 10 if horizon is None else horizon
    if method == "moesp":
        return identify_moesp(signals, order=order, horizon=horizon, estimate_d=estimate_d, max_order=max_order)
    if method == "sopim":
        return identify_sopim(signals, order=order, horizon=horizon, estimate_d=estimate_d, max_order=max_order)
    if method == "simpca":
        return identify_simpca(signals, order=order, horizon=horizon, estimate_d=estimate_d, max_order=max_order)
    if method == "pbsid":
        return identify_pbsid(signals, order=order, horizon=horizon, estimate_d=estimate_d, max_order=max_order)
    if method != "corr":
        raise DataShapeError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    config = CorrConfig(horizon=horizon, columns=columns, tau0=tau0, order=order, max_order=max_order,
                        estimate_d=estimate_d)
    n_r, n_u, n_y = signals.r.shape[1], signals.u.shape[1], signals.y.shape[1]
    tau0_, tau1_ = config.lag_window(n_r, n_u, n_y)
    needed = MIN_SAMPLES_PER_LAG * (tau1_ - tau0_ + 1)
    if signals.n_samples < needed:
        return Model.failed("insufficient_data",
                            f"{signals.n_samples} samples are too few for the lag window [{tau0_}, {tau1_}]: "
                            f"need at least {needed}", ts=signals.ts, n_u=n_u, n_y=n_y, method="corr")
    return identify_correlations(correlations(signals, tau0_, tau1_), config)


def correlation_fit(model: Model, data: Signals | Correlations) -> float:
    """Correlation fit [%] of ``model`` on (held-out) ``data``: ``100 (1 − ‖R_yr − R̂_yr‖ / ‖R_yr‖)``.

    ``R̂_yr`` is the model's response to the data's ``R_ur`` over the model's lag window, with the
    correlation initial state ``R_xr(τ0)`` fitted by least squares (it depends on the data).
    """
    if model.order == 0:
        raise DataShapeError(f"model status is {model.status!r} and it has no matrices, nothing to validate")
    tau0 = int(model.info.get("tau0", -10))
    tau1 = int(model.info.get("tau1", tau0 + 40))
    corr = data if isinstance(data, Correlations) else correlations(data, tau0, tau1)
    corr = corr.at(tau0, tau1)
    phi = correlation_regressors(model.a, model.c, corr.r_ur)
    n_lags, n_u, n_r = corr.r_ur.shape
    # Known part: response to R_ur from zero correlation state, plus D R_ur.
    forced = np.zeros_like(corr.r_yr)
    g = np.zeros((model.order, n_r))
    for i in range(n_lags):
        forced[i] = model.c @ g + model.d @ corr.r_ur[i]
        g = model.a @ g + model.b @ corr.r_ur[i]
    target = corr.r_yr.transpose(0, 2, 1).reshape(-1)
    rest = target - forced.transpose(0, 2, 1).reshape(-1)
    x0 = np.linalg.lstsq(phi, rest, rcond=None)[0]
    residual = rest - phi @ x0
    return float(100.0 * (1.0 - np.linalg.norm(residual) / np.linalg.norm(target)))
