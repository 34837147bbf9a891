"""Physical-template benchmark: status, interval coverage, errors, auto choice, bandwidth, cost.

    python benchmarks/bench_physical.py [--seeds 12] [--samples 50000] [--json out.json] [--quick] [--jobs 2]

Closed loops of actuators whose truth is a physical template sampled exactly
(:func:`servoid.core.physical.template_model`: zero-order hold, whole and fractional delays as extra
states) with known parameters, each under a stabilising discrete PI controller, excited at the
reference by the paper's filtered white noise (:func:`servoid.sim.plants.closed_loop.simulate_closed_loop`).
For every case, seed and record length:

* ``identify(signals, template=<true template>)`` — ``physical.status``; for ``ok`` results, whether each
  parameter's 95 % interval ``[lo, hi]`` contains the true value (coverage over the seeds), the relative
  error of each parameter and the absolute error of the delay [ms and samples];
* ``identify(signals, template="auto")`` — how often it picks the true template (and is ``ok``);
* ``model.characteristics`` — the −3 dB bandwidth and the phase delay there against the truth's
  (:func:`servoid.core.physical.characteristics` of the true model with its own integrators removed:
  ``f_low_hz`` tiny, so only the exact integrator at ``z = 1`` counts), and their intervals' coverage, for
  ``ok`` models;
* **cost** (a serial phase after the others, one process): median time of ``identify()`` with no
  template, with the true template and with ``auto``, on one record of every case (``--quick``: of the
  first case of each template).

The cases are split in two, reported apart. **TUNING** — the loops this benchmark was developed
on (controller gains and noise chosen so that the loops are stable and the models mostly ``ok``;
tests/core/test_physical_estimate.py uses loops of the same kind). **HELD_OUT** — built after the tuning set and the code
of this script were fixed, checked only for a stable, well excited loop (the two rate axes' excitation was
raised from 0.5 to 4 after that check found their models ``uncertain`` on every seed), and never used to
change anything else. The thresholds of :mod:`servoid.core.physical` were not set on either set
(``POOR_FIT_RATIO`` went from 1.5 to 2.5 on another loop meanwhile; every figure of both sets is the same
at both values); a future change of those thresholds may be tuned on TUNING, never on HELD_OUT. What the
figures mean: docs/physical.md ("Measured").

The accuracy runs use ``--jobs`` worker processes (spawned with ``OPENBLAS_NUM_THREADS=1`` so that two
workers do not oversubscribe two cores); the cost phase runs in this process afterwards, with the BLAS
threads it started with. Timings on a shared machine are noisy: the load average is recorded.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import platform
import subprocess
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from servoid.core import identify
from servoid.core.model import Model
from servoid.core.physical import MIN_INSIDE_BAND, TEMPLATES, characteristics, template_model
from servoid.core.trust import band_coverage
from servoid.sim.plants.closed_loop import simulate_closed_loop
from servoid.sim.plants.specs import Controller, PlantSpec


@dataclass(frozen=True)
class Case:
    """A closed loop whose plant is ``template`` with ``values`` sampled at ``ts``, under PI ``kp``/``ki``."""

    name: str
    template: str
    values: dict
    ts: float
    kp: float
    ki: float
    output_noise_std: float = 0.05
    output_noise_pole: float = 0.9
    input_noise_std: float = 0.01
    excitation_std: float = 1.0
    note: str = ""
    extra: dict = field(default_factory=dict)

    def truth(self) -> Model:
        return template_model(self.template, self.values, self.ts)

    def spec(self) -> PlantSpec:
        return PlantSpec(self.name, self.note or self.name, self.truth(), Controller.pi(self.kp, self.ki),
                         output_noise_std=self.output_noise_std, output_noise_pole=self.output_noise_pole,
                         input_noise_std=self.input_noise_std, excitation_std=self.excitation_std)

    @property
    def delay_samples(self) -> float:
        return self.values.get("delay", 0.0) / self.ts


def _first_order_pi(gain: float, tau: float, ts: float, loop: float = 0.5) -> tuple[float, float]:
    """PI that cancels the lag (integral time = tau), loop gain ``loop`` (crossover ≈ loop/tau)."""
    kp = loop / gain
    return kp, kp * ts / tau


def _rate_pi(gain: float, tau: float, ts: float, loop: float = 0.3) -> tuple[float, float]:
    """P-dominant PI for gain/(s (tau s + 1)): crossover ≈ loop/tau, integral time 1 s."""
    kp = loop / (gain * tau)
    return kp, kp * ts


def _servo_pi(gain: float, ts: float, kp: float = 0.6) -> tuple[float, float]:
    """The servo benchmark's PI (docs/method.md §9), integral rate 10/s."""
    kp = kp / gain
    return kp, kp * ts * 10.0


