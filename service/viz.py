"""The rerun recording of a service run (plot builders shared with the paper study: :mod:`servoid.edge.recording`).

One explicit :class:`rerun.RecordingStream` per run (never the global one). Entity paths per
actuator, under ``/<vehicle>/<actuator>/`` (docs/contracts.md):

=================================  ===================================================================
``signals/{r,u,y}``                 samples decimated for display (:func:`display_rows`; identification
                                    always uses every sample), ``send_columns`` per model update
``model/poles``                     z-plane poles (``Points2D``), ``…/spread`` their ±2σ ellipses,
                                    ``…/unit_circle``, ``…/truth`` the true poles when known
``model/bode/magnitude_db``         Bode curves (``LineStrips2D`` in a 2-D view, x = 20·log10 of the
``model/bode/phase_deg``            frequency [Hz], y = −dB / −degrees·2/9 since the view's y points down): the
                                    model, its 95 % band (``…/band``), a labelled grid (``…/grid``) and the
                                    true response (``…/truth``) when known; MIMO: one child per pair ``y<i>_u<j>``
``model/singular_values``           singular values in dB below the largest, the chosen order marked
``model/fit``                       held-out fit [%] of every model with matrices (``Scalars``)
``model/status``                    status and message of each identification (``TextLog``)
``model/physical``                  the template fit of each model: template, status, parameters with their
                                    95 % intervals or why not to use them (``TextLog``; with a template only)
``params/bandwidth_hz``             −3 dB bandwidth [Hz] and phase delay at the bandwidth [ms] of each ``ok``
``params/phase_delay_ms``           model (``Model.characteristics``; MIMO: one child per diagonal pair
                                    ``y<i>_u<i>``), each with ``…/band`` = its 95 % interval ``[lo, hi]``
``params/<parameter>``              each parameter of the model's physical template (``gain``, ``tau``,
                                    ``delay``, …) with ``…/band``; seconds as ms; grey when the template's
                                    status is not ``ok`` (the interval is then not to be trusted either)
``params/order``                    the order of each ``ok`` model (``Scalars``)
``params/natural_frequency_hz``,    the dominant pole (:func:`dominant_pole`), kept for the tools that read
``params/damping``,                 it; not in the layout (an integrator's pole says little: the bandwidth
``params/time_constant_s``          and the template's parameters replace it there)
=================================  ===================================================================

Timelines: ``vehicle_time`` (a duration) from the samples' own clock. A stream whose clock is an
epoch clock (DroneCAN samples are stamped with the host's UNIX time) is re-based to its first sample
on ``vehicle_time``, so that every actuator of a run shares one ruler, and is also logged on
``wall_time`` (a timestamp). A model is logged at its window's end; the views show the model at the
time cursor, and the layout opens on the latest models.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from servoid.core.lti import PoleSummary, pole_spreads, pole_summary
from servoid.core.model import Estimate, Model
from servoid.core.trust import frequency_grid_log
from servoid.core.wire import SampleBatch
from servoid.edge.recording import (RecordingError, log_bode_part, log_pole_spreads, log_singular_values,
                                    log_unit_circle, open_recording, pole_points, recording_sinks, rr, rrb,
                                    segment_path, unit_circle_bounds)

from servoid.service.pipeline import ModelUpdate

__all__ = ["APPLICATION_ID", "TIMELINE", "WALL_TIMELINE", "ParamView", "Recorder", "RecordingError",
           "RecordingFile", "blueprint",
           "bode_curves", "display_rows", "dominant_pole", "log_model", "open_service_recording", "param_views"]

log = logging.getLogger(__name__)

APPLICATION_ID = "servoid"
TIMELINE = "vehicle_time"
WALL_TIMELINE = "wall_time"
SIGNAL_NAMES = ("r", "u", "y")
SIGNAL_TITLES = {"r": "r: exogenous excitation / setpoint", "u": "u: plant input (command)",
                 "y": "y: plant output (measured)"}
SIGNAL_COLORS = {"r": (120, 120, 120), "u": (230, 90, 40), "y": (40, 120, 230)}
#: The dominant pole's parameters (logged for compatibility, not in the layout) and the order.
PARAMS = ("natural_frequency_hz", "damping", "time_constant_s", "order")
#: What every model with matrices means in time (``Model.characteristics``): entity name → (field, unit shown, scale).
CHARACTERISTICS = {"bandwidth_hz": ("bandwidth_hz", "Hz", 1.0), "phase_delay_ms": ("phase_delay_s", "ms", 1e3)}
PARAM_TITLES = {"bandwidth_hz": "bandwidth (−3 dB) [Hz]", "phase_delay_ms": "phase delay at the bandwidth [ms]",
                "order": "model order"}
MODEL_COLOUR, REJECTED_COLOUR, TRUTH_COLOUR = (40, 120, 230), (150, 150, 150), (230, 60, 60)
#: Colours of the diagonal pairs of a MIMO model's characteristics (the first is the SISO colour).
PAIR_COLOURS = (MODEL_COLOUR, (230, 140, 40), (60, 170, 90), (170, 90, 200))
#: Alpha of an interval's two edges: the band never outshines its value.
BAND_ALPHA = 90
BODE_POINTS = 200
#: Stamps beyond ten years [µs] are an epoch clock (UNIX time), not time since the vehicle booted.
EPOCH_CLOCK_US = int(10 * 365.25 * 86400 * 1e6)
#: Display points kept per stream before a send is forced (bounds memory between model updates).
MAX_BUFFERED_ROWS = 20_000
#: Beyond this many actuators the layout is re-sent only at the end of the run (sending one for
#: 200 actuators takes ~0.7 s, a stall the identification must not see).
LIVE_BLUEPRINT_MAX = 16
#: Actuators whose every model is recorded (beyond, every k-th of each: :meth:`Recorder.on_model`).
DETAIL_STREAMS = 16
#: The service's recording files have no footer: rerun's file sink would keep an index entry per chunk in memory
#: until the file is closed, and a run may last for days (docs/resources.md, "A recording's memory").
FOOTER = False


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
@dataclass(frozen=True, slots=True)
class ParamView:
    """One plot of a physical template's parameter: ``name`` (the entity ``params/<name>``) and its title."""

    name: str
    title: str


