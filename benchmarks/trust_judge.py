"""What the judge process changes in trust (not a test): the same streams through the service's pipeline
with judgements inline, with a judge that keeps up (each judgement done before the next update) and with
one that lags (done only every ``--lag`` updates), the windows' final models against the truth.

Deterministic: the judge here is this process, finishing its judgements when the schedule says (the
pipeline cannot tell it from the real judge process, which finishes them when the CPU allows). Streams:
the held-out loops of ``bench_physical.py`` (never tuned on) and the three fleet loops of
``servoid.sim.plants.fleet``, ``--seconds`` each, 20 s windows, 1 s updates, 50 ms batches.

    python benchmarks/trust_judge.py                 # ≈ 4 min
    python benchmarks/trust_judge.py --lag 8 --json trust-judge.json

``--fleet-capacity C,…`` asks instead what a fleet gets from one judge that cannot keep up: ``--copies`` of every
stream (each its own vehicle and seed) in one pipeline, their batches interleaved as on the bus, and a judge that
does ``C`` judgements at a reused structure per second of flight (a search costs :data:`SEARCH_COST` of them), in
the order the pipeline's scheduler hands them over. Deterministic, unlike the bus (``bench_service.py``), and
against the truth, which the bus cannot say:

    python benchmarks/trust_judge.py --seconds 120 --seed 181 --fleet-capacity 3,4.5,100   # ≈ 2 min
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import Executor, Future
from pathlib import Path

import numpy as np

from servoid.core import frequency_response_error
from servoid.core.trust import band_coverage
from servoid.core.wire import SampleBatch, peek
from servoid.service.pipeline import STRUCTURE_EVERY, Pipeline, PipelineConfig
from servoid.sim.plants.closed_loop import simulate_closed_loop
from servoid.sim.plants.fleet import fleet_plants

sys.path.insert(0, str(Path(__file__).parent))
from bench_physical import HELD_OUT  # noqa: E402

#: An ok model farther than this from the truth (relative frequency-response error) counts as wrong.
WRONG = 0.3
#: Updates of a 20 s window at 1 s updates: the first window is not counted, a judgement older is not in time.
WINDOW_BLOCKS = 20
#: What a structure search costs a :class:`CapacityJudge`, in judgements at a reused structure (≈ 90 against
#: 30 ms: docs/resources.md, "Time").
SEARCH_COST = 3.0
#: An ok model whose band holds the truth at fewer of its judged frequencies than this *misses* it: its band
#: says the truth is somewhere it is not (docs/trust.md §4: an honest band holds it at >= 0.8 on 97-100 % of seeds).
MISS = 0.8


class ScheduledJudge(Executor):
    """Runs a submitted judgement when :meth:`finish` is called (by the schedule of :func:`fly`)."""

    def __init__(self):
        self.held: list = []

    def submit(self, fn, /, *args, **kwargs):
        future = Future()
        self.held.append((future, fn, args))
        return future

    def finish(self) -> None:
        done, self.held = self.held, []
        for future, fn, args in done:
            future.set_result(fn(*args))


def batches(spec, seconds: float, seed: int, vehicle: str = "uav1") -> list[SampleBatch]:
    data = simulate_closed_loop(spec, int(round(seconds / spec.truth.ts)), np.random.default_rng(seed)).signals
    rate, size = 1.0 / data.ts, max(int(round(0.05 / data.ts)), 1)
    ts_us = int(round(data.ts * 1e6))
    out = []
    for k, i in enumerate(range(0, data.n_samples - size + 1, size)):
        t = ts_us * np.arange(i, i + size, dtype=np.int64)
        out.append(SampleBatch.of(vehicle, "a0", 0, k, rate, t, data.r[i:i + size], data.u[i:i + size],
                                  data.y[i:i + size]))
    return out


def fly(spec, stream: list[SampleBatch], mode: str, lag: int, structure_every: int) -> dict:
    """The final model of every window (the last one published for it) under one judging mode."""
    judge = None if mode == "inline" else ScheduledJudge()
    pipeline = Pipeline(PipelineConfig(window_s=20.0, update_s=1.0, structure_every=structure_every), judge=judge)
    final: dict[int, object] = {}
    updates_seen = 0
    for k, batch in enumerate(stream):
        payload = batch.encode()  # as the service takes it: header read, held or fed (Pipeline.offer)
        updates = [u for _, result in pipeline.offer(peek(payload), payload, now=k * 0.05) for u in result.models]
        updates_seen += len(updates)
        if judge is not None and updates and (mode == "keeps-up" or updates_seen % lag == 0):
            judge.finish()
        if judge is not None:
            updates += pipeline.collect(now=k * 0.05)
        for u in updates:
            final[u.block] = u.model
    if judge is not None:  # the stream ends: what is under way finishes and is published
        for _ in range(3):
            judge.finish()
            for u in pipeline.collect(now=len(stream) * 0.05):
                final[u.block] = u.model
    return summary(spec, final, pipeline.status("uav1", "a0").counters)


def summary(spec, final: dict[int, object], counters: dict) -> dict:
    """One stream's final models (by block) against the truth, after the first window."""
    after = {b: m for b, m in final.items() if b >= WINDOW_BLOCKS}
    ok = [m for m in after.values() if m.ok]
    errors = [frequency_response_error(m, spec.truth) for m in ok]
    coverage = [band_coverage(m.uncertainty, spec.truth) for m in ok if m.uncertainty is not None]
    in_time = sum(b - m.info.get("judged_at_block", b) <= WINDOW_BLOCKS for b, m in after.items())
    return {"windows": len(after), "ok": len(ok), "judged": counters["judged"],
            "searches": counters["structure_searches"], "judged_in_time": in_time,
            "median_error": float(np.median(errors)) if errors else None,
            "max_error": float(max(errors)) if errors else None, "wrong_ok": sum(e > WRONG for e in errors),
            "band_misses": sum(c < MISS for c in coverage) + len(ok) - len(coverage),
            "worst_coverage": float(min(coverage)) if coverage else None}