def _fo(name, gain, tau, delay_samples, ts, **kw) -> Case:
    return Case(name, "first-order", {"gain": gain, "tau": tau, "delay": delay_samples * ts}, ts,
                *_first_order_pi(gain, tau, ts), **kw)


def _il(name, gain, tau, delay_samples, ts, **kw) -> Case:
    return Case(name, "integrator-lag", {"gain": gain, "tau": tau, "delay": delay_samples * ts}, ts,
                *_rate_pi(gain, tau, ts), **kw)


def _so(name, gain, wn_hz, zeta, delay_samples, ts, **kw) -> Case:
    return Case(name, "second-order", {"gain": gain, "wn_hz": wn_hz, "zeta": zeta, "delay": delay_samples * ts}, ts,
                *_servo_pi(gain, ts), **kw)


#: The cases this benchmark and its tests were developed on.
TUNING: dict[str, Case] = {c.name: c for c in (
    _fo("esc-1k-d0", 1.5, 0.030, 0, 0.001, note="ESC/motor 30 ms lag, no delay, 1 kHz"),
    _fo("esc-400-d2.5", 0.8, 0.050, 2.5, 0.0025, output_noise_std=0.03,
        note="ESC/motor 50 ms lag, 2.5-sample delay, 400 Hz"),
    _fo("esc-250-d1", 3.0, 0.020, 1, 0.004, output_noise_std=0.3, output_noise_pole=0.8,
        note="ESC/motor 20 ms lag, 1-sample delay, 250 Hz, noisy"),
    _il("roll-500-d4", 40.0, 0.025, 4, 0.002, output_noise_pole=0.95, excitation_std=0.5,
        note="roll rate 40/s, 25 ms lag, 4-sample delay, 500 Hz"),
    _il("yaw-250-d1.5", 20.0, 0.040, 1.5, 0.004, excitation_std=0.5,
        note="yaw rate 20/s, 40 ms lag, 1.5-sample delay, 250 Hz"),
    _so("servo-8Hz-d2", 1.0, 8.0, 0.2, 2, 0.002, output_noise_std=0.1,
        note="servo 8 Hz, zeta 0.2, 2-sample delay, 500 Hz"),
    _so("servo-5Hz-d0", 1.0, 5.0, 0.7, 0, 0.0025, output_noise_std=0.1,
        note="servo 5 Hz, zeta 0.7, no delay, 400 Hz"),
)}