def _shown_unit(unit: str) -> tuple[str, float]:
    """The unit a parameter is plotted in, and the factor from its own: seconds as ms."""
    return ("ms", 1e3) if unit == "s" else (unit or "-", 1.0)


def param_views(model: Model) -> tuple[ParamView, ...]:
    """The plots a model's physical block asks for: its free parameters (fixed ones are constants), titled
    with name, unit and template, e.g. ``tau [ms] (integrator-lag)``."""
    ph = model.physical
    if ph is None:
        return ()
    return tuple(ParamView(name, f"{name} [{_shown_unit(est.unit)[0]}] ({ph.template})")
                 for name, est in ph.params.items() if name not in ph.fixed and name not in RESERVED_PARAMS)


def actuator_layout(vehicle: str, actuator: str, physical: tuple[ParamView, ...] = ()) -> rrb.Container:
    """One tab: Bode and poles on top; signals, bandwidth and phase delay, the physical template's
    parameters (when the models have them) and the fit in the middle; singular values, the status log
    (and the template's) below. Every plot names its quantity and unit."""
    hidden = rrb.PlotLegend(visible=False)

    def series(path: str, title: str, legend=hidden) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin=path, name=title, plot_legend=legend)

    signals = [series(signal_path(vehicle, actuator, s), SIGNAL_TITLES[s], rrb.PlotLegend(visible=True))
               for s in SIGNAL_NAMES]
    meaning = [series(param_path(vehicle, actuator, p), PARAM_TITLES[p]) for p in CHARACTERISTICS]
    template = [series(param_path(vehicle, actuator, v.name), v.title) for v in physical]
    middle = [rrb.Vertical(*signals), rrb.Vertical(*meaning)] + ([rrb.Vertical(*template)] if template else [])
    middle.append(rrb.Vertical(series(model_path(vehicle, actuator, "fit"), "held-out fit [%]"),
                               series(param_path(vehicle, actuator, "order"), PARAM_TITLES["order"])))
    logs = [rrb.TextLogView(origin=model_path(vehicle, actuator, "status"), name="status of each identification")]
    if physical:
        logs.append(rrb.TextLogView(origin=model_path(vehicle, actuator, "physical"),
                                    name="physical template of each model (only ok: use)"))
    return rrb.Vertical(
        rrb.Horizontal(
            rrb.Spatial2DView(origin=model_path(vehicle, actuator, "bode/magnitude_db"),
                              name="Bode |G| [dB] over log f, 95 % band (red: truth)"),
            rrb.Spatial2DView(origin=model_path(vehicle, actuator, "bode/phase_deg"),
                              name="Bode phase [deg] over log f, 95 % band (red: truth)"),
            rrb.Spatial2DView(origin=model_path(vehicle, actuator, "poles"), name="poles, z-plane (±2σ; red: truth)",
                              visual_bounds=unit_circle_bounds()),
            column_shares=[2, 2, 1.4],
        ),
        rrb.Horizontal(*middle, column_shares=[3, 1.6] + ([1.6] if template else []) + [1.3]),
        rrb.Horizontal(
            rrb.Spatial2DView(origin=model_path(vehicle, actuator, "singular_values"),
                              name="singular values [dB below the largest], chosen order in red"),
            *logs,
            column_shares=[1, 2] if not physical else [1, 1.5, 1.5],
        ),
        row_shares=[3, 3, 1.6],
        name=f"{vehicle}/{actuator}",
    )


