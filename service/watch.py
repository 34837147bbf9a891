"""``servoid watch`` — a live terminal table of every actuator's latest model.

Connects as a zenoh client (default ``tcp/127.0.0.1:7447``, scouting off), asks the services for
their latest models (``get`` on ``--keys``), then follows ``…/model`` and ``…/status`` puts and
redraws every ``--refresh`` seconds. ``--once`` prints one table from the ``get`` and exits
(status 1 when no model answered), for scripts and tests.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, TextIO

import numpy as np
import zenoh

from servoid.core.errors import DataShapeError, UsageError
from servoid.core.lti import PoleSummary, pole_summary
from servoid.core.model import Estimate, Model
from servoid.core.wire import MODEL_KEYS, STATUS_KEYS, parse_stream_key
from servoid.edge.bus import add_bus_arguments, config_from_args, open_session
from servoid.edge.cli import CommandParser, stop_on_signals, usage_failure

PROG = "servoid watch"
COLUMNS = ("ACTUATOR", "STATUS", "ORDER", "DYNAMICS (± 95 %)", "95 % BAND", "HELD-OUT FIT %", "WINDOW [s]",
           "AGE [s]", "LOST")
#: Poles shown per actuator, slowest first (models without characteristics: from an older service).
SHOWN_POLES = 2
#: Template parameters shown per actuator: the delay first, the gain last, the others between.
SHOWN_PARAMS = 4


@dataclass(frozen=True, slots=True)
class WatchConfig:
    """``zenoh`` : client config; ``keys`` : key expression; ``once`` / ``timeout_s`` / ``refresh_s``."""

    zenoh: Any
    keys: str
    once: bool
    timeout_s: float
    refresh_s: float


def from_args(argv: list[str] | None = None) -> WatchConfig:
    """Parse and check the command line (:class:`UsageError` names the bad argument)."""
    p = CommandParser(prog=PROG, description="Live table of every actuator's latest model.")
    add_bus_arguments(p, short_flags=True)
    p.add_argument("--keys", default="servoid/**", metavar="KEYEXPR", help="actuators to show [servoid/**]")
    p.add_argument("--once", action="store_true", help="print one table (from get) and exit")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S", help="get timeout [2]")
    p.add_argument("--refresh", type=float, default=1.0, metavar="S", help="redraw period [1]")
    a = p.parse_args(argv)
    if not (a.timeout > 0 and a.refresh > 0):
        raise UsageError("--timeout and --refresh must be positive")
    zconf = config_from_args(a, mode="client")
    try:
        zenoh.KeyExpr(a.keys)
    except zenoh.ZError as exc:
        raise UsageError(f"--keys {a.keys!r}: {exc}") from None
    return WatchConfig(zconf, a.keys, a.once, a.timeout, a.refresh)


# --- formatting (pure) ----------------------------------------------------------------------------
def describe_pole(p: PoleSummary) -> str:
    if abs(p.z.imag) > 1e-12:
        return f"{p.natural_frequency_hz:.3g} Hz ζ{p.damping:.2f}"
    if abs(p.s.real) < 1e-12:
        return "integrator"
    return f"τ {p.time_constant_s:.3g} s" if p.s.real < 0 else f"unstable τ {-p.time_constant_s:.3g} s"


def dominant_poles(model: Model) -> str:
    """The slowest poles (largest ``|z|``) as natural frequency and damping, or time constant (for models
    without characteristics, e.g. restored from an older service's state)."""
    if not model.ok or model.order == 0:
        return "-"
    poles = sorted(pole_summary(model), key=lambda p: -abs(p.z))
    return ", ".join(describe_pole(p) for p in poles[:SHOWN_POLES])


def plus_minus(est: Estimate) -> str:
    """``7.5±1.3 ms``: the value and half its 95 % interval, to the interval's second digit; seconds under
    1 s in ms, ``1/s`` as ``/s``; without an interval, the value alone (3 digits)."""
    scale, unit = (1e3, "ms") if est.unit == "s" and abs(est.value) < 1 else (1.0, est.unit)
    unit = {"-": "", "1/s": "/s"}.get(unit, unit)
    value, half = est.value * scale, est.plus_minus() * scale
    if not math.isfinite(half) or half <= 0:
        text = f"{value:.3g}"
    elif half >= 1000:  # not resolved: no digit of it means anything
        text = f"{value:.3g}±{half:.1g}"
    else:
        decimals = max(0, 1 - math.floor(math.log10(half)))  # two significant digits of the half-width
        text = f"{value:.{decimals}f}±{half:.{decimals}f}"
    return f"{text} {unit}" if unit else text


def _ordered(params: dict[str, Estimate], fixed: tuple[str, ...]) -> list[tuple[str, Estimate]]:
    free = [(k, v) for k, v in params.items() if k not in fixed and math.isfinite(v.value)]
    return sorted(free, key=lambda kv: (kv[0] != "delay", kv[0] == "gain"))[:SHOWN_PARAMS]


def dynamics(model: Model) -> str:
    """What the actuator does, in the numbers that matter, with their 95 % intervals: the physical
    template's delay, lag and gain (``delay 7.5±1.3 ms  tau 26±2 ms  gain 40±1.2 /s``), marked with
    the template and its status when that is not ``ok``; without a template, bandwidth and phase delay
    of each diagonal pair (``bw 5.8±1.3 Hz  phase delay 21±4 ms``); ``-`` for a model not to be used."""
    if not model.ok or model.order == 0:
        return "-"
    ph = model.physical
    shown = [] if ph is None else _ordered(ph.params, ph.fixed)
    if shown:
        text = "  ".join(f"{name} {plus_minus(est)}" for name, est in shown)
        return text if ph.ok else f"({ph.template} {ph.status}) {text}"
    if model.characteristics:
        mimo = model.n_u * model.n_y > 1
        text = "; ".join((f"y{c.channel[0] + 1}_u{c.channel[1] + 1} " if mimo else "")
                         + f"bw {plus_minus(c.bandwidth_hz)}  phase delay {plus_minus(c.phase_delay_s)}"
                         for c in model.characteristics)
        return text if ph is None else f"({ph.template} {ph.status}) {text}"
    return dominant_poles(model)


def band_text(model: Model) -> str:
    """The 95 % band as ``±dB/±°`` (median where the gain is within 40 dB of its peak), or ``-``."""
    band = model.uncertainty
    if band is None or not (np.isfinite(band.width_db) and np.isfinite(band.width_deg)):
        return "-"
    return f"±{band.width_db:.1f} dB/±{band.width_deg:.0f}°"


def row(obj: dict[str, Any], status: dict[str, Any] | None, now: float) -> tuple[str, ...]:
    """One table row from a model object (and the stream's latest status, if any)."""
    try:
        model = Model.from_dict(obj)
        poles, order, band = dynamics(model), str(model.order), band_text(model)
    except (DataShapeError, KeyError, TypeError, ValueError):
        poles, order, band = "(unreadable model)", "-", "-"
    fit = obj.get("fit", {}).get("holdout_fit_pct")
    window = obj.get("window") or {}
    span = f"{window['start']:.1f}–{window['end']:.1f}" if {"start", "end"} <= set(window) else "-"
    made = obj.get("identified_at")
    age = f"{max(now - made, 0.0):.1f}" if isinstance(made, (int, float)) else "-"
    lost = "-"
    if status:
        lost = str(int(status.get("lost_batches", 0)) + int(status.get("queue_drops", 0) or 0))
    return (f"{obj.get('vehicle', '?')}/{obj.get('actuator', '?')}", str(obj.get("status", "?")), order, poles,
            band, "-" if not isinstance(fit, (int, float)) else f"{fit:.1f}", span, age, lost)


def render(models: dict[str, dict], statuses: dict[str, dict], now: float, width: int | None = None) -> str:
    """The table (one header line, one line per actuator, sorted); when it is wider than ``width``
    characters, two short lines per actuator instead (the second: dynamics and band, or why the model
    is not to be used), each cut to ``width``."""
    rows = [COLUMNS] + [row(models[s], statuses.get(s), now) for s in sorted(models)]
    widths = [max(len(r[i]) for r in rows) for i in range(len(COLUMNS))]
    table = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths)).rstrip() for r in rows]
    if width is None or max(map(len, table)) <= width:
        return "\n".join(table)
    lines = []
    for stream, (name, status, order, poles, band, fit, span, age, lost) in zip(sorted(models), rows[1:]):
        lines.append(f"{name}  {status}  order {order}  fit {fit} %  age {age} s  lost {lost}")
        message = models[stream].get("message") if status != "ok" else None
        lines.append(f"  {message}" if message else f"  {poles} · band {band} · window {span} s")
    return "\n".join(line if len(line) <= width else line[:width - 1] + "…" for line in lines)


