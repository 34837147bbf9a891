"""rerun, the way servoid records: analytics off, one explicit stream per run, shared plot builders.

Import ``rr`` / ``rrb`` from here, never rerun directly: rerun's bindings carry usage analytics, which
are off when ``CI`` is set, and OpenTelemetry, which needs ``TELEMETRY_ENABLED``; setting both (unless
the user did) before rerun is imported is this module's one import-time effect, on purpose
(docs/dependencies.md).

The plot builders draw on plain arrays, so the service's recording and the paper study's draw
Bode plots and pole maps the same way: Bode curves are ``LineStrips2D`` in a 2-D view with
x = 20·log10 f [Hz] (a decade spans 20 units, as 20 dB do) and y = −dB or −degrees·2/9 (a 2-D view's
y axis points down), with a labelled grid (decades, 20 dB, 90°).
"""

from __future__ import annotations

import functools
import math
import os

os.environ.setdefault("CI", "1")
os.environ.setdefault("TELEMETRY_ENABLED", "false")
# A file sink without a footer warns at every file it opens; the service's recordings have none, on purpose
# (:func:`recording_sinks`).
os.environ.setdefault("RUST_LOG", "warn,re_log_encoding::rrd::file_sink=error")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import rerun as rr  # noqa: E402
import rerun.blueprint as rrb  # noqa: E402

from servoid.core.errors import ResourceError  # noqa: E402

__all__ = ["BODE_DEPTH_DB", "PHASE_SCALE", "RecordingError", "bode_grid", "bode_range", "bode_x", "check_writable",
           "log_bode_part", "log_pole_spreads", "log_singular_values", "log_unit_circle", "open_recording",
           "pole_points", "recording_sinks", "rr", "rrb", "segment_path", "unit_circle_bounds"]

#: Bode views: magnitude shown down to this many dB below the curve's peak; phase scaled so that 90°
#: span 20 view units (the 2-D view keeps its aspect: a decade is 20 units wide).
BODE_DEPTH_DB = 60.0
PHASE_SCALE = 20.0 / 90.0
GRID_COLOUR = (70, 70, 70)
LABEL_COLOUR = (160, 160, 160)


class RecordingError(ResourceError):
    """The recording cannot be written where asked."""


def check_writable(path: Path) -> Path:
    """Fail early (and clearly) when ``path`` cannot be created: rerun's file sink fails later, in a thread."""
    path = Path(path)
    try:
        with open(path, "ab"):
            pass
    except OSError as exc:
        raise RecordingError(f"cannot write recording {path}: {exc.strerror or exc}") from None
    return path


def open_recording(application_id: str, recording_id: str, *, rrd: Path | None = None,
                   connect_url: str | None = None, footer: bool = True) -> rr.RecordingStream:
    """A recording stream (never rerun's global one) to a ``.rrd`` file and/or a viewer
    (``rerun+http://127.0.0.1:9876/proxy``; the caller checks that the URL is loopback)."""
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    rec.set_sinks(*recording_sinks(rrd, connect_url, footer=footer))
    return rec


def recording_sinks(rrd: Path | None, connect_url: str | None, *, footer: bool = True) -> list:
    """rerun sinks to the file ``rrd`` and/or the viewer at ``connect_url``. ``footer``: the file ends with an index
    of its chunks, which rerun's file sink keeps in memory until the file is closed — not for a recording that runs
    for hours (docs/resources.md, "A recording's memory")."""
    sinks = []
    if rrd is not None:
        sinks.append(rr.FileSink(str(check_writable(rrd)), write_footer=footer))
    if connect_url is not None:
        sinks.append(rr.GrpcSink(connect_url))
    return sinks


def segment_path(rrd: Path, index: int) -> Path:
    """File ``index`` of a recording written in segments: ``run.rrd`` (0), ``run.part-0001.rrd``, … (``rerun run*.rrd``
    opens them all as one recording: they share its recording id)."""
    rrd = Path(rrd)
    return rrd if index == 0 else rrd.with_name(f"{rrd.stem}.part-{index:04d}{rrd.suffix}")


# --- z-plane --------------------------------------------------------------------------------------
def pole_points(poles) -> np.ndarray:
    """Finite complex poles as ``(n, 2)`` view points ``[re, −im]`` (a 2-D view's y axis points down, so
    this puts positive imaginary parts up, as on paper)."""
    p = np.asarray(poles).reshape(-1)
    p = p[np.isfinite(p)]
    return np.column_stack([p.real, -p.imag]) if len(p) else np.zeros((0, 2))