#: Built after TUNING and this script were fixed; checked for a stable, excited loop only, never tuned on.
HELD_OUT: dict[str, Case] = {c.name: c for c in (
    _fo("esc-2k-d3.5", 2.5, 0.015, 3.5, 0.0005, output_noise_std=0.1, output_noise_pole=0.8,
        note="ESC 15 ms lag, 3.5-sample delay, 2 kHz"),
    _fo("esc-250-slow", 0.5, 0.060, 0, 0.004, output_noise_std=0.02,
        note="motor 60 ms lag, no delay, 250 Hz"),
    _il("pitch-1k-d2", 100.0, 0.020, 2, 0.001, output_noise_std=0.1, output_noise_pole=0.95, excitation_std=4.0,
        note="pitch rate 100/s, 20 ms lag, 2-sample delay, 1 kHz"),
    _il("rate-2k-d2.5", 120.0, 0.015, 2.5, 0.0005, output_noise_std=0.05, output_noise_pole=0.95, excitation_std=4.0,
        note="rate axis 120/s, 15 ms lag, 2.5-sample delay, 2 kHz"),
    _so("servo-12Hz-d1.5", 1.0, 12.0, 0.15, 1.5, 0.001, output_noise_std=0.1,
        note="servo 12 Hz, zeta 0.15, 1.5-sample delay, 1 kHz"),
    _so("servo-4Hz-noisy", 2.0, 4.0, 0.5, 1.25, 0.004, output_noise_std=0.4, output_noise_pole=0.8,
        note="servo 4 Hz, zeta 0.5, 1.25-sample delay, 250 Hz, noisy"),
)}

SETS = {"tuning": TUNING, "held-out": HELD_OUT}


# --- one run --------------------------------------------------------------------------------------


def truth_characteristics(case: Case) -> tuple[float, float, int]:
    """(−3 dB bandwidth [Hz], phase delay there [s], integrators) of the true model, its exact integrators
    removed (a tiny ``f_low_hz``: only poles at ``z = 1`` count)."""
    ch = characteristics(case.truth(), [], f_low_hz=1e-9)[0]
    return ch.bandwidth_hz.value, ch.phase_delay_s.value, ch.integrators


def _est(e) -> list:
    return [float(e.value), float(e.lo), float(e.hi)]


def _physical(p) -> dict:
    return {"template": p.template, "status": p.status, "params": {k: _est(e) for k, e in p.params.items()},
            "at_limit": list(p.at_limit), "inside_band_pct": float(p.inside_band_pct),
            "holdout_fit_pct": float(p.holdout_fit_pct), "message": p.message}


def run_one(set_name: str, case_name: str, n: int, seed: int) -> dict:
    """Simulate one seed of a case and run the true template and ``auto`` on it."""
    case = SETS[set_name][case_name]
    sig = simulate_closed_loop(case.spec(), n, np.random.default_rng(seed)).signals
    t0 = time.perf_counter()
    m = identify(sig, template=case.template)
    t1 = time.perf_counter()
    a = identify(sig, template="auto")
    t2 = time.perf_counter()
    out = {"set": set_name, "case": case_name, "samples": n, "seed": seed, "model_status": m.status,
           "structure": [m.structure.horizon, m.structure.order] if m.structure is not None else None,
           "f_low_hz": (1.0 / ((m.info["horizon"] + m.info["columns"]) * case.ts)
                        if "columns" in m.info and "horizon" in m.info else None),
           "holdout_fit_pct": m.fit.get("holdout_fit_pct") if m.fit else None,
           "explicit": _physical(m.physical), "auto": _physical(a.physical),
           "auto_candidates": [list(c) for c in a.physical.candidates],
           # where the truth lies inside the model's own 95 % band (docs/trust.md "Calibration")
           "band_truth": band_coverage(m.uncertainty, case.truth()) if m.uncertainty is not None else None,
           "time_s": {"explicit": t1 - t0, "auto": t2 - t1}}
    if m.characteristics:
        ch = m.characteristics[0]
        out["characteristics"] = {"bandwidth_hz": _est(ch.bandwidth_hz), "phase_delay_s": _est(ch.phase_delay_s),
                                  "integrators": ch.integrators}
    return out


# --- aggregation ----------------------------------------------------------------------------------


def _covers(est: list, truth: float) -> bool:
    _, lo, hi = est
    return bool(np.isfinite(lo) and np.isfinite(hi) and lo - 1e-15 <= truth <= hi + 1e-15)