def blueprint(streams: list[tuple[str, str]],
              physical: dict[tuple[str, str], tuple[ParamView, ...]] | None = None) -> rrb.Blueprint:
    """The default layout: one tab per actuator (auto layout while none is known), with the plots of the
    physical template its models carry (``physical``: :func:`param_views` by actuator); the side panels
    collapsed, the time panel following the latest data, so a finished recording opens on its
    latest models and a live one follows them."""
    panels = (rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
              rrb.TimePanel(timeline=TIMELINE, play_state="following", state="collapsed"))
    if not streams:
        return rrb.Blueprint(*panels, auto_views=True)
    physical = physical or {}
    return rrb.Blueprint(rrb.Tabs(*(actuator_layout(v, a, physical.get((v, a), ())) for v, a in streams)), *panels)


# --- clocks ---------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class StreamClock:
    """How one stream's clock maps onto the timelines: ``vehicle_time = t − offset``; an epoch clock
    (``epoch``) is also logged on ``wall_time``."""

    offset_us: int = 0
    epoch: bool = False

    @classmethod
    def of(cls, first_t_us: int) -> "StreamClock":
        return cls(int(first_t_us), True) if first_t_us >= EPOCH_CLOCK_US else cls()

    def set_time(self, rec: rr.RecordingStream, t_s: float) -> None:
        """Put ``rec``'s time cursor at ``t_s`` [s of this stream's clock] on every timeline it uses."""
        rec.reset_time()  # a time another stream set on a timeline this one does not use must not stick
        rec.set_time(TIMELINE, duration=t_s - self.offset_us / 1e6)
        if self.epoch:
            rec.set_time(WALL_TIMELINE, timestamp=t_s)

    def indexes(self, t_us: np.ndarray) -> list:
        t = t_us.astype(np.int64)
        out = [rr.TimeColumn(TIMELINE, duration=(t - self.offset_us) / 1e6)]
        if self.epoch:
            out.append(rr.TimeColumn(WALL_TIMELINE, timestamp=t / 1e6))
        return out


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


@functools.cache
def _series_lines(name: str, channels: int = 0) -> rr.SeriesLines:
    """A series' style, built once (a fleet's recording logs it per actuator, again in each file): ``channels``
    lines in the colour of signal ``name``, or one line named ``name``."""
    if not channels:
        return rr.SeriesLines(names=name)
    names = [name] if channels == 1 else [f"{name}{i + 1}" for i in range(channels)]
    return rr.SeriesLines(names=names, colors=[SIGNAL_COLORS[name]] * channels, widths=[1.0] * channels)


def log_stream_styles(rec: rr.RecordingStream, vehicle: str, actuator: str, channels: dict[str, int]) -> None:
    """Static parts of one actuator: series names and colours, the unit circle."""
    for name in SIGNAL_NAMES:
        rec.log(signal_path(vehicle, actuator, name), _series_lines(name, channels[name]), static=True)
    log_unit_circle(rec, model_path(vehicle, actuator, "poles/unit_circle"))
    rec.log(model_path(vehicle, actuator, "fit"), _series_lines("held-out fit [%]"), static=True)
    rec.log(param_path(vehicle, actuator, "order"), _series_lines("order"), static=True)