class CapacityJudge(ScheduledJudge):
    """A judge that does ``capacity`` judgements at a reused structure per second of flight (a search costs
    :data:`SEARCH_COST`), the submitted ones in turn, when :meth:`advance` says the time has passed."""

    def __init__(self, capacity: float):
        super().__init__()
        self.capacity, self.credit = capacity, 0.0
        self.done = {"judgements": 0, "searches": 0}

    def advance(self, seconds: float) -> None:
        self.credit = min(self.credit + self.capacity * seconds, 2 * SEARCH_COST)  # an idle judge saves nothing
        while self.held:
            future, fn, args = self.held[0]
            search = args[3] is None  # no structure handed over: a search (costed so even when the data are refused)
            cost = SEARCH_COST if search else 1.0
            if self.credit < cost:
                return
            self.credit -= cost
            self.held.pop(0)
            self.done["searches" if search else "judgements"] += 1
            future.set_result(fn(*args))


def fly_fleet(cases: dict, seconds: float, seed: int, copies: int, capacity: float, structure_every: int) -> dict:
    """Every case ``copies`` times (vehicle ``v<i>``, seed ``seed + 1000 i``) through one pipeline and one
    :class:`CapacityJudge`: each stream's summary and what the judge did."""
    fleet = {f"{name}#{c}": spec for c in range(copies) for name, spec in cases.items()}
    streams = {name: (spec, batches(spec, seconds, seed + 1000 * i, vehicle=f"v{i:03d}"))
               for i, (name, spec) in enumerate(fleet.items())}
    judge = CapacityJudge(capacity)
    pipeline = Pipeline(PipelineConfig(window_s=20.0, update_s=1.0, structure_every=structure_every), judge=judge)
    final: dict[str, dict[int, object]] = {name: {} for name in streams}
    by_vehicle = {stream[0].vehicle: name for name, (_, stream) in streams.items()}
    ticks = min(len(stream) for _, stream in streams.values())
    for k in range(ticks + 100):  # 5 s more for the judgements under way at the end
        updates = []
        for _, stream in streams.values():
            if k < ticks:
                payload = stream[k].encode()
                updates += [u for _, result in pipeline.offer(peek(payload), payload, now=k * 0.05)
                            for u in result.models]
        judge.advance(0.05)
        for u in (*updates, *pipeline.collect(now=k * 0.05)):
            final[by_vehicle[u.vehicle]][u.block] = u.model
    rows = {name: summary(spec, final[name], pipeline.status(stream[0].vehicle, "a0").counters)
            for name, (spec, stream) in streams.items()}
    return {"rows": rows, "judge": judge.done}


