"""``servoid identify FILE …`` — identify an actuator model from a data file.

Exit status: 0 with an ``ok`` model; 2 for bad input or a model whose status is not ``ok``
(one line on stderr; with ``--json`` the model object, status and message included, still goes to stdout).
With ``--template``, a template that does not fit an ``ok`` model is said on stderr too (exit 0: the model
itself is usable; ``physical.status`` says whether its parameters are).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

from servoid.core import METHODS, DataShapeError, Signals, frequency_response_error, identify
from servoid.core.identify import correlation_fit
from servoid.core.lti import pole_distance, pole_spreads
from servoid.core.errors import UsageError
from servoid.core.model import Model, model_json
from servoid.core.physical import check_template
from servoid.core.trust import band_coverage

from servoid.edge.cli import CommandParser, parse_command, usage_failure
from servoid.edge.files import DataFileError, load_signals

PROG = "servoid identify"


def _names(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected comma-separated column names")
    return names


def _int_at_least(text: str, least: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}, got {text!r}") from None
    if value < least:
        raise argparse.ArgumentTypeError(f"{what}, got {value}")
    return value


def _order(text: str) -> int | str:
    return text if text == "auto" else _int_at_least(text, 1, "order must be a positive integer or 'auto'")


#: The latest ``--window`` end [s] (a year: past it, sample indices computed from it overflow).
MAX_WINDOW_S = 3.2e7


def _window(text: str) -> tuple[float, float]:
    try:
        start, end = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"window must be START:END in seconds, got {text!r}") from None
    if not 0 <= start < end <= MAX_WINDOW_S:  # also refuses inf and nan
        raise argparse.ArgumentTypeError(f"window needs 0 <= START < END <= {MAX_WINDOW_S:g} s, got {text!r}")
    return start, end


def _template(text: str) -> str:
    try:
        check_template(text)
    except DataShapeError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _fix(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        number = float(value)
    except ValueError:
        number = float("nan")
    if not sep or not name.strip() or not math.isfinite(number):
        raise argparse.ArgumentTypeError(f"--fix needs NAME=VALUE with a finite number, got {text!r}")
    return name.strip(), number


def _horizon(text: str) -> int:
    return _int_at_least(text, 2, "horizon must be an integer >= 2")


def _fraction(text: str) -> float:
    value = float(text)
    if not 0 <= value < 1:
        raise argparse.ArgumentTypeError(f"holdout must be in [0, 1), got {value}")
    return value


@dataclass(frozen=True, slots=True)
class IdentifyArgs:
    file: Path
    r: list[str]
    u: list[str]
    y: list[str]
    ts: float | None
    order: int | str
    horizon: int | None
    method: str
    mapping: Path | None
    json: bool
    estimate_d: bool
    holdout: float
    truth: Path | None
    actuator: str | None = None
    window: tuple[float, float] | None = None
    template: str | None = None
    fixed: tuple[tuple[str, float], ...] = ()

    @classmethod
    def from_args(cls, argv: list[str] | None) -> "IdentifyArgs | int":
        """The arguments, or the exit status after a usage error or ``--help``."""
        p = CommandParser(prog=PROG, description=__doc__.splitlines()[0])
        p.add_argument("file", type=Path, help=".csv (header row), .npz, or a recorded log (.tlog, PX4 .ulg, "
                                               "ArduPilot .bin, CAN .log/.asc/.blf) with --mapping")
        p.add_argument("--r", type=_names, default=["r"], help="exogenous excitation column(s) [r]")
        p.add_argument("--u", type=_names, default=["u"], help="plant input column(s) [u]")
        p.add_argument("--y", type=_names, default=["y"], help="plant output column(s) [y]")
        p.add_argument("--ts", type=float, default=None, help="sample period [s] (default: from column t)")
        p.add_argument("--order", type=_order, default="auto", help="model order or 'auto' [auto]")
        p.add_argument("--horizon", type=_horizon, default=None,
                       help="Hankel block rows f [chosen from the data with the order, by held-out prediction]")
        p.add_argument("--method", choices=METHODS, default="corr", help="identification method [corr]")
        p.add_argument("--mapping", type=Path, default=None, help="mapping TOML (for recorded logs)")
        p.add_argument("--json", action="store_true", help="print exactly one servoid.model/1 JSON object")
        p.add_argument("--estimate-d", action="store_true", help="estimate the feedthrough D (default D = 0)")
        p.add_argument("--holdout", type=_fraction, default=0.0,
                       help="fraction of samples at the end kept out of identification to validate on [0]")
        p.add_argument("--truth", type=Path, default=None, help="true model JSON to compare with")
        p.add_argument("--window", type=_window, default=None, metavar="START:END",
                       help="use only this part of the data [s from the first sample; gaps not counted]")
        p.add_argument("--actuator", default=None, metavar="VEHICLE/NAME",
                       help="which mapped actuator of a recorded log (default: the mapping's first)")
        p.add_argument("--template", type=_template, default=None, metavar="NAME|auto",
                       help="fit a physical template (delay, time constants, gains with 95 %% intervals); "
                            "'auto' picks by held-out fit; servoid templates lists them")
        p.add_argument("--fix", type=_fix, action="append", default=[], metavar="NAME=VALUE",
                       help="a known template parameter, held fixed (repeatable; SI units)")
        a = parse_command(p, argv)
        if isinstance(a, int):
            return a
        try:
            if a.fix and a.template is None:
                raise UsageError("--fix needs --template NAME (the parameters are the template's)")
            if a.template is not None and a.method != "corr":
                raise UsageError("--template needs --method corr")
            if a.template is not None:
                check_template(a.template, dict(a.fix))
        except (UsageError, DataShapeError) as exc:
            return usage_failure(PROG, exc)
        return cls(a.file, a.r, a.u, a.y, a.ts, a.order, a.horizon, a.method, a.mapping, a.json,
                   a.estimate_d, a.holdout, a.truth, a.actuator, a.window, a.template, tuple(a.fix))


LOG_SUFFIXES = (".tlog", ".ulg", ".bin", ".log", ".asc", ".blf")


def _load(args: IdentifyArgs) -> Signals:
    if args.file.suffix.lower() in LOG_SUFFIXES:
        if args.mapping is None:
            raise DataFileError(f"{args.file}: a recorded log needs --mapping MAPPING.toml")
        from servoid.drivers.files.offline import load_log_signals  # the log readers stay behind this import

        return load_log_signals(args.file, args.mapping, args.actuator)
    if args.actuator is not None:
        raise DataFileError(f"{args.file}: --actuator selects a mapped actuator of a recorded log; "
                            "use --r/--u/--y here")
    return load_signals(args.file, r=args.r, u=args.u, y=args.y, ts=args.ts)


def _read_truth(path: Path) -> Model:
    try:
        return Model.from_json(path.read_text())
    except OSError as exc:
        raise DataFileError(f"{path}: cannot read truth file ({exc.strerror})") from None


def run(args: IdentifyArgs) -> tuple[Model, dict]:
    """Identify and validate; returns the model (fit filled in) and a comparison with the truth."""
    signals = _load(args)
    if args.window is not None:
        start, end = (int(round(t / signals.ts)) for t in args.window)
        if start >= signals.n_samples:
            raise DataFileError(f"{args.file}: --window starts after the data ({signals.n_samples * signals.ts:g} s)")
        signals = signals[start:end]
    estimation, validation = signals.split(1 - args.holdout) if args.holdout else (signals, None)
    model = identify(estimation, order=args.order, method=args.method, horizon=args.horizon,
                     estimate_d=args.estimate_d, template=args.template, fixed_params=dict(args.fixed) or None)
    if model.order and validation is not None and args.method == "corr":
        fit = dict(model.fit, holdout_correlation_fit_pct=correlation_fit(model, validation))
        model = model.with_(fit=fit)
    comparison = {}
    if args.truth is not None:
        truth = _read_truth(args.truth)
        if (truth.n_y, truth.n_u) != (model.n_y, model.n_u):
            raise DataFileError(f"{args.truth}: the true model has {truth.n_y}x{truth.n_u} channels, the data "
                                f"{model.n_y}x{model.n_u}")
        comparison = {"truth_poles": [[p.real, p.imag] for p in truth.poles()]}
        if model.order:
            comparison["frequency_response_error"] = frequency_response_error(model.with_(status="ok"), truth)
            comparison["pole_distance"] = pole_distance(model.with_(status="ok"), truth)
        if model.uncertainty is not None:
            comparison["band_coverage"] = band_coverage(model.uncertainty, truth)
    return model, comparison


def _report(model: Model, comparison: dict, args: IdentifyArgs) -> str:
    lines = [f"{args.file}: method {model.method}, status {model.status}"]
    if model.message:
        lines.append(f"  {model.message}")
    if not model.ok and model.order:
        lines.append("  (the model below is for inspection only: do not use it)")
    sv = ", ".join(f"{s:.3g}" for s in model.singular_values[:12])
    if sv:
        lines.append(f"singular values: {sv}{' …' if len(model.singular_values) > 12 else ''}")
    st = model.structure
    if st is not None:
        lines.append(f"structure: horizon {st.horizon}, order {st.order} ({st.selection}: {st.reason})")
    if model.order:
        lines.append(f"order {model.order}, ts {model.ts:g} s")
        for ps, sd in pole_spreads(model):
            spread = "" if sd is None else f" ± {2 * sd[0]:.5f}{'' if ps.z.imag == 0 else f' ± {2 * sd[1]:.5f}j'}"
            lines.append(f"  pole {ps.z.real:+.5f}{ps.z.imag:+.5f}j{spread}  {ps.describe()}")
        for name, value in model.fit.items():
            label = {"correlation_fit_pct": "correlation_fit_pct (in-sample)",
                     "holdout_fit_pct": "holdout_fit_pct (held-out blocks)"}.get(name, name)
            lines.append(f"{label}: {value:.1f}")
        band = model.uncertainty
        if band is not None:
            lines.append(f"95 % band: ±{band.width_db:.2f} dB, ±{band.width_deg:.1f}° (median over "
                         f"{band.freq_hz[0]:.3g}–{band.freq_hz[-1]:.3g} Hz where the gain is within 40 dB of its peak; "
                         f"{band.method})")
        lines += _meaning_lines(model)
    elif model.physical is not None:
        lines.append(f"template {model.physical.template}: {model.physical.status}: {model.physical.message}")
    if comparison:
        for p in comparison["truth_poles"]:
            if p[1] >= 0:
                lines.append(f"  true pole {p[0]:+.5f}{p[1]:+.5f}j")
        if "frequency_response_error" in comparison:
            lines.append(f"frequency-response error vs truth: {comparison['frequency_response_error']:.4f}")
        if "band_coverage" in comparison:
            lines.append(f"truth inside the 95 % band at {100 * comparison['band_coverage']:.0f} % of its frequencies")
    return "\n".join(lines)


def _meaning_lines(model: Model) -> list[str]:
    """Bandwidth and phase delay of every channel, then the template's parameters (values [95 % interval])."""
    lines = []
    for ch in model.characteristics:
        pair = f" y{ch.channel[0] + 1}/u{ch.channel[1] + 1}" if model.n_u * model.n_y > 1 else ""
        ints = f", {ch.integrators} integrator{'s' if ch.integrators > 1 else ''} removed" if ch.integrators else ""
        lines.append(f"bandwidth{pair} (-3 dB{ints}): {ch.bandwidth_hz.describe()}; "
                     f"phase delay there: {ch.phase_delay_s.describe()}")
    ph = model.physical
    if ph is not None:
        fit = f"held-out fit {ph.holdout_fit_pct:.1f} %" if math.isfinite(ph.holdout_fit_pct) else "no held-out fit"
        lines.append(f"template {ph.template}: {ph.status} ({fit}"
                     + (f", inside the band at {ph.inside_band_pct:.0f} % of frequencies" if
                        math.isfinite(ph.inside_band_pct) else "") + ")")
        if ph.reason and ph.reason != "asked for":
            lines.append(f"  {ph.reason}")
        if ph.message:
            lines.append(f"  {ph.message}")
        for name, est in ph.params.items():
            how = " (fixed)" if name in ph.fixed else ""
            lines.append(f"  {name:<8} {est.describe()}{how}  {est.description}")
    return lines


def main(argv: list[str] | None = None) -> int:
    args = IdentifyArgs.from_args(argv)
    if isinstance(args, int):
        return args
    try:
        model, comparison = run(args)
    except (DataShapeError, DataFileError) as exc:
        return usage_failure(PROG, exc)
    if args.json:
        obj = model.to_dict()
        if comparison:
            obj["truth_comparison"] = comparison
        print(model_json(obj))
    else:
        print(_report(model, comparison, args))
    if not model.ok:
        print(f"servoid identify: {model.status}: {model.message}", file=sys.stderr)
        return 2
    if model.physical is not None and not model.physical.ok:
        print(f"servoid identify: template {model.physical.template}: {model.physical.status}: "
              f"{model.physical.message}", file=sys.stderr)
    return 0
