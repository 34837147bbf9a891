"""The rerun recording of a service run (plot builders shared with the paper study: :mod:`servoid.edge.recording`).

One explicit :class:`rerun.RecordingStream` per run (never the global one). Entity paths per
actuator, under ``/<vehicle>/<actuator>/`` (docs/contracts.md):

=================================  ===================================================================
``signals/{r,u,y}``                 samples decimated for display (:func:`display_rows`; identification
                                    always uses every sample), ``send_columns`` per model update
``model/poles``                     z-plane poles (``Points2D``), with ``model/poles/unit_circle``
``model/bode/magnitude_db``         Bode curves (``LineStrips2D`` in a 2-D view, x = 20·log10 of the
``model/bode/phase_deg``            frequency [Hz], y = −dB / −degrees·2/9 since the view's y points down): the
                                    model, its 95 % band (``…/band``, two dimmer curves) and a labelled grid
                                    (``…/grid``: decades, 20 dB, 90°); MIMO: one child per pair ``y<i>_u<j>``
``model/singular_values``           all singular values of the order selection (``BarChart``)
``model/fit``                       held-out fit [%] of every model with matrices (``Scalars``)
``model/status``                    status and message of each identification (``TextLog``)
``params/<name>``                   dominant pole (slowest, largest ``|z|``): ``natural_frequency_hz``,
                                    ``damping``, ``time_constant_s``; and ``order`` (``Scalars``)
=================================  ===================================================================

Timeline ``vehicle_time`` (a duration) comes from the samples' own clock; a model is logged at its
window's end. Bode and pole views show the model at the time cursor (latest-at).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from servoid.core.lti import pole_summary
from servoid.core.trust import frequency_grid_log
from servoid.core.wire import SampleBatch
from servoid.edge.recording import (RecordingError, log_bode_part, log_unit_circle, open_recording, pole_points, rr,
                                    rrb, unit_circle_bounds)

from servoid.service.pipeline import ModelUpdate

__all__ = ["APPLICATION_ID", "TIMELINE", "Recorder", "RecordingError", "blueprint", "bode_curves", "display_rows",
           "log_model", "open_service_recording"]

log = logging.getLogger(__name__)

APPLICATION_ID = "servoid"
TIMELINE = "vehicle_time"
SIGNAL_NAMES = ("r", "u", "y")
SIGNAL_COLORS = {"r": (120, 120, 120), "u": (230, 90, 40), "y": (40, 120, 230)}
PARAMS = ("natural_frequency_hz", "damping", "time_constant_s", "order")
BODE_POINTS = 200
#: Display points kept per stream before a send is forced (bounds memory between model updates).
MAX_BUFFERED_ROWS = 20_000
#: Beyond this many actuators the layout is re-sent only at the end of the run (sending one for
#: 200 actuators takes ~0.7 s, a stall the identification must not see).
LIVE_BLUEPRINT_MAX = 16
#: Actuators whose every model gets the Bode plot and singular values (see :meth:`Recorder.on_model`).
DETAIL_STREAMS = 16


def base_path(vehicle: str, actuator: str) -> str:
    return f"/{vehicle}/{actuator}"


def signal_path(vehicle: str, actuator: str, name: str) -> str:
    return f"{base_path(vehicle, actuator)}/signals/{name}"


def model_path(vehicle: str, actuator: str, part: str) -> str:
    """``part``: ``poles``, ``bode/magnitude_db``, ``bode/phase_deg``, ``singular_values``, ``fit``, ``status``."""
    return f"{base_path(vehicle, actuator)}/model/{part}"


def param_path(vehicle: str, actuator: str, name: str) -> str:
    return f"{base_path(vehicle, actuator)}/params/{name}"


# --- layout ---------------------------------------------------------------------------------------
def actuator_layout(vehicle: str, actuator: str) -> rrb.Container:
    """One tab: signals and parameter trends on top, poles, Bode and singular values below."""
    params = [rrb.TimeSeriesView(origin=param_path(vehicle, actuator, p), name=p) for p in PARAMS[:3]]
    unit = unit_circle_bounds()
    return rrb.Vertical(
        rrb.Horizontal(
            rrb.TimeSeriesView(origin=f"{base_path(vehicle, actuator)}/signals", name="signals r, u, y"),
            rrb.Vertical(*params, name="dominant pole"),
            rrb.TimeSeriesView(origin=model_path(vehicle, actuator, "fit"), name="held-out fit [%]"),
            column_shares=[3, 2, 1],
        ),
        rrb.Horizontal(
            rrb.Spatial2DView(origin=model_path(vehicle, actuator, "poles"), name="poles (z-plane)",
                              visual_bounds=unit),
            rrb.Spatial2DView(origin=model_path(vehicle, actuator, "bode/magnitude_db"),
                              name="|G| [dB] vs 20·log10 f (0 = 1 Hz, 20 = 10 Hz), 95 % band"),
            rrb.Spatial2DView(origin=model_path(vehicle, actuator, "bode/phase_deg"),
                              name="phase [deg] vs 20·log10 f (0 = 1 Hz, 20 = 10 Hz), 95 % band"),
            rrb.BarChartView(origin=model_path(vehicle, actuator, "singular_values"), name="singular values"),
        ),
        name=f"{vehicle}/{actuator}",
    )


def blueprint(streams: list[tuple[str, str]]) -> rrb.Blueprint:
    """The default layout: one tab per actuator (auto layout while none is known)."""
    if not streams:
        return rrb.Blueprint(auto_views=True)
    # "Following": a finished recording opens on its latest models, a live one follows them.
    return rrb.Blueprint(rrb.Tabs(*(actuator_layout(v, a) for v, a in streams)),
                         rrb.TimePanel(timeline=TIMELINE, play_state="following"), collapse_panels=False)


# --- pure logging functions ---------------------------------------------------------------------
def display_rows(t_us: np.ndarray, rate_hz: float, display_hz: float) -> np.ndarray:
    """Indices of the samples kept for display: the first of each ``1/display_hz`` period.

    Depends on the clock only (not on batch boundaries), so consecutive batches decimate as one.
    """
    if display_hz >= rate_hz:
        return np.arange(len(t_us))
    period = 1e6 / display_hz
    t = t_us.astype(np.float64)
    return np.flatnonzero(np.floor(t / period) != np.floor((t - 1e6 / rate_hz) / period))


def log_stream_styles(rec: rr.RecordingStream, vehicle: str, actuator: str, channels: dict[str, int]) -> None:
    """Static parts of one actuator: series names and colours, the unit circle."""
    for name in SIGNAL_NAMES:
        k = channels[name]
        names = [name] if k == 1 else [f"{name}{i + 1}" for i in range(k)]
        rec.log(signal_path(vehicle, actuator, name),
                rr.SeriesLines(names=names, colors=[SIGNAL_COLORS[name]] * k, widths=[1.0] * k), static=True)
    log_unit_circle(rec, model_path(vehicle, actuator, "poles/unit_circle"))
    rec.log(model_path(vehicle, actuator, "fit"), rr.SeriesLines(names="held-out fit [%]"), static=True)


def log_signals(rec: rr.RecordingStream, vehicle: str, actuator: str, t_us: np.ndarray,
                columns: dict[str, np.ndarray]) -> None:
    """``columns[name] (n, k)`` over ``t_us (n,)`` [µs of vehicle time] as ``signals/<name>``."""
    if len(t_us) == 0:
        return
    index = [rr.TimeColumn(TIMELINE, duration=t_us.astype(np.float64) / 1e6)]
    for name, values in columns.items():
        rec.send_columns(signal_path(vehicle, actuator, name), indexes=index,
                         columns=rr.Scalars.columns(scalars=values))


def dominant_pole(update: ModelUpdate):
    """The slowest pole (largest ``|z|``) as a :class:`~servoid.core.lti.PoleSummary`, or ``None``."""
    if not update.model.ok or update.model.order == 0:
        return None
    return max(pole_summary(update.model), key=lambda p: abs(p.z))


def bode_curves(model) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple | None]:
    """``(freqs [Hz], magnitude [dB], phase [deg], band)`` of a model, each ``(F, n_y, n_u)``; ``band`` is
    ``(mag_lo, mag_hi, phase_lo, phase_hi)`` when the model carries one (its log grid is used then)."""
    unc = model.uncertainty
    freqs = unc.freq_hz if unc is not None else frequency_grid_log(model.ts, BODE_POINTS)
    g = model.frequency_response(freqs)
    tiny = np.finfo(float).tiny
    mag = 20 * np.log10(np.maximum(np.abs(g), tiny))
    phase = np.degrees(np.unwrap(np.angle(g), axis=0))
    if unc is None:
        return freqs, mag, phase, None
    shift = phase - unc.phase_deg  # the band's phase follows the unwrapped curve
    return freqs, mag, phase, (unc.mag_db_lo, unc.mag_db_hi, unc.phase_deg_lo + shift, unc.phase_deg_hi + shift)


def log_model(rec: rr.RecordingStream, update: ModelUpdate, *, detail: bool = True) -> None:
    """Status, poles, fit and dominant-pole parameters at the window end; with ``detail`` also the
    Bode plot and the singular values (bar charts cost ~0.6 ms each to log)."""
    v, a, model = update.vehicle, update.actuator, update.model
    rec.set_time(TIMELINE, duration=update.window.end)
    level = "INFO" if model.ok else "WARN"
    text = f"{model.status}: order {model.order}, {update.window.samples} samples"
    rec.log(model_path(v, a, "status"), rr.TextLog(text + (f" — {model.message}" if model.message else ""),
                                                   level=level))
    if detail and len(model.singular_values):
        rec.log(model_path(v, a, "singular_values"), rr.BarChart(model.singular_values))
    if model.order == 0:
        rec.log(model_path(v, a, "poles"), rr.Points2D(np.zeros((0, 2))))
        return
    rec.log(model_path(v, a, "poles"), rr.Points2D(pole_points(model.poles()), radii=0.025,
                                                   colors=[(230, 60, 60) if model.ok else (150, 150, 150)]))
    if detail:
        _log_bode(rec, v, a, model)
    fit = model.fit.get("holdout_fit_pct", model.fit.get("correlation_fit_pct"))
    if fit is not None and np.isfinite(fit):
        rec.log(model_path(v, a, "fit"), rr.Scalars(max(fit, -100.0)))  # a garbage fold must not flatten the plot
    if not model.ok:
        return
    rec.log(param_path(v, a, "order"), rr.Scalars(float(model.order)))
    pole = dominant_pole(update)
    if pole is not None:
        for name in PARAMS[:3]:
            value = getattr(pole, name)
            if np.isfinite(value):
                rec.log(param_path(v, a, name), rr.Scalars(value))


def _log_bode(rec: rr.RecordingStream, v: str, a: str, model) -> None:
    freqs, mag, phase, band = bode_curves(model)
    colour = (40, 120, 230) if model.ok else (150, 150, 150)
    siso = mag.shape[1:] == (1, 1)
    for i in range(mag.shape[1]):
        for j in range(mag.shape[2]):
            child = "" if siso else f"/y{i + 1}_u{j + 1}"
            for part, curve, edges in (("magnitude", mag, (0, 1)), ("phase", phase, (2, 3))):
                path = model_path(v, a, f"bode/{part}_{'db' if part == 'magnitude' else 'deg'}{child}")
                lo_hi = None if band is None else tuple(band[k][:, i, j] for k in edges)
                log_bode_part(rec, path, freqs, curve[:, i, j], part=part, band=lo_hi, colour=colour)


# --- the recorder used by the service -------------------------------------------------------------
@dataclass(slots=True)
class _SignalBuffer:
    t_us: list = field(default_factory=list)
    rows: dict = field(default_factory=lambda: {name: [] for name in SIGNAL_NAMES})
    count: int = 0


def open_service_recording(*, rrd: Path | None, connect_url: str | None, recording_id: str) -> rr.RecordingStream:
    """The service run's recording stream, to a ``.rrd`` file and/or a viewer."""
    return open_recording(APPLICATION_ID, recording_id, rrd=rrd, connect_url=connect_url)