def log_signals(rec: rr.RecordingStream, vehicle: str, actuator: str, t_us: np.ndarray,
                columns: dict[str, np.ndarray], clock: StreamClock = StreamClock()) -> None:
    """``columns[name] (n, k)`` over ``t_us (n,)`` [µs of the stream's clock] as ``signals/<name>``."""
    if len(t_us) == 0:
        return
    index = clock.indexes(t_us)
    for name, values in columns.items():
        rec.send_columns(signal_path(vehicle, actuator, name), indexes=index,
                         columns=rr.Scalars.columns(scalars=values))


#: A pole counts as resolved by a window when the window spans this many periods of its corner
#: frequency 1/(2πτ), i.e. τ ≤ window / (2π · RESOLVED_CYCLES).
RESOLVED_CYCLES = 3.0


def dominant_pole(model: Model, window_s: float) -> PoleSummary | None:
    """The slowest pole the window resolves: the largest time constant with at least
    :data:`RESOLVED_CYCLES` periods of its corner frequency in the window.

    A slower pole is an integrator as far as these data go (a rate loop's rigid body): its time
    constant and its damping (±1 for a real pole on either side of ``z = 1``) are noise, and
    following it would hide the actuator's own lag. Measured on the demo's quadrotor roll loop
    (``quad-roll-rate``, 60 s, seeds 0–2, 20 s windows every 2 s, 81 ``ok`` models): the identified
    integrator at |τ| 2.3–183 s or just outside the unit circle, the 25 ms motor lag at 22–42 ms;
    the cut for 20 s windows is 1.06 s."""
    if not model.ok or model.order == 0:
        return None
    longest = window_s / (2 * np.pi * RESOLVED_CYCLES)
    resolved = [p for p in pole_summary(model) if p.s.real < 0 and p.time_constant_s <= longest]
    return max(resolved, key=lambda p: p.time_constant_s) if resolved else None


#: Entity names under ``params/`` that a template parameter may not take (they hold something else).
RESERVED_PARAMS = frozenset({*PARAMS, *CHARACTERISTICS})


#: An interval's edges are drawn at most this factor from the value (wider is "not resolved" anyway, and
#: one wild replicate must not flatten every other model's plot); the JSON keeps the interval as computed.
SHOWN_SPAN = 10.0


def shown_interval(value: float, lo: float, hi: float, *, floor: float = 0.0) -> tuple[float, float]:
    """``[lo, hi]`` as drawn: within a factor :data:`SHOWN_SPAN` of a positive value (``lo > 0``), else
    within ``SHOWN_SPAN · max(|value|, floor)`` of it (a delay near 0 ms: ``floor`` 1 ms)."""
    if value > 0 and lo > 0:
        return max(lo, value / SHOWN_SPAN), min(hi, value * SHOWN_SPAN)
    half = SHOWN_SPAN * max(abs(value), floor)
    return (lo, hi) if half == 0 else (max(lo, value - half), min(hi, value + half))


def log_estimate(rec: rr.RecordingStream, path: str, value: float, lo: float, hi: float, *, name: str,
                 colour=MODEL_COLOUR, floor: float = 0.0) -> None:
    """One estimate at the time cursor: its value at ``path`` (a line with a marker per model, in
    ``colour``) and its interval at ``path/band`` (two faint lines ``[lo, hi]``). The style is logged
    with every value, never static (a static colour would shadow every later one), so that one model's
    grey (not to be used) stays its own. A value without an interval logs no band point (the edges
    join their neighbours); ``floor`` as in :func:`shown_interval`."""
    if not math.isfinite(value):
        return
    rec.log(path, rr.Scalars(value), rr.SeriesLines(names=name, colors=[colour], widths=1.5),
            rr.SeriesPoints(names=name, colors=[colour], marker_sizes=2.5))
    if math.isfinite(lo) and math.isfinite(hi):
        lo, hi = shown_interval(value, lo, hi, floor=floor)
        faint = (*colour[:3], BAND_ALPHA)
        rec.log(f"{path}/band", rr.Scalars([lo, hi]),
                rr.SeriesLines(names=[f"{name} 95 % lo", f"{name} 95 % hi"], colors=[faint, faint], widths=[1.0, 1.0]))


