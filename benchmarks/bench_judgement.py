"""What one judgement costs in the service (not a test): at a reused structure and with a structure search, on
20 s windows of the fleet loops of :mod:`servoid.sim.plants.fleet` (1 kHz, 20 blocks), in this process.

The structure is searched on one window and reused on ``--windows`` others (the service's judgement between two
searches: its band spans the structures the search could not tell apart, docs/trust.md §7); times are the median
and the minimum over ``--repeats`` passes (the minimum is the least disturbed by a busy machine).

    python benchmarks/bench_judgement.py                 # ≈ 30 s
    taskset -c 1 python benchmarks/bench_judgement.py --json judgement.json
"""

from __future__ import annotations

import argparse
import json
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--windows", type=int, default=7, help="windows the searched structure is reused on [7]")
    p.add_argument("--repeats", type=int, default=5, help="passes over them [5]")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    lo, hi = lag_window(1, 1, 1)
    out = {}
    print("loop | close structures | reused: median (min) ms | search: median (min) ms")
    for spec in fleet_plants():
        windows = [window_sums(simulate_closed_loop(spec, int(round(20.0 / spec.truth.ts)),
                                                    np.random.default_rng(seed)).signals, lo, hi, blocks=20)
                   for seed in range(1, args.windows + 2)]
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
