"""The rerun recording of the paper's Monte Carlo study (``servoid paper montecarlo``).

Drawn with the service's plot builders (:mod:`servoid.edge.recording`): the same Bode plot (log
frequency, labelled grid) and pole map. One explicit recording stream. Entities::

    /truth/bode/magnitude_db/<pair>     |G| [dB] of the true model (static), with the grid
    /truth/poles                        true z-plane poles (static), with /truth/poles/unit_circle
    /<method>/bode/magnitude_db/<pair>  the estimate of run k at time ``run = k``
    /<method>/poles                     all runs' poles together (static) ...
    /<method>/poles/run                 ... and run k's at ``run = k``
    /<method>/fr_error                  relative frequency-response error per run (Scalars)
    /<method>/pole_error                pole error per run (Scalars)

``<pair>`` is ``y<i>_u<j>``, 1-based as in the service's recording. Timeline ``run`` is a sequence
(the seed index). The blueprint has one tab per method: its Bode estimate over the truth, its poles
over the true ones (zoomed on them), its errors per run.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from servoid.edge.recording import (bode_range, log_bode_part, log_unit_circle, open_recording, pole_points, rr, rrb,
                                    unit_circle_bounds)

APPLICATION_ID = "servoid-paper"
ui_points = rr.components.Radius.ui_points  # marker sizes that stay the same whatever the zoom
TIMELINE = "run"
TRUTH_COLOUR = (220, 30, 30)
_TINY = 1e-300


def _db(x: np.ndarray) -> np.ndarray:
    return 20.0 * np.log10(np.maximum(np.asarray(x, float), _TINY))


def _pole_bounds(truth_poles) -> rrb.VisualBounds2D:
    """The z-plane around the true poles (a fast-sampled plant's poles all sit near ``z = 1``)."""
    pts = pole_points(truth_poles)
    if not len(pts):
        return unit_circle_bounds()
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    half = max(float((hi - lo).max()) * 0.8, 0.02)
    mid = (lo + hi) / 2
    return rrb.VisualBounds2D(x_range=[mid[0] - half, mid[0] + half], y_range=[mid[1] - half, mid[1] + half])


def _blueprint(methods: list[str], pairs: list[str], pole_bounds: rrb.VisualBounds2D) -> rrb.Blueprint:
    tabs = []
    for m in methods:
        bode = [rrb.Spatial2DView(origin="/", name=f"{m}: |G| [dB] vs 20·log10 f, {p} (red: truth)",
                                  contents=[f"/truth/bode/magnitude_db/{p}/**", f"/{m}/bode/magnitude_db/{p}/**"])
                for p in pairs]
        poles = rrb.Spatial2DView(origin="/", name=f"{m}: poles (red: truth)", visual_bounds=pole_bounds,
                                  contents=["/truth/poles/**", f"/{m}/poles/**"])
        errors = rrb.Vertical(rrb.TimeSeriesView(origin=f"/{m}/fr_error", name="frequency-response error"),
                              rrb.TimeSeriesView(origin=f"/{m}/pole_error", name="pole error"))
        tabs.append(rrb.Horizontal(rrb.Grid(*bode, grid_columns=min(2, len(bode))), poles, errors,
                                   column_shares=[3, 2, 1.2], name=m))
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(timeline=TIMELINE, state="collapsed"))


def write_montecarlo_recording(path: str | Path, *, freqs_hz: np.ndarray, truth_amplitude: np.ndarray,
                               truth_poles: np.ndarray, amplitudes: dict[str, np.ndarray],
                               poles: dict[str, np.ndarray], fr_error: dict[str, np.ndarray],
                               pole_error: dict[str, np.ndarray]) -> Path:
    """Write the recording to ``path`` (``.rrd``) and return it.

    truth_amplitude : (n_freq, n_y, n_u) ``|G|``; amplitudes[m] : (runs, n_freq, n_y, n_u) (NaN rows
    for failed runs are skipped); poles[m] : (runs, order) complex; fr_error[m], pole_error[m] : (runs,).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = open_recording(APPLICATION_ID, f"paper-montecarlo-{path.stem}", rrd=path)
    freqs = np.asarray(freqs_hz, float)
    _, n_y, n_u = truth_amplitude.shape
    pairs = {(i, j): f"y{i + 1}_u{j + 1}" for i in range(n_y) for j in range(n_u)}  # 1-based, as in the service
    rec.send_blueprint(_blueprint(list(amplitudes), list(pairs.values()), _pole_bounds(truth_poles)),
                       make_active=True, make_default=True)
    ranges = {}
    for (i, j), name in pairs.items():
        truth_db = _db(truth_amplitude[:, i, j])
        ranges[i, j] = bode_range("magnitude", truth_db)
        log_bode_part(rec, f"/truth/bode/magnitude_db/{name}", freqs, truth_db, part="magnitude",
                      colour=TRUTH_COLOUR, y_range=ranges[i, j], static=True)
    log_unit_circle(rec, "/truth/poles/unit_circle")
    rec.log("/truth/poles", rr.Points2D(pole_points(truth_poles), colors=[TRUTH_COLOUR], radii=ui_points(6.0)),
            static=True)
    for m, amp in amplitudes.items():
        rec.log(f"/{m}/poles", rr.Points2D(pole_points(poles[m]), radii=ui_points(2.5)),
                static=True)
        for k in range(amp.shape[0]):
            rec.set_time(TIMELINE, sequence=k)
            if np.isfinite(fr_error[m][k]):
                rec.log(f"/{m}/fr_error", rr.Scalars(float(fr_error[m][k])))
                rec.log(f"/{m}/pole_error", rr.Scalars(float(pole_error[m][k])))
            if not np.isfinite(amp[k]).all():
                continue
            for (i, j), name in pairs.items():
                log_bode_part(rec, f"/{m}/bode/magnitude_db/{name}", freqs, _db(amp[k, :, i, j]), part="magnitude",
                              y_range=ranges[i, j], grid=False)
            rec.log(f"/{m}/poles/run", rr.Points2D(pole_points(poles[m][k]), colors=[(255, 220, 60)],
                                                            radii=ui_points(4.0)))
    rec.flush()
    rec.disconnect()
    return path
