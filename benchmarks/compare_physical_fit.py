"""Fit a template on the model's frequency response, or on the window's correlations? (docs/physical.md §2)

    python benchmarks/compare_physical_fit.py [--seeds 4] [--samples 50000]

For the tuning loops of ``bench_physical.py``, per seed: the template fitted to the identified model's
response at the judged frequencies, band-weighted (what ``identify(template=…)`` uses as its start:
``template_grid`` + ``fit_physical``), against the template fitted to the window's correlations (what it
reports). Prints the median error of each parameter (relative; the delay in samples) for both.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from servoid.core import identify
from servoid.core.physical import fit_physical, resolved_limits, template
from servoid.core.trust import template_grid
from servoid.sim.plants.closed_loop import simulate_closed_loop

sys.path.insert(0, str(Path(__file__).parent))
from bench_physical import TUNING  # noqa: E402


def errors(values: dict, truth: dict, ts: float) -> dict:
    return {k: abs(values[k] - v) / ts if k == "delay" else abs(values[k] / v - 1) for k, v in truth.items() if v}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--samples", type=int, default=50_000)
    a = p.parse_args(argv)
    rows = []
    for case in tqdm(TUNING.values(), desc="cases", file=sys.stderr):
        fr, corr = [], []
        for seed in range(a.seeds):
            sig = simulate_closed_loop(case.spec(), a.samples, np.random.default_rng(seed)).signals
            model = identify(sig, template=case.template)
            if model.order == 0 or not model.physical.params:
                continue
            f_low = 1.0 / ((model.structure.horizon + model.info["columns"]) * case.ts)
            freqs, weights = template_grid(model, f_low)
            start = fit_physical(model, case.template, freqs_hz=freqs, residual="log", weights=weights,
                                 limits=resolved_limits(template(case.template), case.ts, f_low))
            fr.append(errors(start.values, case.values, case.ts))
            corr.append(errors({k: e.value for k, e in model.physical.params.items()}, case.values, case.ts))
        rows.append((case.name, fr, corr))
    print(f"median error over {a.seeds} seeds, N = {a.samples} (relative; delay in samples)\n")
    print("| case | fitted on | " + " | ".join(("p1", "p2", "p3", "p4")) + " |")
    print("|---|---|---|---|---|---|")
    for name, fr, corr in rows:
        for label, errs in (("model's response", fr), ("correlations", corr)):
            if not errs:
                continue
            cells = [f"{k} {np.median([e[k] for e in errs]):.3f}" for k in errs[0]]
            print(f"| {name} | {label} | " + " | ".join(cells + [""] * (4 - len(cells))) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
