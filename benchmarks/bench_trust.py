"""Trust benchmark: automatic structure vs a sweep, band calibration, statuses, selection cost.

    python benchmarks/bench_trust.py [--seeds 8] [--samples 20000,80000] [--json out.json] [--quick]

For every closed loop of :mod:`servoid.sim.plants.validation` (tuning and held-out sets, reported apart) and
the benchmark plants of :mod:`servoid.sim.plants.specs`, on seeded data:

* **structure** — median relative frequency-response error over the seeds of ``identify`` with its
  defaults (horizon and order chosen from the data) against the best *fixed* (horizon, order) of a
  sweep over every candidate (chosen by its median error on the same seeds: an optimistic reference),
  and against the old default (horizon 10, order from the singular-value gap);
* **band** — per seed, the fraction of the band's frequencies (true gain within 40 dB of its peak)
  where the true response lies inside the 95 % band, for the models whose status is ``ok``; the
  band's median half-width;
* **statuses** of every run;
* **cost** — median time of the structure selection and of ``identify_window`` on a 1e5-sample
  SISO window (correlation sums excluded / included), on the servo benchmark.

Figures land in docs/trust.md and the README (with the command that reproduced them).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
from tqdm import tqdm

from servoid.core import frequency_response_error, identify
from servoid.core.model import Model
from servoid.core.sliding import window_sums
from servoid.core.subspace import fit_order, project
from servoid.core.trust import HORIZONS, band_coverage, cross_validate, identify_window, judge, lag_window
from servoid.sim import plant as sim_plant
from servoid.sim.plants.validation import FEEDTHROUGH, HELD_OUT, TUNING, case_data

BENCHMARK_PLANTS = ("servo", "servo-resonant", "mimo2x2", "feedthrough")


def sweep(signals, truth, estimate_d: bool) -> dict[tuple[int, int], float]:
    """Frequency-response error of every fixed (horizon, order) on the whole record."""
    n_r, n_u, n_y = signals.r.shape[1], signals.u.shape[1], signals.y.shape[1]
    lo, hi = lag_window(n_r, n_u, n_y)
    full = window_sums(signals, lo, hi, blocks=1).correlations()
    out = {}
    for f in HORIZONS:
        proj = project(full, f)
        for n in range(1, min(f, 9)):
            if n > f * n_y - n_y:
                continue
            fit = fit_order(proj, n, estimate_d)
            ok = fit is not None and fit.valid[0]
            out[(f, n)] = (frequency_response_error(Model(fit.a[0], fit.b[0], fit.c[0], fit.d[0], signals.ts), truth)
                           if ok else float("inf"))
    return out


def run_case(name: str, spec, n: int, seeds: range, estimate_d: bool) -> dict:
    auto, old, sweeps, cover, widths, statuses, picks = [], [], [], [], [], Counter(), []
    for seed in seeds:
        sig = case_data(spec, n, seed).signals
        model = identify(sig, estimate_d=estimate_d)
        statuses[model.status] += 1
        auto.append(frequency_response_error(model.with_(status="ok"), spec.truth) if model.order else float("inf"))
        if model.structure is not None:
            picks.append((model.structure.horizon, model.structure.order))
        if model.ok and model.uncertainty is not None:
            cover.append(band_coverage(model.uncertainty, spec.truth))
            widths.append(model.uncertainty.width_db)
        plain = identify(sig, trust=None, estimate_d=estimate_d)
        old.append(frequency_response_error(plain, spec.truth))
        sweeps.append(sweep(sig, spec.truth, estimate_d))
    keys = [k for k in sweeps[0] if all(k in s for s in sweeps)]
    medians = {k: float(np.median([s[k] for s in sweeps])) for k in keys}
    best = min(medians, key=medians.get)
    return {"case": name, "samples": n, "seeds": len(seeds), "order_true": spec.truth.order,
            "auto_median": float(np.median(auto)), "old_default_median": float(np.median(old)),
            "best_fixed": list(best), "best_fixed_median": medians[best],
            "ratio": float(np.median(auto) / medians[best]), "picks": picks,
            "coverage": cover, "coverage_mean": float(np.mean(cover)) if cover else None,
            "coverage_min": float(np.min(cover)) if cover else None,
            "width_db_median": float(np.median(widths)) if widths else None, "statuses": dict(statuses)}


def selection_cost(repeats: int = 7) -> dict:
    spec = sim_plant("servo")
    sig = case_data(spec, 100_000, 0).signals
    lo, hi = lag_window(1, 1, 1)
    times = {"sums": [], "judge": [], "selection": [], "identify_window": []}
    for _ in range(repeats):
        t0 = time.perf_counter()
        window = window_sums(sig, lo, hi, blocks=40)
        t1 = time.perf_counter()
        verdict = judge(window, HORIZONS)
        t2 = time.perf_counter()
        cross_validate(verdict.resampling, {f: list(range(1, min(f, 9))) for f in verdict.horizons}, False)
        t3 = time.perf_counter()
        identify_window(window)
        t4 = time.perf_counter()
        for key, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            times[key].append(dt)
    return {k: float(np.median(v)) * 1e3 for k, v in times.items()}


def table(rows: list[dict], title: str) -> str:
    out = [f"### {title}", "",
           "| case | N | auto (median FR error) | best fixed (f, n): error | ratio | old default f=10 | coverage mean / min "
           "| band ±dB | statuses |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        cov = "–" if r["coverage_mean"] is None else f"{r['coverage_mean']:.2f} / {r['coverage_min']:.2f}"
        width = "–" if r["width_db_median"] is None else f"{r['width_db_median']:.2f}"
        st = ", ".join(f"{k} {v}" for k, v in sorted(r["statuses"].items()))
        out.append(f"| {r['case']} | {r['samples']} | {r['auto_median']:.3f} | ({r['best_fixed'][0]}, "
                   f"{r['best_fixed'][1]}): {r['best_fixed_median']:.3f} | {r['ratio']:.2f} | "
                   f"{r['old_default_median']:.3f} | {cov} | {width} | {st} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--samples", default="20000,80000")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--quick", action="store_true", help="3 seeds, 20000 samples")
    a = p.parse_args(argv)
    seeds = range(3 if a.quick else a.seeds)
    sizes = [20000] if a.quick else [int(float(x)) for x in a.samples.split(",")]
    sets = {"tuning": TUNING, "held-out": HELD_OUT, "benchmark": {k: (lambda k=k: sim_plant(k)) for k in BENCHMARK_PLANTS}}
    jobs = [(group, name, factory, n) for group, cases in sets.items() for name, factory in cases.items() for n in sizes]
    results: dict[str, list] = {g: [] for g in sets}
    for group, name, factory, n in tqdm(jobs, desc="cases", file=sys.stderr):
        estimate_d = name in FEEDTHROUGH or name == "feedthrough"
        results[group].append(run_case(name, factory(), n, seeds, estimate_d))
    cost = selection_cost()
    for group, rows in results.items():
        print(table(rows, f"{group} set ({len(seeds)} seeds)"))
        ratios = [r["ratio"] for r in rows]
        covers = [c for r in rows for c in r["coverage"]]
        print(f"\nratio auto / best fixed: geometric mean {np.exp(np.mean(np.log(ratios))):.2f}, max {max(ratios):.2f}; "
              f"band coverage over {len(covers)} ok models: mean {np.mean(covers):.3f}, "
              f"{100 * np.mean(np.array(covers) >= 0.8):.0f} % of them >= 0.8, min {np.min(covers):.2f}\n")
    print("selection cost, 1e5-sample SISO servo window (median of 7, ms): "
          + ", ".join(f"{k} {v:.1f}" for k, v in cost.items()))
    if a.json:
        a.json.write_text(json.dumps({"results": results, "cost_ms": cost}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
