"""Peer benchmark across N: time and error of servoid's methods, SIPPY and nfoursid on the servo benchmark.

    python benchmarks/bench_peers.py [--sizes 1e3,1e4,1e5,1e6] [--json FILE] [--seed S] [--budget SECONDS]

One seeded data set per N (``servoid.sim.plant("servo")``, ``simulate_closed_loop(spec, N,
np.random.default_rng(seed))``), order 2, horizon ``f = 10`` (SIPPY ``SS_f = SS_p = 10``; nfoursid
``num_block_rows = 10``), ``D = 0`` where the method allows. **One run each** (no repeats, no
warm-up: the first SIPPY call pays for importing python-control, ~2 s, which is why its N = 1e3
time is inflated; it is marked). Figure of merit: ``frequency_response_error(model, spec.truth)``
(200 linear frequencies up to Nyquist).

Peers are optional extras, never runtime dependencies: ``sippy_unipi`` (``pip install -e '.[bench]'``)
and ``nfoursid`` (``pip install nfoursid``; it needs pandas). A peer that is not importable is
reported as such. A method whose time at the previous N, scaled as ``N^k`` (``k`` from its last two
sizes, clamped to 1–3), would exceed ``--budget`` seconds is skipped at the larger N (said in the
table), so the run stays bounded.

The table goes to stdout, progress to stderr; ``--json FILE`` writes every figure.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from servoid.core import Model, frequency_response_error, identify
from servoid.sim import plant, simulate_closed_loop

from bench_identify import finite_or_none  # same folder: benchmarks are run as scripts

ORDER, HORIZON = 2, 10
SIZES = (1_000, 10_000, 100_000, 1_000_000)
OURS = ("corr", "sopim", "simpca", "pbsid", "moesp")
SIPPY_METHODS = ("N4SID", "MOESP", "PARSIM-K")
BUDGET_S = 120.0


def progress(message: str) -> None:
    print(f"[bench_peers] {message}", file=sys.stderr, flush=True)


def _version(dist: str) -> str | None:
    try:
        from importlib.metadata import PackageNotFoundError, version
    except ImportError:  # pragma: no cover
        return None
    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def sippy_available() -> bool:
    try:
        import sippy_unipi  # noqa: F401
    except ImportError:
        return False
    return True


def nfoursid_available() -> bool:
    try:
        import nfoursid  # noqa: F401
        import pandas  # noqa: F401
    except ImportError:
        return False
    return True


def run_ours(method: str, signals) -> Model:
    return identify(signals, order=ORDER, horizon=HORIZON, method=method, trust=None)


def run_sippy(method: str, signals) -> Model:
    """SIPPY on centred ``y (n_y, N)``, ``u (n_u, N)`` (the orientation it documents); stdout captured."""
    from sippy_unipi import system_identification

    y = np.ascontiguousarray((signals.y - signals.y.mean(axis=0)).T)
    u = np.ascontiguousarray((signals.u - signals.u.mean(axis=0)).T)
    with contextlib.redirect_stdout(io.StringIO()):
        sys_id = system_identification(y, u, method, centering="None", tsample=signals.ts, SS_f=HORIZON,
                                       SS_p=HORIZON, SS_fixed_order=ORDER, SS_D_required=False)
    return Model(sys_id.A, sys_id.B, sys_id.C, sys_id.D, signals.ts, method=f"sippy-{method}")


def run_nfoursid(signals) -> Model:
    """nfoursid's N4SID (open loop) on a DataFrame of centred ``u``, ``y``; ``rank`` = order."""
    import pandas as pd
    from nfoursid.nfoursid import NFourSID

    u = signals.u - signals.u.mean(axis=0)
    y = signals.y - signals.y.mean(axis=0)
    cols_u = [f"u{i}" for i in range(u.shape[1])]
    cols_y = [f"y{i}" for i in range(y.shape[1])]
    frame = pd.DataFrame(np.hstack([u, y]), columns=cols_u + cols_y)
    ident = NFourSID(frame, output_columns=cols_y, input_columns=cols_u, num_block_rows=HORIZON)
    ident.subspace_identification()
    ss, _ = ident.system_identification(rank=ORDER)
    return Model(ss.a, ss.b, ss.c, ss.d, signals.ts, method="nfoursid")


def contenders() -> list[tuple[str, object, str | None]]:
    """``(name, fn(signals) -> Model, why-not-available)``."""
    out = [(f"servoid {m}", (lambda s, m=m: run_ours(m, s)), None) for m in OURS]
    why = None if sippy_available() else "sippy_unipi not importable (pip install -e '.[bench]')"
    out += [(f"SIPPY {m}", (lambda s, m=m: run_sippy(m, s)), why) for m in SIPPY_METHODS]
    why = None if nfoursid_available() else "nfoursid/pandas not importable (pip install nfoursid)"
    out.append(("nfoursid N4SID", run_nfoursid, why))
    return out


