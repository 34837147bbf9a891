"""Unseen loops: how many `ok` models are wrong on random actuator loops nothing was tuned on.

    python benchmarks/unseen_loops.py [--first-seed 9000] [--count 60] [--samples 20000] [--jobs 2] [--json out.json]

Each seed draws one loop of :func:`servoid.sim.plants.unseen.random_loop` (first-order, second-order or
integrator-and-lag plant, 0–4.5 samples of delay, a PI loop, noise, and a filtered-noise, square-wave or
log-chirp excitation); `identify` runs with its defaults on `--samples` samples. A model is *wrong* when its
frequency-response error against the truth is above 0.3. Two verdicts are counted: the CLI's (`status ok`)
and the service's on the same window (`ok` and not marginal: its band at most half the usable width,
`servoid.service.pipeline.is_marginal`). Per excitation: the loops, the `ok` models, the wrong ones, the band's
coverage of the truth (the share of its frequencies where the truth lies inside) and the statuses.

Seeds 7000–8399 and 11000–11799 were looked at while docs/trust.md §9–10 were written; the default seeds (9000
on), 10000–10399 and 12000–12399 were not, and report what a user would get. Not a test: it prints figures and
never fails a build.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from servoid.core import frequency_response_error, identify
from servoid.core.trust import DEFAULT_TRUST, band_coverage
from servoid.service.pipeline import is_marginal
from servoid.sim.plants.unseen import EXCITATIONS, random_loop

WRONG = 0.3


def run_seed(seed: int, samples: int) -> dict | None:
    """One loop's verdicts and errors (``None``: the seed's loop is unstable and not drawn)."""
    loop = random_loop(seed)
    if loop is None:
        return None
    model = identify(loop.data(samples).signals)
    band = model.uncertainty
    fr = frequency_response_error(model, loop.spec.truth) if model.ok else None
    return {"seed": seed, "kind": loop.kind, "excitation": loop.excitation, "ts": loop.spec.ts, "params": loop.params,
            "status": model.status, "fr_error": fr,
            "horizon": model.structure.horizon if model.structure is not None else None, "order": model.order,
            "band_db": band.width_db if band is not None else None,
            "band_deg": band.width_deg if band is not None else None,
            "coverage": band_coverage(band, loop.spec.truth) if band is not None else None,
            "service_ok": model.ok and not is_marginal(model, DEFAULT_TRUST)}


def summary(rows: list[dict]) -> dict:
    ok = [r for r in rows if r["status"] == "ok"]
    service = [r for r in ok if r["service_ok"]]
    return {"loops": len(rows), "ok": len(ok), "wrong": sum(r["fr_error"] > WRONG for r in ok),
            "service_ok": len(service), "service_wrong": sum(r["fr_error"] > WRONG for r in service),
            "worst_ok": max((r["fr_error"] for r in ok), default=None),
            "coverage_median": float(np.median([r["coverage"] for r in ok])) if ok else None,
            "statuses": dict(Counter(r["status"] for r in rows))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--first-seed", type=int, default=9000)
    p.add_argument("--count", type=int, default=60, help="seeds drawn (unstable loops are skipped)")
    p.add_argument("--samples", type=int, default=20_000)
    p.add_argument("--jobs", type=int, default=2, help="processes")
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    seeds = range(a.first_seed, a.first_seed + a.count)
    with ProcessPoolExecutor(max_workers=max(1, a.jobs)) as pool:
        futures = [pool.submit(run_seed, s, a.samples) for s in seeds]
        rows = [r for r in (f.result() for f in tqdm(futures, desc="loops", file=sys.stderr)) if r is not None]
    print(f"# unseen loops: seeds {seeds.start}–{seeds.stop - 1}, {a.samples} samples, wrong = FR error > {WRONG}")
    print("| excitation | loops | CLI ok | wrong | service ok | wrong | worst ok | coverage (median, ok) | statuses |")
    print("|---|---|---|---|---|---|---|---|---|")
    groups = {e: [r for r in rows if r["excitation"] == e] for e in EXCITATIONS} | {"all": rows}
    out = {}
    for name, group in groups.items():
        s = out[name] = summary(group)
        worst = "–" if s["worst_ok"] is None else f"{s['worst_ok']:.3f}"
        cover = "–" if s["coverage_median"] is None else f"{s['coverage_median']:.2f}"
        statuses = ", ".join(f"{k} {v}" for k, v in sorted(s["statuses"].items()))
        print(f"| {name} | {s['loops']} | {s['ok']} | {s['wrong']} | {s['service_ok']} | {s['service_wrong']} | "
              f"{worst} | {cover} | {statuses} |")
    if a.json:
        a.json.write_text(json.dumps({"seeds": [seeds.start, seeds.stop - 1], "samples": a.samples,
                                      "summary": out, "loops": rows}, indent=1))
    for r in rows:
        if r["status"] == "ok" and r["fr_error"] > WRONG:
            print(f"wrong ok: seed {r['seed']} {r['kind']} {r['excitation']} ts {r['ts']} "
                  f"delay {r['params']['delay']:.4f} s — FR error {r['fr_error']:.3f}, "
                  f"structure ({r['horizon']}, {r['order']}), band ±{r['band_db']:.2f} dB / ±{r['band_deg']:.1f}°, "
                  f"coverage {r['coverage']:.2f}, service {'ok' if r['service_ok'] else 'not ok'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