def _median(xs) -> float | None:
    xs = [x for x in xs if x is not None and np.isfinite(x)]
    return float(np.median(xs)) if xs else None


def summarise(case: Case, runs: list[dict]) -> dict:
    """Statuses, coverage and errors of the true template, auto's choice, bandwidth — one case and N."""
    names = list(TEMPLATES[case.template].names)
    explicit = [r["explicit"] for r in runs]
    ok = [e for e in explicit if e["status"] == "ok"]
    cover = {k: sum(_covers(e["params"][k], case.values[k]) for e in ok) for k in names}
    joint = sum(all(_covers(e["params"][k], case.values[k]) for k in names) for e in ok)
    rel = {k: _median([abs(e["params"][k][0] - case.values[k]) / abs(case.values[k]) for e in ok])
           for k in names if k != "delay"}
    delay_ms = _median([abs(e["params"]["delay"][0] - case.values["delay"]) * 1e3 for e in ok])
    auto = [r["auto"] for r in runs]
    bw_true, pd_true, ints_true = truth_characteristics(case)
    chars = [r["characteristics"] for r in runs if r["model_status"] == "ok" and "characteristics" in r]
    bw_finite = [c for c in chars if np.isfinite(c["bandwidth_hz"][0])]
    return {
        "case": case.name, "template": case.template, "truth": case.values, "ts": case.ts,
        "samples": runs[0]["samples"],
        "delay_samples": case.delay_samples, "note": case.note, "runs": len(runs),
        "model_status": dict(Counter(r["model_status"] for r in runs)),
        "explicit_status": dict(Counter(e["status"] for e in explicit)), "ok": len(ok),
        "coverage": cover, "joint_coverage": joint,
        "median_rel_error": rel, "median_delay_error_ms": delay_ms,
        "median_delay_error_samples": None if delay_ms is None else delay_ms * 1e-3 / case.ts,
        "at_limit": dict(Counter(k for e in explicit for k in e["at_limit"])),
        # poor_fit because the template leaves the model's band, and the truth leaves it too (the band missed)
        "poor_fit_band": sum(e["status"] == "poor_fit" and e["inside_band_pct"] < 100 * MIN_INSIDE_BAND
                             for e in explicit),
        "poor_fit_band_truth_outside": sum(e["status"] == "poor_fit" and e["inside_band_pct"] < 100 * MIN_INSIDE_BAND
                                           and r["band_truth"] is not None and r["band_truth"] < MIN_INSIDE_BAND
                                           for e, r in zip(explicit, runs)),
        "band_truth_below": sum(r["band_truth"] is not None and r["band_truth"] < MIN_INSIDE_BAND
                                for r in runs if r["model_status"] == "ok"),
        "auto_picks": dict(Counter(a["template"] for a in auto)),
        "auto_true": sum(a["template"] == case.template for a in auto),
        "auto_true_ok": sum(a["template"] == case.template and a["status"] == "ok" for a in auto),
        "auto_ok": sum(a["status"] == "ok" for a in auto),
        "auto_status": dict(Counter(a["status"] for a in auto)),
        "bandwidth_truth_hz": bw_true, "phase_delay_truth_s": pd_true, "integrators_truth": ints_true,
        "characteristics_models": len(chars), "bandwidth_finite": len(bw_finite),
        "integrators_agree": sum(c["integrators"] == ints_true for c in chars),
        "bandwidth_covered": sum(_covers(c["bandwidth_hz"], bw_true) for c in chars),
        "bandwidth_median_rel_error": _median([abs(c["bandwidth_hz"][0] - bw_true) / bw_true for c in bw_finite]),
        "phase_delay_covered": sum(_covers(c["phase_delay_s"], pd_true) for c in chars),
        "phase_delay_median_error_ms": _median([abs(c["phase_delay_s"][0] - pd_true) * 1e3 for c in bw_finite]),
        "time_explicit_s": _median([r["time_s"]["explicit"] for r in runs]),
        "time_auto_s": _median([r["time_s"]["auto"] for r in runs]),
    }


