"""``servoid paper montecarlo`` and ``servoid paper table1``: the paper's studies (She & Zhao 2018, §4).

The computation is :mod:`servoid.sim.studies.paper`; this module parses options, shows progress (tqdm on
stderr), and has the figures drawn (matplotlib, Agg) and the rerun recording written through
:mod:`servoid.sim.studies.recording`; the figures are :mod:`servoid.sim.studies.figures`. ``docs/REPORT.md`` shows the results and how they regenerate.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

from servoid.edge.cli import CommandParser, parse_command



def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _progress_bar(total: int, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, mininterval=1.0, dynamic_ncols=True, leave=True)


# --- montecarlo ---------------------------------------------------------------------------------


def montecarlo_main(argv: list[str] | None = None) -> int:
    from servoid.sim.studies import figures, paper

    parser = CommandParser(prog="servoid paper montecarlo",
                     description="The paper's Monte Carlo study on the induction motor (Figs. 3-9): Bode amplitude "
                                 "and pole figures (PNG), summary.json, montecarlo.rrd and a markdown table.")
    parser.add_argument("--runs", type=_positive_int, default=50, help="Monte Carlo runs; run k uses seed k (50)")
    parser.add_argument("--out", type=Path, default=Path("paper-montecarlo"), help="output folder")
    parser.add_argument("--methods", nargs="+", default=list(paper.MC_METHODS), metavar="METHOD",
                        help=f"methods (space or comma separated; default {' '.join(paper.MC_METHODS)})")
    parser.add_argument("--samples", type=_positive_int, default=paper.MC_SAMPLES,
                        help=f"samples per run (default {paper.MC_SAMPLES})")
    parser.add_argument("--no-rrd", action="store_true", help="do not write the rerun recording")
    args = parse_command(parser, argv)
    if isinstance(args, int):
        return args
    methods = [m for item in args.methods for m in item.split(",") if m]
    bad = [m for m in methods if m not in paper.MC_METHODS]
    if bad or not methods:
        print(f"servoid paper montecarlo: error: unknown method(s) {', '.join(bad) or '(none)'}; choose from "
              f"{', '.join(paper.MC_METHODS)}", file=sys.stderr)
        return 2
    methods = list(dict.fromkeys(methods))
    out: Path = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"servoid paper montecarlo: error: cannot create {out}: {exc.strerror or exc}", file=sys.stderr)
        return 2

    bar = _progress_bar(args.runs * len(methods), "montecarlo")
    try:
        result = paper.monte_carlo(args.runs, samples=args.samples, methods=methods,
                                   progress=lambda text: (bar.set_postfix_str(text, refresh=False), bar.update(1)))
    finally:
        bar.close()
    summary = result.summary()
    files = figures.write_montecarlo_figures(result, out)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, allow_nan=False) + "\n")
    table = result.markdown_table()
    (out / "summary.md").write_text(table + "\n")
    files += [out / "summary.json", out / "summary.md"]
    if not args.no_rrd:
        try:
            from servoid.sim.studies.recording import write_montecarlo_recording

            files.append(write_montecarlo_recording(
                out / "montecarlo.rrd", freqs_hz=result.freqs_hz, truth_amplitude=result.truth_amplitude,
                truth_poles=result.truth_poles, amplitudes={m: r.amplitude for m, r in result.methods.items()},
                poles={m: r.poles for m, r in result.methods.items()},
                fr_error={m: r.fr_error for m, r in result.methods.items()},
                pole_error={m: r.pole_error for m, r in result.methods.items()}))
        except (ImportError, OSError) as exc:
            print(f"servoid paper montecarlo: rerun recording skipped ({exc})", file=sys.stderr)
    print(table)
    print(f"\nwall time {result.seconds:.1f} s; wrote {', '.join(str(f) for f in files)}")
    return 0


# --- table1 -------------------------------------------------------------------------------------


def table1_main(argv: list[str] | None = None) -> int:
    from servoid.sim.studies import figures, paper

    parser = CommandParser(prog="servoid paper table1",
                     description="The paper's Table 1: Rr and Lm errors after the speed step 750 -> 1200 r/min at "
                                 "t = 8 s, streaming identification, next to the paper's values.")
    parser.add_argument("--json", action="store_true",
                        help='print only {"t": [...], "rr_error_pct": [...], "lm_error_pct": [...]}')
    parser.add_argument("--seed", type=int, default=0, help="seed of the (first) run (default 0)")
    parser.add_argument("--seeds", type=_positive_int, default=1,
                        help="runs (seeds seed..seed+K-1); K > 1 reports the median |error| (default 1)")
    parser.add_argument("--strategy", choices=paper.STRATEGIES, default="restart",
                        help="accumulator at the step: restart (default), forgetting (memory 2 s) or none")
    parser.add_argument("--sensor-noise", type=_positive_float, default=None, metavar="AMPS",
                        help="current-sensor noise std [A] (default: the Monte Carlo plant's 0.05)")
    parser.add_argument("--horizon", type=_positive_int, default=paper.TABLE1_HORIZON,
                        help=f"horizon f of the correlation method (default {paper.TABLE1_HORIZON})")
    parser.add_argument("--plot", type=Path, default=None, metavar="PNG",
                        help="also draw the errors against time next to the paper's and the bound")
    parser.add_argument("--through-service", action="store_true",
                        help="run it through the service's streaming pipeline (template induction-motor: "
                             "Rr, Lm with 95 %% intervals; ≈ 3 min per seed)")
    args = parse_command(parser, argv)
    if isinstance(args, int):
        return args
    if args.horizon < 5:
        print("servoid paper table1: error: --horizon must be >= 5 (order 4 < horizon)", file=sys.stderr)
        return 2
    config = paper.Table1Config(seed=args.seed, strategy=args.strategy, output_noise_std=args.sensor_noise,
                                horizon=args.horizon)
    bar = _progress_bar(args.seeds * len(config.times), "table1") if args.seeds > 1 or args.through_service else None
    tick = None if bar is None else (lambda _t: bar.update(1))
    try:
        if args.through_service:
            from servoid.table1_service import table1_through_service

            results = [table1_through_service(dataclasses.replace(config, seed=config.seed + i), progress=tick)
                       for i in range(args.seeds)]
        else:
            results = paper.table1_study(args.seeds, config, progress=tick)
    finally:
        if bar is not None:
            bar.close()
    rr_all = np.array([r.rr_error_pct for r in results])
    lm_all = np.array([r.lm_error_pct for r in results])
    rr, lm = np.median(rr_all, axis=0), np.median(lm_all, axis=0)
    contract = {"t": results[0].contract()["t"], "rr_error_pct": [_num(v) for v in rr],
                "lm_error_pct": [_num(v) for v in lm]}
    ts = paper.induction_motor_spec().ts
    samples = [round((t - config.t_step) / ts) for t in contract["t"]]
    crb = [paper.rr_lm_information(n, output_noise_std=args.sensor_noise,
                                   omega_r=paper.rpm_to_rad_s(config.speed_after_rpm)) for n in samples]
    if args.plot is not None:
        try:
            figures.plot_table1(args.plot, contract, rr_all, lm_all, crb)
        except OSError as exc:
            print(f"servoid paper table1: error: cannot write {args.plot}: {exc.strerror or exc}", file=sys.stderr)
            return 2
    if args.json:
        print(json.dumps(contract))
        return 0
    ref = paper.PAPER_TABLE1
    noise = results[0].config.output_noise_std
    noise = paper.induction_motor_spec().output_noise_std if noise is None else noise
    many = args.seeds > 1
    what = (f"seed {args.seed}" if not many else
            f"median |error| of seeds {args.seed}..{args.seed + args.seeds - 1}")
    path = "through the service's pipeline, template induction-motor" if args.through_service else "plain"
    print(f"Table 1: speed step {config.speed_before_rpm:g} -> {config.speed_after_rpm:g} r/min at "
          f"t = {config.t_step:g} s, strategy {config.strategy}, corr horizon {config.horizon}, order {config.order}, "
          f"sensor noise {noise:g} A; {what}; {path}")
    print("errors in %; CRB = Cramer-Rao bound (1 sigma) of r-based estimators for the data since the step\n")
    p90 = " Rr p90 | Lm p90 |" if many else ""
    print(f"| t [s] | samples | Rr error | paper Rr | Rr CRB | Lm error | paper Lm | Lm CRB |{p90}")
    print("|---|---|---|---|---|---|---|---|" + ("---|---|" if many else ""))
    for i, t in enumerate(contract["t"]):
        extra = (f" {_fmt(np.percentile(rr_all[:, i], 90))} | {_fmt(np.percentile(lm_all[:, i], 90))} |"
                 if many else "")
        print(f"| {t:g} | {samples[i]} | {_fmt(rr[i])} | {ref['rr_error_pct'][i]:.3f} | {crb[i]['rr_std_pct']:.3f} | "
              f"{_fmt(lm[i])} | {ref['lm_error_pct'][i]:.3f} | {crb[i]['lm_std_pct']:.3f} |{extra}")
    if not many and results[0].rr_interval:
        print("\n95 % intervals (service path):")
        for i, t in enumerate(contract["t"]):
            (rr_lo, rr_hi), (lm_lo, lm_hi) = results[0].rr_interval[i], results[0].lm_interval[i]
            print(f"  t = {t:g} s: Rr {results[0].rr[i]:.3f} [{rr_lo:.3f}, {rr_hi:.3f}] ohm (true {paper.MOTOR['Rr']:g}), "
                  f"Lm {results[0].lm[i]:.4f} [{lm_lo:.4f}, {lm_hi:.4f}] H (true {paper.MOTOR['Lm']:g}); "
                  f"{results[0].status[i]}")
    wall = sum(r.seconds for r in results)
    print(f"\nwall time {wall:.1f} s")
    return 0


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _fmt(v: float) -> str:
    return f"{v:.3f}" if math.isfinite(v) else "failed"
