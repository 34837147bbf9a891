"""What one judgement costs in the service (not a test): at a reused structure and with a structure search, on
20 s windows of the fleet loops of :mod:`servoid.sim.plants.fleet` (1 kHz, 20 blocks), in this process.

The structure is searched on one window and reused on ``--windows`` others (the service's judgement between two
searches: its band spans the structures the search could not tell apart, docs/trust.md §7); times are the median
and the minimum over ``--repeats`` passes (the minimum is the least disturbed by a busy machine).

``--handover`` measures instead what a judgement costs the *service* process beside its judge process (the
service's ``--judge process``): handing the window to it (pickling ≈ 1 MB of block sums through the pool's pipe,
in the pool's feeder thread), taking the model back and writing the model's JSON, as the service's CPU time
(``getrusage``: all its threads) per judgement, mean and median of ``--handovers`` judgements at a reused
structure, the service's judge process (niceness 10) on the same CPU.

    python benchmarks/bench_judgement.py                 # ≈ 30 s
    taskset -c 1 python benchmarks/bench_judgement.py --json judgement.json
    python benchmarks/bench_judgement.py --handover     # ≈ 20 s

``--every-lag`` times each reused judgement twice, one after the other in alternating order: as the service makes
it (replicates at the lags of the judged horizon, docs/resources.md) and with its replicates at every lag of the
window (the same model); it reports both medians and the median of the paired ratios.

    taskset -c 1 python benchmarks/bench_judgement.py --every-lag    # ≈ 60 s
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

from servoid.core.sliding import WindowSums, window_sums
from servoid.core.trust import identify_window, lag_window
from servoid.sim.plants.closed_loop import simulate_closed_loop
from servoid.sim.plants.fleet import fleet_plants


def timed(window: WindowSums, **kwargs) -> float:
    """Seconds of one ``identify_window`` on a fresh copy of ``window`` (no sums cached from an earlier pass)."""
    fresh = WindowSums(window.pieces, window.tau0, window.tau1, window.layout, window.ts, window._total)
    start = time.perf_counter()
    identify_window(fresh, **kwargs)
    return time.perf_counter() - start


def fleet_window(spec, seed: int) -> WindowSums:
    """A 20 s window of fleet loop ``spec`` in 20 blocks, as the service keeps it."""
    lo, hi = lag_window(1, 1, 1)
    signals = simulate_closed_loop(spec, int(round(20.0 / spec.truth.ts)), np.random.default_rng(seed)).signals
    return window_sums(signals, lo, hi, blocks=20)


def every_lag(windows: int, repeats: int) -> dict:
    """Reused judgements with replicates at the judged horizon's lags against every lag, paired (module docstring)."""
    import servoid.core.trust as trust

    own, whole = trust.lags_of, lag_window(1, 1, 1)
    out = {}
    print("loop | horizon | reused, replicates at its lags: median ms | at every lag: median ms | paired ratio")
    for spec in fleet_plants():
        chosen = [fleet_window(spec, seed) for seed in range(1, windows + 2)]
        structure = identify_window(chosen[0]).structure
        times: dict[bool, list[float]] = {True: [], False: []}
        try:
            for k in range(repeats):
                for w in chosen[1:]:
                    for every in ((True, False) if k % 2 == 0 else (False, True)):
                        trust.lags_of = (lambda *_: whole) if every else own
                        times[every].append(timed(w, structure=structure))
        finally:
            trust.lags_of = own
        ratio = float(np.median(np.array(times[False]) / np.array(times[True])))
        out[spec.name] = {"horizon": structure.horizon, "own_lags_median_ms": 1e3 * float(np.median(times[False])),
                          "every_lag_median_ms": 1e3 * float(np.median(times[True])), "paired_ratio": ratio}
        r = out[spec.name]
        print(f"{spec.name} | {structure.horizon} | {r['own_lags_median_ms']:.1f} | {r['every_lag_median_ms']:.1f} | "
              f"{ratio:.3f}", flush=True)
    return out


def handover(count: int) -> dict:
    """The service process's CPU per judgement handed to its judge process (module docstring)."""
    from servoid.core.windows import Snapshot
    from servoid.service.judge import JudgeProcess
    from servoid.service.pipeline import PipelineConfig, _identify

    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # the judge process inherits the one CPU
    spec = fleet_plants()[0]
    window = fleet_window(spec, 1)
    whole = window.correlations()  # as a tracked update leaves the window
    snap = Snapshot(window, None, 0, 20_000_000, whole.samples, whole.segments, float(whole.samples))
    config = PipelineConfig(window_s=20.0, update_s=1.0)
    options = config.options("v000", "a0")
    judge = JudgeProcess()  # the service's own: spawned, niced, the fit kernels loaded first
    judge.start()
    try:
        structure = judge.submit(_identify, snap, options, config.trust, None).result().structure
        for _ in range(5):
            judge.submit(_identify, snap, options, config.trust, structure).result().to_json()
        cpu = []
        for _ in range(count):
            before = resource.getrusage(resource.RUSAGE_SELF)
            judge.submit(_identify, snap, options, config.trust, structure).result().to_json(service="bench")
            after = resource.getrusage(resource.RUSAGE_SELF)
            cpu.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
    finally:
        judge.shutdown()
    out = {"loop": spec.name, "handovers": count, "mean_ms": 1e3 * float(np.mean(cpu)),
           "median_ms": 1e3 * float(np.median(cpu))}
    print(f"service CPU per judgement ({spec.name}, reused structure, {count} judgements): "
          f"mean {out['mean_ms']:.2f} ms, median {out['median_ms']:.2f} ms")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--windows", type=int, default=7, help="windows the searched structure is reused on [7]")
    p.add_argument("--repeats", type=int, default=5, help="passes over them [5]")
    p.add_argument("--json", type=Path)
    p.add_argument("--handover", action="store_true", help="the service's CPU per judgement handed over, instead")
    p.add_argument("--handovers", type=int, default=150, help="judgements measured by --handover [150]")
    p.add_argument("--every-lag", action="store_true",
                   help="reused judgements against replicates at every lag of the window, paired, instead")
    args = p.parse_args(argv)
    if args.every_lag:
        out = every_lag(args.windows, args.repeats)
        if args.json:
            args.json.write_text(json.dumps({"args": vars(args) | {"json": str(args.json)}, "every_lag": out},
                                            indent=1))
        return 0
    if args.handover:
        out = handover(args.handovers)
        if args.json:
            args.json.write_text(json.dumps({"args": vars(args) | {"json": str(args.json)}, "handover": out}, indent=1))
        return 0
    out = {}
    print("loop | close structures | reused: median (min) ms | search: median (min) ms")
    for spec in fleet_plants():
        windows = [fleet_window(spec, seed) for seed in range(1, args.windows + 2)]
        structure = identify_window(windows[0]).structure
        reused = [timed(w, structure=structure) for _ in range(args.repeats) for w in windows[1:]]
        searched = [timed(w) for w in windows[1:4]]
        close = sum(getattr(c, "close", False) for c in structure.candidates)
        out[spec.name] = {"close": close, "reused_median_ms": 1e3 * float(np.median(reused)),
                          "reused_min_ms": 1e3 * min(reused), "search_median_ms": 1e3 * float(np.median(searched)),
                          "search_min_ms": 1e3 * min(searched)}
        r = out[spec.name]
        print(f"{spec.name} | {close} | {r['reused_median_ms']:.1f} ({r['reused_min_ms']:.1f}) | "
              f"{r['search_median_ms']:.1f} ({r['search_min_ms']:.1f})", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"args": vars(args) | {"json": str(args.json)}, "loops": out}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