def pooled(rows: list[dict]) -> dict:
    """Coverage pooled over a set's cases: per parameter name, all parameters at once, bandwidth."""
    cov: dict[str, list[int]] = {}
    for r in rows:
        for k, c in r["coverage"].items():
            cov.setdefault(k, [0, 0])
            cov[k][0] += c
            cov[k][1] += r["ok"]
    runs = sum(r["runs"] for r in rows)
    return {"coverage": cov, "joint": [sum(r["joint_coverage"] for r in rows), sum(r["ok"] for r in rows)],
            "ok": [sum(r["ok"] for r in rows), runs],
            "auto_true": [sum(r["auto_true"] for r in rows), runs],
            "auto_true_ok": [sum(r["auto_true_ok"] for r in rows), runs],
            "bandwidth": [sum(r["bandwidth_covered"] for r in rows), sum(r["characteristics_models"] for r in rows)],
            "phase_delay": [sum(r["phase_delay_covered"] for r in rows),
                            sum(r["characteristics_models"] for r in rows)]}


# --- cost -----------------------------------------------------------------------------------------


def cost(cases: dict[str, Case], n: int, seeds: int = 1) -> dict:
    """Median wall time [s] of identify() without a template, with the true template and with auto."""
    times: dict[str, list[float]] = {"none": [], "template": [], "auto": []}
    per_template: dict[str, list[float]] = {}
    for case in cases.values():
        for seed in range(seeds):
            sig = simulate_closed_loop(case.spec(), n, np.random.default_rng(1000 + seed)).signals
            for key, tmpl in (("none", None), ("template", case.template), ("auto", "auto")):
                t0 = time.perf_counter()
                identify(sig, template=tmpl)
                dt = time.perf_counter() - t0
                times[key].append(dt)
                if key == "template":
                    per_template.setdefault(case.template, []).append(dt)
    out = {k: float(np.median(v)) for k, v in times.items()}
    out.update({f"template:{k}": float(np.median(v)) for k, v in per_template.items()})
    out["runs"] = len(times["none"])
    return out


# --- tables ---------------------------------------------------------------------------------------


def _frac(k: int, n: int) -> str:
    return f"{k}/{n}" if n else "–"


def _short(name: str) -> str:
    return {"gain": "K", "tau": "τ", "delay": "d", "wn_hz": "wn", "zeta": "ζ"}.get(name, name)


def _truth_text(r: dict) -> str:
    v = r["truth"]
    parts = []
    for k, x in v.items():
        if k == "delay":
            parts.append(f"d {x * 1e3:.3g} ms ({r['delay_samples']:.3g} smp)")
        elif k == "tau":
            parts.append(f"τ {x * 1e3:.3g} ms")
        else:
            parts.append(f"{_short(k)} {x:g}")
    return ", ".join(parts) + f"; {1 / r['ts']:.0f} Hz"