@functools.cache
def unit_circle() -> rr.LineStrips2D:
    """The unit circle and the axes, the frame of a pole map (built once: a fleet's recording logs it per actuator,
    again in each file)."""
    angle = np.linspace(0.0, 2 * np.pi, 181)
    circle = np.column_stack([np.cos(angle), np.sin(angle)])
    axes = [np.array([[-1.1, 0.0], [1.1, 0.0]]), np.array([[0.0, -1.1], [0.0, 1.1]])]
    return rr.LineStrips2D([circle, *axes], colors=[(150, 150, 150)], radii=rr.components.Radius.ui_points(1.0))


def log_unit_circle(rec: rr.RecordingStream, path: str) -> None:
    """The unit circle and the axes (static), the frame of a pole map."""
    rec.log(path, unit_circle(), static=True)


def unit_circle_bounds() -> rrb.VisualBounds2D:
    return rrb.VisualBounds2D(x_range=[-1.15, 1.15], y_range=[-1.15, 1.15])


def log_pole_spreads(rec: rr.RecordingStream, path: str, poles, spreads, *, colour=(230, 60, 60)) -> None:
    """±2σ ellipses around poles (``spreads``: per pole ``(σ_re, σ_im)`` or None); cleared when there are none.

    The view's y axis points down: points are logged as ``[re, −im]`` like :func:`pole_points`."""
    angle = np.linspace(0.0, 2 * np.pi, 49)
    strips = [np.column_stack([p.real + 2 * sd[0] * np.cos(angle), -(p.imag + 2 * sd[1] * np.sin(angle))])
              for p, sd in zip(np.asarray(poles).reshape(-1), spreads)
              if sd is not None and np.all(np.isfinite(sd)) and max(sd) > 0]
    if strips:
        dim = tuple(int(0.5 * c + 0.5 * 255) for c in colour)
        rec.log(path, rr.LineStrips2D(strips, colors=[dim], radii=0.004))
    else:
        rec.log(path, rr.Clear(recursive=False))


# --- Bode -----------------------------------------------------------------------------------------
def bode_x(freqs_hz) -> np.ndarray:
    """View x of frequencies: 20·log10 f, so that a decade spans as much as 20 dB."""
    return 20.0 * np.log10(np.asarray(freqs_hz, dtype=float))


def bode_grid(x_range: tuple[float, float], y_range: tuple[float, float], y_step: float, y_unit: str,
              y_scale: float = 1.0) -> tuple[list[np.ndarray], np.ndarray, list[str]]:
    """Grid lines and labels of a Bode plot in the view's coordinates (x = 20·log10 f, y = −value·scale):
    a vertical line per decade, a horizontal one every ``y_step``."""
    x0, x1 = x_range
    y0, y1 = y_range
    strips, points, labels = [], [], []
    for decade in range(math.floor(x0 / 20), math.ceil(x1 / 20) + 1):
        x = 20.0 * decade
        if x0 - 1e-9 <= x <= x1 + 1e-9:
            strips.append(np.array([[x, -y1 * y_scale], [x, -y0 * y_scale]]))
            points.append([x, -y0 * y_scale + 4.0])  # below the grid, clear of the lowest y label
            labels.append(f"{10.0 ** decade:g} Hz")
    for k in range(math.ceil(y0 / y_step), math.floor(y1 / y_step) + 1):
        y = k * y_step
        strips.append(np.array([[x0, -y * y_scale], [x1, -y * y_scale]]))
        points.append([x0, -y * y_scale])
        labels.append(f"{y:g} {y_unit}")
    return strips, np.array(points, dtype=float).reshape(-1, 2), labels


def bode_range(part: str, values: np.ndarray) -> tuple[float, float]:
    """The y range a Bode part is drawn over: magnitude from its peak down :data:`BODE_DEPTH_DB` (the
    roll-off far below is bias, not information), phase its span with 20° margins."""
    finite = values[np.isfinite(values)]
    if part == "magnitude":
        top = float(finite.max()) if finite.size else 0.0
        return top - BODE_DEPTH_DB, top + 10.0
    return (float(finite.min()) - 20.0, float(finite.max()) + 20.0) if finite.size else (-180.0, 0.0)


