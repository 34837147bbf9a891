"""Speed and accuracy benchmark of servoid's correlation-function identifier.

    python benchmarks/bench_identify.py [--quick] [--json FILE] [--seed S]

One run, one seeded servo data set (``servoid.sim.plant("servo")``), four parts:

1. identification time at N = 1e5: ``identify_correlations`` alone and the full ``identify``;
2. streaming ``CorrelationAccumulator`` throughput (100 lags) for several block sizes;
3. peers: SIPPY's N4SID / MOESP / PARSIM-K on the same data (optional ``sippy_unipi``);
4. frequency-response error vs N over 8 seeds, ``corr`` against our open-loop PO-MOESP.

The table goes to stdout, progress to stderr. Times are ``time.perf_counter`` medians after one
untimed warm-up call; ratios compare medians measured in this same run.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import scipy

from servoid.core import (CorrConfig, CorrelationAccumulator, Model, Signals, correlations,
                          frequency_response_error, identify, identify_correlations)
from servoid.sim import plant, simulate_closed_loop

N_SAMPLES = 100_000
ORDER, HORIZON = 2, 10
STREAM_LAGS = (-10, 89)  # 100 lags
STREAM_SAMPLES = 1_000_000
BLOCK_SIZES = (256, 1024, 8192, 65536)
FORGETTING, FORGETTING_BLOCK = 0.9999, 8192
SIPPY_METHODS = ("N4SID", "MOESP", "PARSIM-K")
ERROR_SIZES = (5_000, 20_000, 80_000)

TARGET_CORR_ONLY_MS = 20.0
TARGET_IDENTIFY_MS = 60.0
TARGET_STREAM_SPS = 5e6
TARGET_PEER_RATIO = 50.0


def progress(message: str) -> None:
    print(f"[bench] {message}", file=sys.stderr, flush=True)


def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def timed(fn, repeats: int) -> dict:
    """Median and min wall time [s] of ``fn()`` over ``repeats`` calls after one warm-up call."""
    result = fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "repeats": repeats,
            "result": result}


def strip_result(t: dict) -> dict:
    return {k: v for k, v in t.items() if k != "result"}


# --- machine ------------------------------------------------------------------------------------
def machine_info() -> dict:
    info = {"python": platform.python_version(), "platform": platform.platform(),
            "nproc": os.cpu_count(), "affinity": len(os.sched_getaffinity(0)),
            "numpy": np.__version__, "scipy": scipy.__version__, "cpu": platform.processor() or "?",
            "loadavg_at_start": [round(v, 2) for v in os.getloadavg()]}
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
    try:
        from threadpoolctl import threadpool_info

        info["blas"] = [f"{p.get('internal_api')} {p.get('version')} threads={p.get('num_threads')}"
                        for p in threadpool_info()]
    except ImportError:
        info["blas"] = ["threadpoolctl not installed"]
    info["sippy"] = sippy_version()
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        root = Path(__file__).resolve().parent.parent
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                              text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        info["git"] = head + (" (uncommitted changes)" if dirty else "")
    return info


def sippy_version() -> str | None:
    try:
        from importlib.metadata import version

        import sippy_unipi  # noqa: F401
        return version("sippy_unipi")
    except ImportError:
        return None


# --- 1. identification time ---------------------------------------------------------------------
def bench_identify(spec, signals: Signals, repeats: int) -> dict:
    config = CorrConfig(horizon=HORIZON, order=ORDER)
    tau0, tau1 = config.lag_window(1, 1, 1)
    progress(f"1/4 identify: {repeats} repeats each, lags [{tau0}, {tau1}]")
    corr_t = timed(lambda: correlations(signals, tau0, tau1), repeats)
    only = timed(lambda: identify_correlations(corr_t["result"], config), repeats)
    full = timed(lambda: identify(signals, order=ORDER, horizon=HORIZON, trust=None), repeats)
    return {
        "lags": [tau0, tau1],
        "correlations": strip_result(corr_t),
        "identify_correlations": {**strip_result(only), "target_ms": TARGET_CORR_ONLY_MS,
                                  "pass": only["median_s"] * 1e3 <= TARGET_CORR_ONLY_MS},
        "identify": {**strip_result(full), "target_ms": TARGET_IDENTIFY_MS,
                     "pass": full["median_s"] * 1e3 <= TARGET_IDENTIFY_MS,
                     "error": frequency_response_error(full["result"], spec.truth)},
    }


# --- 2. streaming accumulator -------------------------------------------------------------------
def push_all(r, u, y, block: int, forgetting: float | None, ts: float) -> CorrelationAccumulator:
    acc = CorrelationAccumulator(*STREAM_LAGS, n_r=1, n_u=1, n_y=1, ts=ts, forgetting=forgetting)
    for k in range(0, len(r), block):
        acc.push(r[k:k + block], u[k:k + block], y[k:k + block])
    return acc


def bench_stream(signals: Signals, repeats: int) -> list[dict]:
    """The N = 1e5 record replayed to ~1e6 samples, pushed in blocks (one segment)."""
    reps = -(-STREAM_SAMPLES // signals.n_samples)
    full = [np.tile(a, (reps, 1)) for a in (signals.r, signals.u, signals.y)]
    rows = []
    cases = [(b, None) for b in BLOCK_SIZES] + [(FORGETTING_BLOCK, FORGETTING)]
    for i, (block, forgetting) in enumerate(cases, 1):
        n = STREAM_SAMPLES // block * block
        r, u, y = (a[:n] for a in full)
        progress(f"2/4 stream {i}/{len(cases)}: block {block}, forgetting {forgetting}, "
                 f"{n} samples x {repeats}")
        t = timed(lambda: push_all(r, u, y, block, forgetting, signals.ts), repeats)
        got = t["result"].correlations()
        want = correlations(Signals(r=r, u=u, y=y, ts=signals.ts), *STREAM_LAGS, forgetting=forgetting)
        deviation = float(np.abs(got.r_yr - want.r_yr).max() / np.abs(want.r_yr).max())
        sps = n / t["median_s"]
        rows.append({"block": block, "forgetting": forgetting, "samples": n, **strip_result(t),
                     "samples_per_s": sps, "best_samples_per_s": n / t["min_s"],
                     "rel_dev_vs_batch": deviation, "target_sps": TARGET_STREAM_SPS,
                     "pass": sps >= TARGET_STREAM_SPS})
    return rows


# --- 3. peers -----------------------------------------------------------------------------------
def sippy_identify(method: str, y: np.ndarray, u: np.ndarray, ts: float) -> tuple[Model, str]:
    """SIPPY on ``y (n_y, N)``, ``u (n_u, N)`` — the orientation it documents; stdout captured."""
    from sippy_unipi import system_identification

    chatter = io.StringIO()
    with contextlib.redirect_stdout(chatter):
        sys_id = system_identification(y, u, method, centering="None", tsample=ts, SS_f=HORIZON,
                                       SS_p=HORIZON, SS_fixed_order=ORDER, SS_D_required=False)
    model = Model(sys_id.A, sys_id.B, sys_id.C, sys_id.D, ts, method=f"sippy-{method}")
    return model, chatter.getvalue().strip()


def bench_peers(spec, signals: Signals, repeats: int, ours: dict) -> dict:
    out = {"sippy": sippy_version(), "rows": []}
    progress(f"3/4 peers: our moesp x {repeats}")
    moesp = timed(lambda: identify(signals, order=ORDER, horizon=HORIZON, method="moesp", trust=None), repeats)
    out["rows"].append({"method": "servoid corr (identify)", **strip_result(ours["identify"])})
    out["rows"].append({"method": "servoid moesp", **strip_result(moesp),
                        "error": frequency_response_error(moesp["result"], spec.truth)})
    if out["sippy"] is None:
        return out
    # Centred outside the timing (SIPPY's own "MeanVal" centring is a per-sample Python loop).
    y = np.ascontiguousarray((signals.y - signals.y.mean(axis=0)).T)
    u = np.ascontiguousarray((signals.u - signals.u.mean(axis=0)).T)
    for method in SIPPY_METHODS:
        progress(f"3/4 peers: SIPPY {method} x {repeats} (+1 warm-up)")
        row = {"method": f"SIPPY {method}"}
        try:
            t = timed(lambda: sippy_identify(method, y.copy(), u.copy(), signals.ts), repeats)
        except (Exception, SystemExit) as exc:  # SIPPY calls sys.exit on bad options
            row["failed"] = f"{type(exc).__name__}: {exc}"
        else:
            model, chatter = t["result"]
            row.update(strip_result(t), error=frequency_response_error(model, spec.truth))
            if chatter:
                row["stdout"] = chatter[:200]
        out["rows"].append(row)
    n4sid = next((r for r in out["rows"] if r["method"] == "SIPPY N4SID" and "error" in r), None)
    if n4sid:
        ratio = n4sid["median_s"] / ours["identify"]["median_s"]
        lower = ours["identify"]["error"] < n4sid["error"]
        out["n4sid_over_identify"] = {"ratio": ratio, "target": TARGET_PEER_RATIO, "lower_error": lower,
                                      "pass": ratio >= TARGET_PEER_RATIO and lower}
    return out


# --- 4. error vs N ------------------------------------------------------------------------------
def bench_error_vs_n(spec, seed: int, seeds: int) -> list[dict]:
    rows = []
    for n in ERROR_SIZES:
        progress(f"4/4 error vs N: N = {n}, {seeds} seeds")
        errs = {"corr": [], "moesp": []}
        for k in range(seeds):
            data = simulate_closed_loop(spec, n, np.random.default_rng(seed + k)).signals
            for method in errs:
                model = identify(data, order=ORDER, horizon=HORIZON, method=method, trust=None)
                errs[method].append(frequency_response_error(model, spec.truth))
        rows.append({"n": n, "seeds": seeds, **{f"{m}_median": statistics.median(e) for m, e in errs.items()},
                     **{f"{m}_all": e for m, e in errs.items()}})
    return rows


# --- report -------------------------------------------------------------------------------------
def finite_or_none(obj):
    """``obj`` with non-finite floats as ``None`` (strict JSON)."""
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def ms(seconds: float) -> str:
    return f"{seconds * 1e3:10.2f}"


def print_report(res: dict) -> None:
    m = res["machine"]
    print("servoid identification benchmark")
    print(f"  machine : {m['cpu']}, nproc {m['nproc']} (affinity {m['affinity']}), {m['platform']}")
    print(f"  python {m['python']}, numpy {m['numpy']}, scipy {m['scipy']}, sippy_unipi {m['sippy']}")
    for line in m["blas"]:
        print(f"  blas    : {line}")
    print(f"  git     : {m.get('git', '?')}; load average at start {m['loadavg_at_start']}")
    print(f"  data    : plant 'servo', seed {res['seed']}, N = {N_SAMPLES}, order {ORDER}, horizon {HORIZON}"
          f"{', --quick' if res['quick'] else ''}")

    ident = res["identify"]
    print(f"\n1. SISO identification, N = {N_SAMPLES} (lags {ident['lags']})")
    print(f"  {'what':<38}{'median ms':>10}{'min ms':>10}{'target':>10}  verdict")
    for key, label in (("correlations", "correlations (FFT), for reference"),
                       ("identify_correlations", "(a) identify_correlations alone"),
                       ("identify", "(b) identify, incl. correlations")):
        t = ident[key]
        target = f"<= {t['target_ms']:g}" if "target_ms" in t else ""
        print(f"  {label:<38}{ms(t['median_s'])}{ms(t['min_s'])}{target:>10}  "
              f"{verdict(t['pass']) if 'pass' in t else ''}")
    print(f"  repeats {ident['identify']['repeats']}; frequency-response error of (b): {ident['identify']['error']:.4f}")

    print(f"\n2. CorrelationAccumulator, lags {list(STREAM_LAGS)} (100), n_r = n_u = n_y = 1")
    print(f"  {'block':>7} {'forgetting':>10} {'samples':>9} {'Msamples/s':>11} {'best':>7} "
          f"{'|dR|/|R| vs batch':>18}  target >= {TARGET_STREAM_SPS / 1e6:g}M")
    for row in res["stream"]:
        print(f"  {row['block']:>7} {str(row['forgetting'] or '-'):>10} {row['samples']:>9} "
              f"{row['samples_per_s'] / 1e6:>11.2f} {row['best_samples_per_s'] / 1e6:>7.2f} "
              f"{row['rel_dev_vs_batch']:>18.1e}  {verdict(row['pass'])}")
    print(f"  median over {res['stream'][0]['repeats']} repeats; the N = {N_SAMPLES} record replayed")

    peers = res["peers"]
    print(f"\n3. Peers on the same N = {N_SAMPLES} data (order {ORDER}, f = p = {HORIZON}, D = 0)")
    if peers["sippy"] is None:
        print("  SIPPY (sippy_unipi) is not importable: SIPPY rows skipped "
              "(pip install -e '.[bench]')")
    print(f"  {'method':<26}{'median ms':>10}{'min ms':>10}{'rel. FR error':>15}")
    for row in peers["rows"]:
        if "failed" in row:
            print(f"  {row['method']:<26} failed: {row['failed']}")
            continue
        print(f"  {row['method']:<26}{ms(row['median_s'])}{ms(row['min_s'])}{row['error']:>15.4f}"
              f"{'  (stdout: ' + row['stdout'][:60] + ')' if 'stdout' in row else ''}")
    if "n4sid_over_identify" in peers:
        r = peers["n4sid_over_identify"]
        print(f"  speed ratio SIPPY N4SID / servoid identify: {r['ratio']:.0f}x (target >= {r['target']:g}x), "
              f"lower error: {'yes' if r['lower_error'] else 'no'}  {verdict(r['pass'])}")

    rows = res["error_vs_n"]
    seeds = f"{res['seed']}..{res['seed'] + rows[0]['seeds'] - 1}"
    print(f"\n4. Median frequency-response error over {rows[0]['seeds']} seeds ({seeds}), order {ORDER}")
    print(f"  {'N':>7}{'corr':>10}{'moesp':>10}")
    for row in rows:
        print(f"  {row['n']:>7}{row['corr_median']:>10.4f}{row['moesp_median']:>10.4f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats (< 1 min)")
    parser.add_argument("--json", metavar="FILE", help="also write all figures as JSON")
    parser.add_argument("--seed", type=int, default=1, help="seed of the N = 1e5 data set (default 1)")
    args = parser.parse_args(argv)

    id_repeats, stream_repeats, peer_repeats, seeds = (20, 3, 1, 8) if args.quick else (50, 7, 5, 8)
    spec = plant("servo")
    t_start = time.perf_counter()
    progress(f"simulating N = {N_SAMPLES}, seed {args.seed}")
    signals = simulate_closed_loop(spec, N_SAMPLES, np.random.default_rng(args.seed)).signals
    res = {"seed": args.seed, "quick": args.quick, "machine": machine_info()}
    res["identify"] = bench_identify(spec, signals, id_repeats)
    res["stream"] = bench_stream(signals, stream_repeats)
    res["peers"] = bench_peers(spec, signals, peer_repeats, res["identify"])
    res["error_vs_n"] = bench_error_vs_n(spec, args.seed, seeds)
    res["wall_s"] = time.perf_counter() - t_start
    print_report(res)
    print(f"\n  total wall time {res['wall_s']:.1f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(finite_or_none(res), indent=2, allow_nan=False) + "\n")
        progress(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