def _width(out: TextIO) -> int | None:
    """The terminal's width when ``out`` is one (None: a pipe or file gets the whole table)."""
    if not out.isatty():
        return None
    return shutil.get_terminal_size((80, 24)).columns


# --- bus ------------------------------------------------------------------------------------------
class _Board:
    """Latest model and status per ``vehicle/actuator``, fed by the get and by subscriptions."""

    def __init__(self):
        self.models: dict[str, dict] = {}
        self.statuses: dict[str, dict] = {}
        self._lock = threading.Lock()

    def take(self, key: str, payload: bytes) -> None:
        """One model or status put (anything else on the bus, e.g. a malformed put, is ignored)."""
        try:
            vehicle, actuator, kind = parse_stream_key(key)
            obj = json.loads(payload.decode("utf-8"))
        except (DataShapeError, ValueError):  # UnicodeDecodeError and JSONDecodeError are ValueErrors
            return
        if not isinstance(obj, dict):
            return
        with self._lock:
            if kind == "model":
                self.models[f"{vehicle}/{actuator}"] = obj
            elif kind == "status":
                self.statuses[f"{vehicle}/{actuator}"] = obj

    def snapshot(self) -> tuple[dict, dict]:
        with self._lock:
            return dict(self.models), dict(self.statuses)