def table(rows: list[dict], title: str) -> str:
    out = [f"### {title}", "",
           "| case | truth | N | true template ok | coverage of the 95 % intervals (ok) | all at once | "
           "median rel. error (ok) | delay error ms (samples) | auto → true / → true and ok | auto picks | "
           "why not ok |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        n = r["ok"]
        cov = ", ".join(f"{_short(k)} {_frac(c, n)}" for k, c in r["coverage"].items())
        rel = ", ".join(f"{_short(k)} {100 * e:.1f} %" for k, e in r["median_rel_error"].items()
                        if e is not None) or "–"
        d = "–" if r["median_delay_error_ms"] is None else \
            f"{r['median_delay_error_ms']:.2f} ({r['median_delay_error_samples']:.2f})"
        statuses = ", ".join(f"{k} {v}" for k, v in sorted(r["explicit_status"].items()) if k != "ok")
        ok = _frac(n, r["runs"]) + (f" ({statuses})" if statuses else "")
        picks = ", ".join(f"{k} {v}" for k, v in sorted(r["auto_picks"].items()))
        why = []
        if r["poor_fit_band"]:
            why.append(f"outside band {r['poor_fit_band']} (truth outside too {r['poor_fit_band_truth_outside']})")
        why += [f"{_short(k)} at limit {v}" for k, v in sorted(r["at_limit"].items())]
        why += [f"model {k} {v}" for k, v in sorted(r["model_status"].items()) if k != "ok"]
        out.append(f"| {r['case']} | {_truth_text(r)} | {r['samples']} | {ok} | {cov} "
                   f"| {_frac(r['joint_coverage'], n)} "
                   f"| {rel} | {d} | {_frac(r['auto_true'], r['runs'])} / {_frac(r['auto_true_ok'], r['runs'])} "
                   f"| {picks} | {'; '.join(why) or '–'} |")
    return "\n".join(out)


def char_table(rows: list[dict], title: str) -> str:
    out = [f"### {title}", "",
           "| case | N | true bandwidth Hz (integrators) | ok models | integrators as truth | bandwidth finite | "
           "bandwidth median rel. error | bandwidth covered | true phase delay ms | phase delay median error ms | "
           "phase delay covered | model's band holds the truth at ≥ 80 % |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        m = r["characteristics_models"]
        bw_err = "–" if r["bandwidth_median_rel_error"] is None else f"{100 * r['bandwidth_median_rel_error']:.1f} %"
        pd_err = "–" if r["phase_delay_median_error_ms"] is None else f"{r['phase_delay_median_error_ms']:.2f}"
        out.append(f"| {r['case']} | {r['samples']} | {r['bandwidth_truth_hz']:.3g} ({r['integrators_truth']}) | "
                   f"{_frac(m, r['runs'])} | {_frac(r['integrators_agree'], m)} | {_frac(r['bandwidth_finite'], m)} | "
                   f"{bw_err} | {_frac(r['bandwidth_covered'], m)} | {1e3 * r['phase_delay_truth_s']:.2f} | {pd_err} | "
                   f"{_frac(r['phase_delay_covered'], m)} | {_frac(m - r['band_truth_below'], m)} |")
    return "\n".join(out)


def pooled_text(p: dict, name: str) -> str:
    def pct(kn):
        k, n = kn
        return f"{k}/{n} = {100 * k / n:.0f} %" if n else "–"
    cov = "; ".join(f"{k} {pct(v)}" for k, v in p["coverage"].items())
    return (f"{name}: true template ok {pct(p['ok'])}; coverage over the ok results: {cov}; all parameters at once "
            f"{pct(p['joint'])}; auto picks the true template {pct(p['auto_true'])} (and ok {pct(p['auto_true_ok'])}); "
            f"bandwidth interval covers the truth {pct(p['bandwidth'])}, phase delay {pct(p['phase_delay'])} "
            f"(ok models)")


def _header() -> dict:
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parent, timeout=10, check=False).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    try:  # uncommitted changes under core/ make the commit alone not reproduce the figures
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "core"], capture_output=True, text=True,
                                    cwd=Path(__file__).resolve().parent.parent, timeout=10, check=False).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        dirty = None
    return {"python": platform.python_version(), "numpy": np.__version__, "nproc": os.cpu_count(),
            "commit": commit, "core_modified": dirty,
            "loadavg": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=12)
    p.add_argument("--samples", default="50000", help="record lengths, comma-separated (default 50000)")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--quick", action="store_true", help="2 seeds, N = 30000, cost on 3 records")
    p.add_argument("--jobs", type=int, default=2, help="worker processes for the accuracy runs (default 2)")
    p.add_argument("--cases", default="", help="comma-separated case names (default: all)")
    p.add_argument("--no-cost", action="store_true", help="skip the cost phase")
    a = p.parse_args(argv)
    seeds = range(2 if a.quick else a.seeds)
    sizes = [30000] if a.quick else [int(float(x)) for x in a.samples.split(",")]
    wanted = set(filter(None, a.cases.split(",")))
    sets = {g: {k: c for k, c in cases.items() if not wanted or k in wanted} for g, cases in SETS.items()}
    for cases in sets.values():  # every loop must be stable (simulate_closed_loop raises otherwise)
        for c in cases.values():
            simulate_closed_loop(c.spec(), 10, np.random.default_rng(0))
    jobs = [(g, name, n, s) for g, cases in sets.items() for name in cases for n in sizes for s in seeds]
    header = _header()
    started = time.perf_counter()
    runs: list[dict] = []
    if a.jobs > 1:
        os.environ["OPENBLAS_NUM_THREADS"] = "1"  # inherited by the spawned workers only
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=a.jobs, mp_context=ctx) as pool:
            futures = [pool.submit(run_one, *job) for job in jobs]
            for fut in tqdm(as_completed(futures), total=len(futures), desc="runs", file=sys.stderr):
                runs.append(fut.result())
    else:
        for job in tqdm(jobs, desc="runs", file=sys.stderr):
            runs.append(run_one(*job))
    accuracy_s = time.perf_counter() - started
    results: dict[str, list] = {g: [] for g in sets}
    for g, cases in sets.items():
        for name, case in cases.items():
            for n in sizes:
                mine = sorted((r for r in runs if (r["set"], r["case"], r["samples"]) == (g, name, n)),
                              key=lambda r: r["seed"])
                results[g].append(summarise(case, mine))
    all_cases = {k: c for cases in sets.values() for k, c in cases.items()}
    if a.quick:  # the first case of each template
        firsts: dict[str, Case] = {}
        for c in all_cases.values():
            firsts.setdefault(c.template, c)
        all_cases = {c.name: c for c in firsts.values()}
    timing = {} if a.no_cost else cost(all_cases, sizes[0])
    lines = [f"servoid physical-template benchmark: {len(seeds)} seeds, N = {', '.join(map(str, sizes))}; "
             f"commit {header['commit']}{' (core/ modified)' if header['core_modified'] else ''}, "
             f"{header['nproc']} cores, "
             f"load {' '.join(f'{x:.1f}' for x in header['loadavg'] or [])}, "
             f"accuracy runs {accuracy_s:.0f} s with {a.jobs} worker(s)", ""]
    pooled_all = {}
    for g, rows in results.items():
        if not rows:
            continue
        lines += [table(rows, f"{g} set: parameters ({len(seeds)} seeds)"), "",
                  char_table(rows, f"{g} set: bandwidth and phase delay of the model"), ""]
        pooled_all[g] = pooled(rows)
        lines += [pooled_text(pooled_all[g], g), ""]
    if timing:
        lines.append(f"cost (median wall time, {timing['runs']} records of N = {sizes[0]}, one process): "
                     f"identify() {timing['none']:.2f} s, identify(template=<true>) {timing['template']:.2f} s "
                     f"({', '.join(f'{k[9:]} {v:.2f} s' for k, v in timing.items() if k.startswith('template:'))}), "
                     f"identify(template='auto') {timing['auto']:.2f} s")
    text = "\n".join(lines)
    print(text)
    if a.json:
        a.json.write_text(json.dumps(_finite({"header": header, "seeds": len(seeds), "samples": sizes,
                                      "accuracy_seconds": accuracy_s, "results": results, "pooled": pooled_all,
                                      "cost_s": timing, "runs": sorted(runs, key=lambda r: (r["set"], r["case"],
                                                                                            r["samples"], r["seed"]))}),
                                     indent=1, default=_json_default))
    return 0


def _json_default(obj):
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    raise TypeError(type(obj).__name__)


def _finite(obj):
    """NaN and infinities as null (strict JSON)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


if __name__ == "__main__":
    raise SystemExit(main())