def log_characteristics(rec: rr.RecordingStream, v: str, a: str, model: Model) -> None:
    """Bandwidth and phase delay of each diagonal pair, with their 95 % intervals (``params/…``)."""
    mimo = model.n_y * model.n_u > 1
    for ch in model.characteristics:
        i, j = ch.channel
        pair = f"y{i + 1}_u{j + 1}"
        colour = PAIR_COLOURS[i % len(PAIR_COLOURS)]
        for entity, (attr, unit, scale) in CHARACTERISTICS.items():
            est = getattr(ch, attr)
            path = param_path(v, a, entity) + (f"/{pair}" if mimo else "")
            log_estimate(rec, path, est.value * scale, est.lo * scale, est.hi * scale,
                         name=f"{pair} [{unit}]" if mimo else f"{entity.rsplit('_', 1)[0]} [{unit}]", colour=colour,
                         floor=1.0 if unit == "ms" else 0.0)


def physical_text(model: Model) -> str:
    """One line on a model's physical template: ``integrator-lag ok: gain 139 [126, 152] 1/s, …``, or its
    status and why."""
    ph = model.physical

    def shown(est: Estimate, interval: bool = True) -> str:
        return Estimate(est.value, est.lo if interval else math.nan, est.hi if interval else math.nan,
                        est.unit).describe()

    params = ", ".join(f"{name} {shown(est, False)} (fixed)" if name in ph.fixed else f"{name} {shown(est)}"
                       for name, est in ph.params.items())
    fit = f"held-out fit {ph.holdout_fit_pct:.1f} %" if math.isfinite(ph.holdout_fit_pct) else ""
    text = f"{ph.template} {ph.status}" + (f": {params}" if params else "") + (f"; {fit}" if fit else "")
    if ph.message:
        text += f" — {ph.message}"
    if ph.reason and ph.reason != "asked for":
        text += f" ({ph.reason})"
    return text


def log_physical(rec: rr.RecordingStream, v: str, a: str, model: Model) -> None:
    """The physical block: a line in ``model/physical`` and each parameter at ``params/<name>`` (grey
    unless the template's status is ``ok``)."""
    ph = model.physical
    if ph is None:
        return
    rec.log(model_path(v, a, "physical"), rr.TextLog(physical_text(model), level="INFO" if ph.ok else "WARN"))
    colour = MODEL_COLOUR if ph.ok else REJECTED_COLOUR
    for name, est in ph.params.items():
        if name in RESERVED_PARAMS:
            continue
        unit, scale = _shown_unit(est.unit)
        log_estimate(rec, param_path(v, a, name), est.value * scale, est.lo * scale, est.hi * scale,
                     name=f"{name} [{unit}]", colour=colour, floor=1.0 if unit == "ms" else 0.0)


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


def _pair(mag: np.ndarray, i: int, j: int) -> str:
    return "" if mag.shape[1:] == (1, 1) else f"/y{i + 1}_u{j + 1}"


def _log_bode(rec: rr.RecordingStream, v: str, a: str, model: Model) -> None:
    freqs, mag, phase, band = bode_curves(model)
    colour = MODEL_COLOUR if model.ok else REJECTED_COLOUR
    for i in range(mag.shape[1]):
        for j in range(mag.shape[2]):
            for part, curve, edges in (("magnitude", mag, (0, 1)), ("phase", phase, (2, 3))):
                path = model_path(v, a, f"bode/{part}_{'db' if part == 'magnitude' else 'deg'}{_pair(mag, i, j)}")
                lo_hi = None if band is None else tuple(band[k][:, i, j] for k in edges)
                log_bode_part(rec, path, freqs, curve[:, i, j], part=part, band=lo_hi, colour=colour)