def log_bode_part(rec: rr.RecordingStream, path: str, freqs_hz, values, *, part: str,
                  band: tuple[np.ndarray, np.ndarray] | None = None, colour=(40, 120, 230),
                  y_range: tuple[float, float] | None = None, grid: bool = True, static: bool = False) -> None:
    """One Bode curve at ``path``: ``values`` in dB (``part="magnitude"``) or degrees (``"phase"``)
    over ``freqs_hz``, with its grid (``path/grid``) and, when given, its band's two edges
    (``path/band``; without one, an earlier band is cleared)."""
    if part not in ("magnitude", "phase"):
        raise ValueError(f"part must be 'magnitude' or 'phase', got {part!r}")
    x = bode_x(freqs_hz)
    values = np.asarray(values, dtype=float)
    step, unit, scale = (20.0, "dB", 1.0) if part == "magnitude" else (90.0, "°", PHASE_SCALE)
    lo, hi = bode_range(part, values) if y_range is None else y_range

    def view(curve):
        return np.column_stack([x, -np.clip(curve, lo, hi) * scale])

    if grid:
        strips, points, labels = bode_grid((float(x[0]), float(x[-1])), (lo, hi), step, unit, scale)
        rec.log(f"{path}/grid", rr.LineStrips2D(strips, colors=[GRID_COLOUR], radii=0.15), static=static)
        rec.log(f"{path}/grid/labels", rr.Points2D(points, labels=labels, radii=0.0, colors=[LABEL_COLOUR],
                                                  show_labels=True), static=static)
    rec.log(path, rr.LineStrips2D([view(values)], colors=[colour], radii=0.6), static=static)
    if band is not None:  # the curve's colour, half transparent: the band never outshines its curve
        rec.log(f"{path}/band", rr.LineStrips2D([view(edge) for edge in band], colors=[(*colour[:3], 120)],
                                                radii=0.4), static=static)
    elif not static:
        rec.log(f"{path}/band", rr.Clear(recursive=False))


# --- singular values ------------------------------------------------------------------------------
#: Singular-value plot: each index is this many view units wide; values shown down to SV_DEPTH_DB.
SV_STEP = 10.0
SV_DEPTH_DB = 100.0
#: Values drawn at most (beyond, the noise floor only crowds the gap out of sight).
SV_SHOWN = 20


def log_singular_values(rec: rr.RecordingStream, path: str, values, order: int | None) -> None:
    """Singular values in dB relative to the largest, as stems in a 2-D view (x = index, y = −dB), with a
    grid every 20 dB and, for ``order`` n > 0, a red line between the n-th and the (n+1)-th: the gap the
    order was read at. The first :data:`SV_SHOWN` (or 2n + 4) are drawn. An empty list clears the plot."""
    sv = np.asarray(values, dtype=float).reshape(-1)
    sv = sv[np.isfinite(sv)][:max(SV_SHOWN, 2 * (order or 0) + 4)]
    if not len(sv) or sv[0] <= 0:
        rec.log(path, rr.Clear(recursive=True))
        return
    db = np.maximum(20.0 * np.log10(np.maximum(sv / sv[0], 1e-300)), -SV_DEPTH_DB)
    x = SV_STEP * np.arange(1, len(sv) + 1)
    bottom = max(-db.min(), 20.0) + 5.0
    stems = [np.array([[xi, bottom], [xi, -di]]) for xi, di in zip(x, db)]
    rec.log(path, rr.LineStrips2D(stems, colors=[(40, 120, 230)], radii=1.2))
    rec.log(f"{path}/points", rr.Points2D(np.column_stack([x, -db]), colors=[(40, 120, 230)], radii=2.0))
    labels_at = [k for k in range(len(sv)) if k == 0 or (k + 1) % 5 == 0]
    grid = [np.array([[x[0] - 3 * SV_STEP, y], [x[-1] + SV_STEP / 2, y]]) for y in np.arange(0.0, bottom, 20.0)]
    rec.log(f"{path}/grid", rr.LineStrips2D(grid, colors=[GRID_COLOUR], radii=0.3))
    rec.log(f"{path}/grid/labels", rr.Points2D(
        [[x[0] - 3 * SV_STEP, y] for y in np.arange(0.0, bottom, 20.0)] + [[x[k], bottom + 6.0] for k in labels_at],
        labels=[f"{-y:g} dB" if y else "0 dB" for y in np.arange(0.0, bottom, 20.0)] + [str(k + 1) for k in labels_at],
        radii=0.0, colors=[LABEL_COLOUR], show_labels=True))
    if order:
        xo = SV_STEP * (order + 0.5)
        rec.log(f"{path}/order", rr.LineStrips2D([np.array([[xo, -2.0], [xo, bottom]])], colors=[(230, 60, 60)],
                                                 radii=0.8))
        rec.log(f"{path}/order/label", rr.Points2D([[xo + 1.0, -6.0]], labels=[f"order {order}"], radii=0.0,
                                                   colors=[(230, 60, 60)], show_labels=True))
    else:
        rec.log(f"{path}/order", rr.Clear(recursive=True))