def _extrapolate(history: list[tuple[int, float]], n: int) -> float:
    """Time at ``n`` from the last measured ``(N, seconds)``, growing as ``N^k``: ``k`` from the last
    two sizes (clamped to [1, 3]; 1 with a single size)."""
    n1, t1 = history[-1]
    k = 1.0
    if len(history) >= 2:
        n0, t0 = history[-2]
        if t0 > 0 and t1 > 0 and n1 > n0:
            k = min(max(np.log(t1 / t0) / np.log(n1 / n0), 1.0), 3.0)
    return t1 * (n / n1) ** k


def bench(sizes, seed: int, budget: float) -> dict:
    spec = plant("servo")
    rows, last_time = [], {}
    for n in sizes:
        progress(f"N = {n}: simulating")
        signals = simulate_closed_loop(spec, n, np.random.default_rng(seed)).signals
        for name, fn, why in contenders():
            row = {"method": name, "n": n}
            if why:
                row["skipped"] = why
            elif name in last_time and _extrapolate(last_time[name], n) > budget:
                row["skipped"] = f"extrapolated {_extrapolate(last_time[name], n):.0f} s > budget {budget:g} s"
            else:
                progress(f"N = {n}: {name}")
                t0 = time.perf_counter()
                try:
                    model = fn(signals)
                except (Exception, SystemExit) as exc:  # noqa: BLE001 - SIPPY calls sys.exit on bad options
                    row["seconds"] = time.perf_counter() - t0
                    row["failed"] = f"{type(exc).__name__}: {str(exc)[:160]}"
                else:
                    row["seconds"] = time.perf_counter() - t0
                    row["status"] = model.status
                    row["error"] = frequency_response_error(model, spec.truth)
                last_time.setdefault(name, []).append((n, row["seconds"]))
            rows.append(row)
    return {"rows": rows}


def machine() -> dict:
    info = {"python": platform.python_version(), "platform": platform.platform(), "nproc": os.cpu_count(),
            "numpy": np.__version__, "sippy_unipi": _version("sippy_unipi"), "nfoursid": _version("nfoursid"),
            "loadavg_at_start": [round(v, 2) for v in os.getloadavg()]}
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
    return info


def print_table(res: dict) -> None:
    m = res["machine"]
    print("servoid peer benchmark (servo plant, order 2, horizon 10, one run each)")
    print(f"  machine: {m.get('cpu', '?')}, nproc {m['nproc']}, python {m['python']}, numpy {m['numpy']}, "
          f"sippy_unipi {m['sippy_unipi']}, nfoursid {m['nfoursid']}, load {m['loadavg_at_start']}")
    sizes = sorted({r["n"] for r in res["rows"]})
    names = list(dict.fromkeys(r["method"] for r in res["rows"]))
    cell = {(r["method"], r["n"]): r for r in res["rows"]}
    header = "| method | " + " | ".join(f"N={n:.0e} time [s] | N={n:.0e} FR error" for n in sizes) + " |"
    print("\n" + header)
    print("|---|" + "---|---|" * len(sizes))
    notes = []
    for name in names:
        parts = []
        for n in sizes:
            r = cell.get((name, n), {})
            if "skipped" in r:
                parts += ["skipped", "-"]
                notes.append(f"{name} at N={n}: {r['skipped']}")
            elif "failed" in r:
                parts += [f"{r['seconds']:.3f}", "failed"]
                notes.append(f"{name} at N={n}: {r['failed']}")
            elif "seconds" in r:
                err = r["error"]
                parts += [f"{r['seconds']:.3f}", f"{err:.3f}" if np.isfinite(err) else f"inf ({r['status']})"]
            else:
                parts += ["-", "-"]
        print(f"| {name} | " + " | ".join(parts) + " |")
    notes.append("the first SIPPY call includes importing python-control (~2 s)")
    for note in dict.fromkeys(notes):
        print(f"  note: {note}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default=",".join(str(n) for n in SIZES),
                        help="comma-separated N (default 1000,10000,100000,1000000; 1e5 notation accepted)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--budget", type=float, default=BUDGET_S,
                        help=f"skip a method whose extrapolated time exceeds this (default {BUDGET_S:g} s)")
    parser.add_argument("--json", metavar="FILE", help="also write all figures as JSON")
    args = parser.parse_args(argv)
    try:
        sizes = [int(float(s)) for s in args.sizes.split(",") if s.strip()]
    except ValueError:
        parser.error(f"--sizes must be comma-separated numbers, got {args.sizes!r}")
    if not sizes or min(sizes) < 100:
        parser.error("--sizes must be numbers >= 100")
    t0 = time.perf_counter()
    res = {"seed": args.seed, "order": ORDER, "horizon": HORIZON, "budget_s": args.budget, "machine": machine()}
    res.update(bench(sorted(sizes), args.seed, args.budget))
    res["wall_s"] = time.perf_counter() - t0
    print_table(res)
    print(f"\n  total wall time {res['wall_s']:.1f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(finite_or_none(res), indent=1, allow_nan=False) + "\n")
        progress(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