def log_truth(rec: rr.RecordingStream, vehicle: str, actuator: str, truth: Model, freqs_hz) -> None:
    """The true model, static: its Bode curves (``…/truth`` under each Bode part) and poles."""
    g = truth.frequency_response(freqs_hz)
    mag = 20 * np.log10(np.maximum(np.abs(g), np.finfo(float).tiny))
    phase = np.degrees(np.unwrap(np.angle(g), axis=0))
    for i in range(mag.shape[1]):
        for j in range(mag.shape[2]):
            for part, curve in (("magnitude", mag), ("phase", phase)):
                path = model_path(vehicle, actuator, f"bode/{part}_{'db' if part == 'magnitude' else 'deg'}"
                                                     f"{_pair(mag, i, j)}/truth")
                log_bode_part(rec, path, freqs_hz, curve[:, i, j], part=part, colour=TRUTH_COLOUR, grid=False,
                              static=True)
    rec.log(model_path(vehicle, actuator, "poles/truth"),
            rr.Points2D(pole_points(truth.poles()), radii=0.03, colors=[TRUTH_COLOUR]), static=True)


def _basis(info: dict) -> str:
    """What a model between judgements rests on (docs/contracts.md): the judgement it was tracked or
    carried from, and the one under way that will replace it."""
    out = ""
    if "judged_at_block" in info:
        out += f", judged at block {info['judged_at_block']}"
    if "judging_block" in info:
        out += f", judgement of block {info['judging_block']} under way"
    return out


def log_model(rec: rr.RecordingStream, update: ModelUpdate, *, clock: StreamClock = StreamClock()) -> None:
    """Status, singular values, poles, Bode plot, fit, bandwidth and phase delay, the physical template's
    parameters and the dominant pole at the window end."""
    v, a, model = update.vehicle, update.actuator, update.model
    clock.set_time(rec, update.window.end)
    level = "INFO" if model.ok else "WARN"
    text = f"{model.status}: order {model.order}, {update.window.samples} samples" + _basis(model.info)
    rec.log(model_path(v, a, "status"), rr.TextLog(text + (f" — {model.message}" if model.message else ""),
                                                   level=level))
    if len(model.singular_values):
        log_singular_values(rec, model_path(v, a, "singular_values"), model.singular_values, model.order)
    log_physical(rec, v, a, model)
    if model.order == 0:
        rec.log(model_path(v, a, "poles"), rr.Points2D(np.zeros((0, 2))))
        rec.log(model_path(v, a, "poles/spread"), rr.Clear(recursive=False))
        return
    colour = MODEL_COLOUR if model.ok else REJECTED_COLOUR
    rec.log(model_path(v, a, "poles"), rr.Points2D(pole_points(model.poles()), radii=0.025, colors=[colour]))
    spreads = pole_spreads(model)  # one per conjugate pair: the lower half mirrors the upper
    mirrored = [(ps.z.conjugate(), sd) for ps, sd in spreads if ps.z.imag > 1e-12]
    upper = [(ps.z, sd) for ps, sd in spreads]
    log_pole_spreads(rec, model_path(v, a, "poles/spread"), [z for z, _ in upper + mirrored],
                     [sd for _, sd in upper + mirrored], colour=colour)
    _log_bode(rec, v, a, model)
    fit = model.fit.get("holdout_fit_pct", model.fit.get("correlation_fit_pct"))
    if fit is not None and np.isfinite(fit):
        rec.log(model_path(v, a, "fit"), rr.Scalars(max(fit, -100.0)))  # a garbage fold must not flatten the plot
    if not model.ok:
        return
    rec.log(param_path(v, a, "order"), rr.Scalars(float(model.order)))
    log_characteristics(rec, v, a, model)
    pole = dominant_pole(model, update.window.end - update.window.start)
    if pole is not None:
        for name in PARAMS[:3]:
            value = getattr(pole, name)
            if np.isfinite(value):
                rec.log(param_path(v, a, name), rr.Scalars(value))


# --- the recorder used by the service -------------------------------------------------------------
@dataclass(slots=True)
class _SignalBuffer:
    t_us: list = field(default_factory=list)
    rows: dict = field(default_factory=lambda: {name: [] for name in SIGNAL_NAMES})
    count: int = 0


def open_service_recording(*, rrd: Path | None, connect_url: str | None, recording_id: str) -> rr.RecordingStream:
    """The service run's recording stream, to a ``.rrd`` file (without a footer: :data:`FOOTER`) and/or a viewer."""
    return open_recording(APPLICATION_ID, recording_id, rrd=rrd, connect_url=connect_url, footer=FOOTER)