def _fetch(session: zenoh.Session, keys: str, timeout_s: float, board: _Board) -> None:
    for reply in session.get(keys, timeout=timeout_s):
        if reply.ok is not None:
            board.take(str(reply.ok.key_expr), reply.ok.payload.to_bytes())


def _draw(out: TextIO, text: str) -> None:
    if out.isatty():
        out.write("\x1b[H\x1b[2J")
    out.write(text + "\n")
    out.flush()


def run_watch(config: WatchConfig, stop: threading.Event, *, out: TextIO = sys.stdout) -> int:
    with open_session(config.zenoh) as session:
        board = _Board()
        if config.once:
            _fetch(session, config.keys, config.timeout_s, board)
            models, statuses = board.snapshot()
            if not models:
                print(f"{PROG}: no model answered under {config.keys}", file=sys.stderr)
                return 1
            _draw(out, render(models, statuses, time.time(), width=_width(out)))
            return 0
        wanted = zenoh.KeyExpr(config.keys)

        def on_sample(sample) -> None:  # only model and status keys: sample batches are binary
            if wanted.intersects(sample.key_expr):
                board.take(str(sample.key_expr), sample.payload.to_bytes())

        subscribers = [session.declare_subscriber(keys, on_sample) for keys in (MODEL_KEYS, STATUS_KEYS)]
        _fetch(session, config.keys, config.timeout_s, board)
        while not stop.is_set():
            models, statuses = board.snapshot()
            _draw(out, render(models, statuses, time.time(), width=_width(out)) if models
                  else f"(no models under {config.keys} yet)")
            stop.wait(config.refresh_s)
        for subscriber in subscribers:
            subscriber.undeclare()
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``servoid watch``."""
    try:
        config = from_args(argv)
    except UsageError as exc:
        return usage_failure(PROG, exc)
    stop = threading.Event()
    try:
        with stop_on_signals(stop):
            return run_watch(config, stop)
    except zenoh.ZError as exc:
        print(f"{PROG}: cannot reach the bus: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
