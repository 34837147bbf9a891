"""The rerun recording of a service run (rerun calls live only in servoid.service: here and in paper_viz).

One explicit :class:`rerun.RecordingStream` per run (never the global one). Entity paths per
actuator, under ``/<vehicle>/<actuator>/`` (design.md):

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

import os

os.environ.setdefault("CI", "1")  # rerun analytics off (ecosystem.md §4.4)
os.environ.setdefault("TELEMETRY_ENABLED", "false")

import logging  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import rerun as rr  # noqa: E402
import rerun.blueprint as rrb  # noqa: E402

from servoid.core.lti import pole_summary  # noqa: E402
from servoid.core.trust import frequency_grid_log  # noqa: E402
from servoid.core.wire import SampleBatch  # noqa: E402

from .pipeline import ModelUpdate  # noqa: E402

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


class RecordingError(OSError):
    """The recording cannot be written where asked."""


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
    unit = rrb.VisualBounds2D(x_range=[-1.15, 1.15], y_range=[-1.15, 1.15])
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
    angle = np.linspace(0.0, 2 * np.pi, 181)
    circle = np.column_stack([np.cos(angle), np.sin(angle)])
    axes = [np.array([[-1.1, 0.0], [1.1, 0.0]]), np.array([[0.0, -1.1], [0.0, 1.1]])]
    rec.log(model_path(vehicle, actuator, "poles/unit_circle"),
            rr.LineStrips2D([circle, *axes], colors=[(150, 150, 150)], radii=0.003), static=True)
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
    poles = model.poles()
    rec.log(model_path(v, a, "poles"), rr.Points2D(np.column_stack([poles.real, poles.imag]), radii=0.025,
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


#: Bode views: magnitude shown down to this many dB below the curve's peak; phase scaled so that 90°
#: span 20 view units (the 2-D view keeps its aspect: a decade is 20 units wide).
BODE_DEPTH_DB = 60.0
PHASE_SCALE = 20.0 / 90.0


def bode_grid(x_range: tuple[float, float], y_range: tuple[float, float], y_step: float, y_unit: str,
              y_scale: float = 1.0) -> tuple[list[np.ndarray], np.ndarray, list[str]]:
    """Grid lines and labels of a Bode plot in the view's coordinates (x = 20·log10 f, y = −value·scale: a
    2-D view's y axis points down): a vertical line per decade, a horizontal one every ``y_step``."""
    x0, x1 = x_range
    y0, y1 = y_range
    strips, points, labels = [], [], []
    for decade in range(math.floor(x0 / 20), math.ceil(x1 / 20) + 1):
        x = 20.0 * decade
        if x0 - 1e-9 <= x <= x1 + 1e-9:
            strips.append(np.array([[x, -y1 * y_scale], [x, -y0 * y_scale]]))
            points.append([x, -y0 * y_scale])
            labels.append(f"{10.0 ** decade:g} Hz")
    for k in range(math.ceil(y0 / y_step), math.floor(y1 / y_step) + 1):
        y = k * y_step
        strips.append(np.array([[x0, -y * y_scale], [x1, -y * y_scale]]))
        points.append([x0, -y * y_scale])
        labels.append(f"{y:g} {y_unit}")
    return strips, np.array(points, dtype=float).reshape(-1, 2), labels


def _log_bode(rec: rr.RecordingStream, v: str, a: str, model) -> None:
    freqs, mag, phase, band = bode_curves(model)
    x = 20 * np.log10(freqs)  # a decade spans as much as 20 dB: the curves keep their shape in a 2-D view
    colour = (40, 120, 230) if model.ok else (150, 150, 150)
    dim = tuple(int(0.45 * c + 0.55 * 255) for c in colour)
    siso = mag.shape[1:] == (1, 1)
    for i in range(mag.shape[1]):
        for j in range(mag.shape[2]):
            child = "" if siso else f"/y{i + 1}_u{j + 1}"
            for part, curve, lo_hi, step, unit, scale in (("magnitude_db", mag, (0, 1), 20.0, "dB", 1.0),
                                                          ("phase_deg", phase, (2, 3), 90.0, "°", PHASE_SCALE)):
                path = model_path(v, a, f"bode/{part}{child}")
                c = curve[:, i, j]
                finite = c[np.isfinite(c)]
                if part == "magnitude_db":  # from the peak down to BODE_DEPTH_DB below it (the roll-off is bias)
                    top = float(finite.max()) if finite.size else 0.0
                    y_range = (top - BODE_DEPTH_DB, top + 10.0)
                else:
                    y_range = (float(finite.min()) - 20.0, float(finite.max()) + 20.0) if finite.size else (-180, 0)

                def clip(values):
                    return -np.clip(values, *y_range) * scale

                strips, points, labels = bode_grid((float(x[0]), float(x[-1])), y_range, step, unit, scale)
                rec.log(f"{path}/grid", rr.LineStrips2D(strips, colors=[(70, 70, 70)], radii=0.15))
                rec.log(f"{path}/grid/labels", rr.Points2D(points, labels=labels, radii=0.0, colors=[(160, 160, 160)],
                                                          show_labels=True))
                rec.log(path, rr.LineStrips2D([np.column_stack([x, clip(c)])], colors=[colour], radii=0.6))
                if band is not None:
                    strips = [np.column_stack([x, clip(band[k][:, i, j])]) for k in lo_hi]
                    rec.log(f"{path}/band", rr.LineStrips2D(strips, colors=[dim], radii=0.4))
                else:
                    rec.log(f"{path}/band", rr.Clear(recursive=False))


# --- the recorder used by the service -------------------------------------------------------------
@dataclass(slots=True)
class _SignalBuffer:
    t_us: list = field(default_factory=list)
    rows: dict = field(default_factory=lambda: {name: [] for name in SIGNAL_NAMES})
    count: int = 0


def check_writable(path: Path) -> Path:
    """Fail early (and clearly) when ``path`` cannot be created: rerun's file sink fails later, in a thread."""
    path = Path(path)
    try:
        with open(path, "ab"):
            pass
    except OSError as exc:
        raise RecordingError(f"cannot write recording {path}: {exc.strerror or exc}") from None
    return path


def open_recording(*, rrd: Path | None, connect_url: str | None, recording_id: str) -> rr.RecordingStream:
    """A recording stream to a ``.rrd`` file and/or a viewer (``rerun+http://127.0.0.1:9876/proxy``)."""
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    sinks = []
    if rrd is not None:
        sinks.append(rr.FileSink(str(check_writable(rrd))))
    if connect_url is not None:
        sinks.append(rr.GrpcSink(connect_url))
    rec.set_sinks(*sinks)
    return rec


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