@dataclass(slots=True)
class RecordingFile:
    """Where a recording stream writes: ``rrd``, then its segments (:func:`segment_path`), each closed once it holds
    ``segment_bytes`` (``None``: one file), beside the viewer at ``connect_url`` if any: files a viewer can open
    (docs/resources.md, "A recording's memory")."""

    rrd: Path
    segment_bytes: int | None
    connect_url: str | None = None
    index: int = 0

    def __post_init__(self):
        self.rrd = Path(self.rrd)

    @property
    def path(self) -> Path:
        return segment_path(self.rrd, self.index)

    @property
    def next_path(self) -> Path:
        return segment_path(self.rrd, self.index + 1)

    def full(self) -> bool:
        if self.segment_bytes is None:
            return False
        try:
            return os.path.getsize(self.path) >= self.segment_bytes
        except OSError:  # not created yet, or removed under us: nothing to close
            return False

    def remove_earlier_segments(self) -> list[Path]:
        """Remove the segments an earlier run left under this name (``run.part-0001.rrd``, … beside ``run.rrd``)."""
        pattern = re.compile(rf"{re.escape(self.rrd.stem)}\.part-\d{{4,}}{re.escape(self.rrd.suffix)}")
        earlier = sorted(p for p in self.rrd.parent.iterdir() if pattern.fullmatch(p.name) and p.is_file())
        for path in earlier:
            path.unlink(missing_ok=True)
        return earlier

    def next_segment(self, rec: rr.RecordingStream) -> Path:
        """Send ``rec`` to the next segment (rerun closes the current file)."""
        path = self.next_path
        rec.set_sinks(*recording_sinks(path, self.connect_url, footer=FOOTER))
        self.index += 1
        return path