def fleet_main(args, cases: dict) -> int:
    print(f"# {len(cases) * args.copies} streams ({args.copies} of each) sharing one judge, {args.seconds:g} s, seed "
          f"{args.seed}; capacity = judgements at a reused structure per second of flight (a search costs "
          f"{SEARCH_COST:g}); windows after the first 20 s; wrong = ok with FR error > {WRONG}; in time = the "
          f"window's model rests on a judgement at most a window length old")
    print("capacity | ok/windows | wrong (worst) | band misses | judged in time | judgements + searches done")
    out = {}
    for capacity in (float(c) for c in args.fleet_capacity.split(",")):
        result = fly_fleet(cases, args.seconds, args.seed, args.copies, capacity, args.structure_every)
        rows = result["rows"].values()
        total = lambda key: sum(r[key] for r in rows)  # noqa: E731
        worst = max((r["max_error"] or 0.0) for r in rows)
        windows = total("windows")
        print(f"{capacity:g} | {total('ok')}/{windows} | {total('wrong_ok')} ({worst:.3f}) | {total('band_misses')} | "
              f"{100 * total('judged_in_time') / max(windows, 1):.1f} % | {result['judge']['judgements']} + "
              f"{result['judge']['searches']}", flush=True)
        out[f"{capacity:g}"] = result
    if args.json:
        args.json.write_text(json.dumps({"args": vars(args) | {"json": str(args.json)}, "capacities": out}, indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=70.0)
    p.add_argument("--seed", type=int, default=31)
    p.add_argument("--lag", type=int, default=4, help="the lagging judge finishes every LAG updates [4]")
    p.add_argument("--structure-every", type=int, default=STRUCTURE_EVERY,
                   help=f"updates between scheduled structure searches [{STRUCTURE_EVERY}]")
    p.add_argument("--modes", default="inline,keeps-up,lags", help="judging modes, comma separated [all three]")
    p.add_argument("--cases", default="", help="only the streams whose name contains one of these (comma separated)")
    p.add_argument("--fleet-capacity", metavar="C,…", help="instead: all streams through one judge of these "
                   "capacities (judgements per second of flight; module docstring)")
    p.add_argument("--copies", type=int, default=3, help="with --fleet-capacity: streams per case [3]")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    cases = {name: case.spec() for name, case in HELD_OUT.items()}
    cases.update({f"fleet-{spec.name}": spec for spec in fleet_plants()})
    if args.cases:
        cases = {n: c for n, c in cases.items() if any(part in n for part in args.cases.split(","))}
    if args.fleet_capacity:
        return fleet_main(args, cases)
    modes = tuple(f"lags-{args.lag}" if m == "lags" else m for m in args.modes.split(","))
    print(f"# {args.seconds:g} s per stream, seed {args.seed}, structure searched every {args.structure_every} "
          f"updates at least; windows after the first 20 s; wrong = ok with FR error > {WRONG}; misses = ok whose "
          f"band holds the truth at < {MISS:.0%} of its frequencies")
    print("stream | " + " | ".join(f"{m}: ok/windows, judged (searched), median/max error, wrong, misses"
                                   for m in modes))
    rows = {}
    for name, spec in cases.items():
        stream = batches(spec, args.seconds, args.seed)
        rows[name] = {m: fly(spec, stream, "lags" if m.startswith("lags") else m, args.lag, args.structure_every)
                      for m in modes}
        cells = []
        for m in modes:
            r = rows[name][m]
            err = "—" if r["ok"] == 0 else f"{r['median_error']:.3f}/{r['max_error']:.3f}"
            cells.append(f"{r['ok']}/{r['windows']}, {r['judged']} ({r['searches']}), {err}, {r['wrong_ok']}, "
                         f"{r['band_misses']}")
        print(f"{name} | " + " | ".join(cells), flush=True)
    wrong = {m: sum(rows[n][m]["wrong_ok"] for n in rows) for m in modes}
    ok = {m: sum(rows[n][m]["ok"] for n in rows) for m in modes}
    searched = {m: sum(rows[n][m]["searches"] for n in rows) for m in modes}
    worst = {m: max((rows[n][m]["max_error"] or 0.0) for n in rows) for m in modes}
    misses = {m: sum(rows[n][m]["band_misses"] for n in rows) for m in modes}
    cover = {m: min((rows[n][m]["worst_coverage"] for n in rows if rows[n][m]["worst_coverage"] is not None),
                    default=float("nan")) for m in modes}
    print("# " + "; ".join(f"{m}: ok {ok[m]}, wrong {wrong[m]}, worst {worst[m]:.3f}, band misses {misses[m]} "
                           f"(lowest coverage {cover[m]:.2f}), searches {searched[m]}" for m in modes))
    if args.json:
        args.json.write_text(json.dumps({"args": vars(args) | {"json": str(args.json)}, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