class Recorder:
    """Buffers decimated signals per actuator and logs them with each model update.

    Parameters
    ----------
    rec : the run's recording stream.
    display_hz : display rate of ``signals/*``.
    blueprint_period_s : least host time between layout re-sends when new actuators appear (up to
        :data:`LIVE_BLUEPRINT_MAX` actuators; the final layout is always sent by :meth:`close`).
    streams : actuators known in advance (their tabs exist from the start).
    """

    def __init__(self, rec: rr.RecordingStream, *, display_hz: float = 100.0, blueprint_period_s: float = 2.0,
                 streams: list[tuple[str, str]] = ()):
        self.rec, self.display_hz, self.blueprint_period_s = rec, float(display_hz), float(blueprint_period_s)
        self._buffers: dict[tuple[str, str], _SignalBuffer] = {}
        self._models: dict[tuple[str, str], int] = {}
        self._streams: list[tuple[str, str]] = list(streams)
        self._blueprint_dirty = True
        self._blueprint_sent = 0.0
        self.send_blueprint()

    def on_batch(self, batch: SampleBatch) -> None:
        key = (batch.vehicle, batch.actuator)
        buf = self._buffers.get(key)
        if buf is None:
            buf = self._buffers[key] = _SignalBuffer()
            log_stream_styles(self.rec, *key, {"r": batch.r.shape[1], "u": batch.u.shape[1], "y": batch.y.shape[1]})
            if key not in self._streams:
                self._streams.append(key)
                self._blueprint_dirty = True
        keep = display_rows(batch.t_us, batch.rate_hz, self.display_hz)
        if len(keep):
            buf.t_us.append(batch.t_us[keep])
            for name in SIGNAL_NAMES:
                buf.rows[name].append(getattr(batch, name)[keep])
            buf.count += len(keep)
        if buf.count >= MAX_BUFFERED_ROWS:
            self._flush_signals(key)
        self.maybe_send_blueprint()

    def on_model(self, update: ModelUpdate) -> None:
        key = (update.vehicle, update.actuator)
        self._flush_signals(key)
        count = self._models[key] = self._models.get(key, 0) + 1
        # Full detail for every model of up to DETAIL_STREAMS actuators; beyond, every k-th model
        # of each, so that recording costs about the same per update period whatever the fleet.
        stride = max(1, math.ceil(len(self._streams) / DETAIL_STREAMS))
        log_model(self.rec, update, detail=(count - 1) % stride == 0)

    def maybe_send_blueprint(self, *, force: bool = False) -> None:
        if not self._blueprint_dirty:
            return
        due = time.monotonic() - self._blueprint_sent >= self.blueprint_period_s
        if force or (due and len(self._streams) <= LIVE_BLUEPRINT_MAX):
            self.send_blueprint()

    def send_blueprint(self) -> None:
        self.rec.send_blueprint(blueprint(sorted(self._streams)), make_active=True, make_default=True)
        self._blueprint_dirty = False
        self._blueprint_sent = time.monotonic()

    def _flush_signals(self, key: tuple[str, str]) -> None:
        buf = self._buffers.get(key)
        if buf is None or not buf.count:
            return
        log_signals(self.rec, *key, np.concatenate(buf.t_us),
                    {name: np.vstack(buf.rows[name]) for name in SIGNAL_NAMES})
        self._buffers[key] = _SignalBuffer()

    def close(self, timeout_s: float = 10.0) -> None:
        """Send what is buffered, the final blueprint, and flush the sinks."""
        for key in list(self._buffers):
            self._flush_signals(key)
        self.maybe_send_blueprint(force=True)
        self.rec.flush(timeout_sec=timeout_s)
        self.rec.disconnect()