class Recorder:
    """Buffers decimated signals per actuator and logs them with each model update.

    Parameters
    ----------
    rec : the run's recording stream.
    display_hz : display rate of ``signals/*``.
    blueprint_period_s : least host time between layout re-sends when new actuators or template
        parameters appear (up to :data:`LIVE_BLUEPRINT_MAX` actuators; the final layout is always sent
        by :meth:`close`).
    streams : actuators known in advance (their tabs exist from the start).
    truths : true models by ``(vehicle, actuator)`` (a simulation's, a test bench's), drawn with the
        first model of that actuator.
    file : the file ``rec`` writes, to go on in a new segment when it is full (``None``: never).
    """

    def __init__(self, rec: rr.RecordingStream, *, display_hz: float = 100.0, blueprint_period_s: float = 2.0,
                 streams: list[tuple[str, str]] = (), truths: dict[tuple[str, str], Model] | None = None,
                 file: RecordingFile | None = None):
        self.rec, self.display_hz, self.blueprint_period_s = rec, float(display_hz), float(blueprint_period_s)
        self.file = file
        self._styles: dict[tuple[str, str], dict[str, int]] = {}  # static per actuator, again in each segment
        self._drawn_truths: dict[tuple[str, str], tuple[Model, np.ndarray]] = {}
        self._buffers: dict[tuple[str, str], _SignalBuffer] = {}
        self._clocks: dict[tuple[str, str], StreamClock] = {}
        self._models: dict[tuple[str, str], int] = {}  # models seen per actuator
        self._status: dict[tuple[str, str], str] = {}  # the status of its last model recorded
        self._unrecorded: dict[tuple[str, str], ModelUpdate] = {}  # its latest model, if not recorded
        self._truths = dict(truths or {})
        self._streams: list[tuple[str, str]] = list(dict.fromkeys([*streams, *self._truths]))
        self._physical: dict[tuple[str, str], tuple[ParamView, ...]] = {}
        self._blueprint_dirty = True
        self._blueprint_sent = 0.0
        self.send_blueprint()

    def on_batch(self, batch: SampleBatch) -> None:
        key = (batch.vehicle, batch.actuator)
        buf = self._buffers.get(key)
        if buf is None:
            buf = self._buffers[key] = _SignalBuffer()
            if key not in self._clocks and len(batch):
                self._clocks[key] = StreamClock.of(int(batch.t_us[0]))
            self._styles[key] = {"r": batch.n_r, "u": batch.n_u, "y": batch.n_y}
            log_stream_styles(self.rec, *key, self._styles[key])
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
        """Record every model of up to :data:`DETAIL_STREAMS` actuators; beyond, each actuator's every k-th model,
        every change of its status and its last one (at :meth:`close`), so that recording costs about the same per
        update period whatever the fleet (docs/resources.md, "Recording a fleet"). The signals of the models
        left out stay buffered for the next one recorded."""
        key = (update.vehicle, update.actuator)
        count = self._models[key] = self._models.get(key, 0) + 1
        stride = max(1, math.ceil(len(self._streams) / DETAIL_STREAMS))
        if (count - 1) % stride and update.model.status == self._status.get(key):
            self._unrecorded[key] = update
            return
        self._record(key, update)

    def _record(self, key: tuple[str, str], update: ModelUpdate) -> None:
        self._unrecorded.pop(key, None)
        self._status[key] = update.model.status
        self._flush_signals(key)
        clock = self._clocks.get(key)
        if clock is None:  # a model before any batch (a restored state): its window tells the clock
            clock = self._clocks[key] = StreamClock.of(int(update.window.start * 1e6))
        truth = self._truths.pop(key, None)
        if truth is not None and update.model.order:
            self._drawn_truths[key] = (truth, bode_curves(update.model)[0])
            log_truth(self.rec, *key, *self._drawn_truths[key])
        elif truth is not None:
            self._truths[key] = truth
        log_model(self.rec, update, clock=clock)
        # Every template parameter seen keeps its plot (``auto`` may switch templates from one window to
        # the next: the layout grows, it does not jump); a title follows the latest model's template.
        shown = dict((v.name, v) for v in self._physical.get(key, ()))
        shown.update((v.name, v) for v in param_views(update.model))
        views = tuple(shown.values())
        if views != self._physical.get(key, ()):
            self._physical[key] = views
            self._blueprint_dirty = True
            self.maybe_send_blueprint()
        if self.file is not None and self.file.full():
            self._next_segment()

    def _next_segment(self) -> None:
        """Go on in the next file, which gets the static parts and the layout again (so that it opens alone too)."""
        try:
            path = self.file.next_segment(self.rec)
        except (RecordingError, OSError) as exc:
            log.warning("recording: cannot start a new file (%s); all of it goes on in %s", exc, self.file.path)
            self.file.segment_bytes = None
            return
        log.info("recording: continued in %s", path)
        for key, channels in self._styles.items():
            log_stream_styles(self.rec, *key, channels)
        for key, (truth, freqs) in self._drawn_truths.items():
            log_truth(self.rec, *key, truth, freqs)
        self._blueprint_dirty = True
        self.maybe_send_blueprint(force=len(self._streams) <= LIVE_BLUEPRINT_MAX)

    def maybe_send_blueprint(self, *, force: bool = False) -> None:
        if not self._blueprint_dirty:
            return
        due = time.monotonic() - self._blueprint_sent >= self.blueprint_period_s
        if force or (due and len(self._streams) <= LIVE_BLUEPRINT_MAX):
            self.send_blueprint()

    def send_blueprint(self) -> None:
        self.rec.send_blueprint(blueprint(sorted(self._streams), self._physical), make_active=True, make_default=True)
        self._blueprint_dirty = False
        self._blueprint_sent = time.monotonic()

    def _flush_signals(self, key: tuple[str, str]) -> None:
        buf = self._buffers.get(key)
        if buf is None or not buf.count:
            return
        log_signals(self.rec, *key, np.concatenate(buf.t_us),
                    {name: np.vstack(buf.rows[name]) for name in SIGNAL_NAMES}, self._clocks.get(key, StreamClock()))
        self._buffers[key] = _SignalBuffer()

    def close(self, timeout_s: float = 10.0) -> None:
        """Record each actuator's last model if it was left out, send what is buffered and the final blueprint, and
        flush the sinks."""
        for key, update in list(self._unrecorded.items()):
            self._record(key, update)
        for key in list(self._buffers):
            self._flush_signals(key)
        self.maybe_send_blueprint(force=True)
        self.rec.flush(timeout_sec=timeout_s)
        self.rec.disconnect()
