"""Soak run of ``servoid serve`` (not a test): one service process fed N simulated 1 kHz actuator
streams for a bounded time, reporting memory growth and lost batches; ``--flood``: one stream
publishing at ``--flood-factor`` × its rate.

Feeding is the one of ``benchmarks/bench_service.py`` (its helpers are reused): the service is a
subprocess pinned to ``--service-cpu``, this process (pinned to ``--publisher-cpu``) puts one 50 ms
batch per stream per period, spread over the period, BLOCK congestion control, seq attachment,
stream ``i``'s clock offset by ``i mod P`` batches, actuator ``a<k>`` flying fleet loop ``k mod 3``;
a receiver process stamps the model puts and keeps the latest status per stream.

Every ``--sample-s`` (10 s) a sampler thread reads the service's ``VmRSS`` (and ``VmHWM``, threads)
from ``/proc/<pid>/status`` and sends a zenoh ``get`` for two model keys (the flooded stream's and the
last stream's), timing the reply. "Start" memory is the first sample at or after ``--warmup-s``
(window fill, default 30 s); growth per hour is the least-squares slope over the samples from
there to the end.

``--flood``: after the warm-up, stream 0 puts ``--flood-factor`` (10) batches back to back in its
slot of every period for ``--flood-s`` (60) s — 10× the batches, 10× the samples per second, with
consecutive seq and a contiguous 1 kHz vehicle clock (so its vehicle time runs 10× faster and it
gets ~10 models a second) — then returns to its nominal rate.

    python benchmarks/soak_service.py                                   # 50 streams, 10 minutes
    python benchmarks/soak_service.py --minutes 1 --streams 50          # smoke run
    python benchmarks/soak_service.py --flood --minutes 1.5             # 30 s warm-up, 60 s flood
    python benchmarks/soak_service.py --streams 128 --bundle --rrd --state-dir  # as the README's serve command
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_service import (
    cpu_seconds,
    fleet_blocks,
    fleet_data,
    free_port,
    header,
    open_publishers,
    payload,
    rss_kib,
    runqueue_wait_s,
    stall_probe,
    start_service,
)
from servoid.core.wire import MODEL_KEYS, STATUS_KEYS, SampleBatch, encode_bundle, model_key, status_key

from servoid.edge.bus import make_config


def proc_status(pid: int) -> dict[str, int]:
    """``VmRSS``, ``VmHWM`` [kB] and ``Threads`` of ``pid`` (empty when the process is gone)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return {}
    out = {}
    for line in text.splitlines():
        name, _, value = line.partition(":")
        if name in ("VmRSS", "VmHWM", "Threads"):
            out[name] = int(value.split()[0])
    return out


def receive(endpoint: str, out_path: str, ready, stop) -> None:
    """Child process: stamp model puts (only the window end is kept, so memory stays small), keep statuses."""
    models: list[tuple[int, str, float]] = []
    statuses: dict[str, dict] = {}

    def on_model(smp):
        now = time.monotonic_ns()
        models.append((now, str(smp.key_expr), json.loads(smp.payload.to_bytes())["window"]["end"]))

    with zenoh.open(make_config(mode="client", connect=[endpoint])) as session:
        subs = [session.declare_subscriber(MODEL_KEYS, on_model),
                session.declare_subscriber(
                    STATUS_KEYS,
                    lambda smp: statuses.__setitem__(str(smp.key_expr), json.loads(smp.payload.to_bytes())))]
        ready.set()
        stop.wait()
        for sub in subs:
            sub.undeclare()
    Path(out_path).write_text(json.dumps({"models": models, "statuses": statuses}))


def get_models(session, keys: list[str], timeout: float = 5.0) -> tuple[int, float]:
    """Replies to a ``get`` on each key, and the slowest round trip [ms]."""
    ok, worst = 0, 0.0
    for key in keys:
        t0 = time.monotonic()
        try:
            for reply in session.get(key, timeout=timeout):
                if reply.ok is not None:
                    ok += 1
        except Exception as exc:  # noqa: BLE001 - a failed get is a finding, not a crash of the soak
            print(f"# get {key} failed: {exc}", file=sys.stderr, flush=True)
        worst = max(worst, 1e3 * (time.monotonic() - t0))
    return ok, worst


def sampler(pid: int, session, keys: list[str], period: float, t0: float, stop: threading.Event,
            samples: list, verbose: bool) -> None:
    next_t = t0
    while not stop.is_set():
        now = time.monotonic()
        if now < next_t:
            stop.wait(next_t - now)
            continue
        st = proc_status(pid)
        st["VmRSS"] = int(rss_kib(pid))  # the process tree (hub and shards with --workers)
        replies, get_ms = get_models(session, keys)
        row = {"t": round(time.monotonic() - t0, 2), "rss_kb": st.get("VmRSS"), "hwm_kb": st.get("VmHWM"),
               "threads": st.get("Threads"), "get_replies": replies, "get_keys": len(keys),
               "get_ms": round(get_ms, 1)}
        samples.append(row)
        if verbose:
            print(f"# t {row['t']:7.1f} s  RSS {(row['rss_kb'] or 0) / 1024:7.1f} MiB  HWM "
                  f"{(row['hwm_kb'] or 0) / 1024:7.1f} MiB  threads {row['threads']}  get {replies}/{len(keys)} "
                  f"in {row['get_ms']} ms", file=sys.stderr, flush=True)
        next_t += period


def run(args, data) -> dict:
    n = args.streams
    batch = int(round(args.rate * args.batch_ms / 1000))
    step_us = int(round(1e6 / args.rate))
    phases = max(int(round(args.update_s * 1000 / args.batch_ms)), 1)
    duration = args.minutes * 60
    if args.flood:
        duration = max(duration, args.warmup_s + args.flood_s)
    period = args.batch_ms / 1000
    ticks = int(round(duration / period))
    flood_from = int(round(args.warmup_s / period)) if args.flood else ticks
    flood_to = int(round((args.warmup_s + args.flood_s) / period)) if args.flood else ticks
    offset_us = [(i % phases) * batch * step_us for i in range(n)]
    update_us = int(round(args.update_s * 1e6))
    names = [(f"v{i // 8:03d}", f"a{i % 8}") for i in range(n)]
    loops = fleet_blocks(data, batch)  # actuator a<k> flies loop k mod 3 (ESC, rate axis, servo)
    check = SampleBatch.decode(payload(b"v", b"a", 7, args.rate, np.arange(batch) * step_us, loops[0][0]))
    assert check.seq == 7 and np.array_equal(np.hstack([check.r, check.u, check.y]), data[0][:batch])
    ctx = multiprocessing.get_context("spawn")
    seq = [0] * n
    put_ns: dict[tuple[int, int], int] = {}
    samples: list[dict] = []
    final: dict = {}
    with tempfile.TemporaryDirectory(prefix="soak-serve-") as tmp:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        proc = start_service(args, endpoint, Path(tmp))
        ready, stop = ctx.Event(), ctx.Event()
        receiver = ctx.Process(target=receive, args=(endpoint, f"{tmp}/received.json", ready, stop))
        receiver.start()
        stop_sampling = threading.Event()
        try:
            ready.wait(60)
            session, pubs = open_publishers(endpoint, names, bundles=args.bundle)
            wire_names = [(v.encode(), a.encode()) for v, a in names]
            # one put per stream at its own instant, or (--bundle) per vehicle, the vehicles spread over the period
            groups = [list(range(k, min(k + 8, n))) for k in range(0, n, 8)] if args.bundle else [[i] for i in range(n)]
            get_keys = [model_key(*names[0])] + ([model_key(*names[-1])] if n > 1 else [])
            cpu0, wait0, lag_max = cpu_seconds(proc.pid), runqueue_wait_s(proc.pid), 0.0
            start = time.monotonic() + 0.2
            thread = threading.Thread(target=sampler, args=(proc.pid, session, get_keys, args.sample_s, start,
                                                            stop_sampling, samples, not args.quiet), daemon=True)
            thread.start()
            died_at = None
            for k in range(ticks):
                if k % 20 == 0 and proc.poll() is not None:
                    died_at = time.monotonic() - start
                    break
                for g, (group, pub) in enumerate(zip(groups, pubs)):
                    due = start + k * period + g * period / len(groups)
                    while (now := time.monotonic()) < due:
                        time.sleep(min(due - now, 0.002))
                    lag_max = max(lag_max, now - due)
                    sent = []  # (stream, seq, body, end of its last sample [µs])
                    for i in group:
                        puts = args.flood_factor if (i == 0 and flood_from <= k < flood_to) else 1
                        for _ in range(puts):
                            s = seq[i]
                            t = offset_us[i] + step_us * np.arange(s * batch, (s + 1) * batch, dtype=np.int64)
                            blocks = loops[(i % 8) % len(loops)]
                            sent.append((i, s, payload(*wire_names[i], s, args.rate, t, blocks[s % len(blocks)]),
                                         int(t[-1]) + step_us))
                            seq[i] = s + 1
                    if args.bundle:
                        pub.put(encode_bundle([body for _, _, body, _ in sent]))
                    for i, s, body, end_us in sent:
                        if not args.bundle:
                            pub.put(body, attachment=f"seq={s}".encode())
                        if end_us % update_us == 0:  # the window's last batch is out: latency counts from here
                            put_ns[(i, end_us)] = time.monotonic_ns()
            elapsed = time.monotonic() - start
            time.sleep(max(2.5, 2 * args.update_s))  # last models and the periodic statuses
            stop_sampling.set()
            thread.join(15)
            final["alive"] = proc.poll() is None
            final["get_replies"], final["get_ms"] = get_models(session, get_keys)
            final["get_keys"] = len(get_keys)
            final["status"] = proc_status(proc.pid)
            final["cpu_s"] = cpu_seconds(proc.pid) - cpu0 if final["alive"] else float("nan")
            final["runq_s"] = runqueue_wait_s(proc.pid) - wait0 if final["alive"] else float("nan")
            final["died_at"] = died_at
            for p in pubs:
                p.undeclare()
            session.close()
        finally:
            stop_sampling.set()
            stop.set()
            receiver.join(60)
            if proc.poll() is None:
                proc.send_signal(2)
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
            final["returncode"] = proc.returncode
            final["recording"] = sorted((f.name, f.stat().st_size) for f in Path(tmp).glob("*.rrd"))
            final["serve_tail"] = (Path(tmp) / "serve.out").read_text().splitlines()[-5:]
        received = json.loads(Path(f"{tmp}/received.json").read_text())
    return summarise(args, names, offset_us, seq, batch, step_us, update_us, put_ns, received, samples, final,
                     elapsed, lag_max)


def summarise(args, names, offset_us, seq, batch, step_us, update_us, put_ns, received, samples, final, elapsed,
              lag_max) -> dict:
    n = len(names)
    index = {model_key(v, a): i for i, (v, a) in enumerate(names)}
    first_end = [(o // update_us + 1) * update_us for o in offset_us]
    span_end = [o + s * batch * step_us for o, s in zip(offset_us, seq)]
    expected = [e // update_us - o // update_us for o, e in zip(offset_us, span_end)]
    got = [0] * n
    latencies, flood_lat = [], []
    seen: set[tuple[int, int]] = set()
    for received_ns, key, end in sorted(received["models"]):
        i = index[key]
        end_us = int(round(end * 1e6))
        if (i, end_us) in seen:  # the window republished with a later judgement: counted apart
            continue
        seen.add((i, end_us))
        got[i] += 1
        if end_us >= first_end[i] + 2 * update_us and (i, end_us) in put_ns:
            (flood_lat if (args.flood and i == 0) else latencies).append((received_ns - put_ns[(i, end_us)]) / 1e6)
    statuses = [received["statuses"].get(status_key(v, a), {}) for v, a in names]
    field = lambda s, f: int(s.get(f, 0) or 0)

    def pct(values):
        a = np.array(values) if values else np.array([np.nan])
        return {f"p{q}": round(float(np.percentile(a, q)), 2) for q in (50, 95, 99)} | {"max": round(float(a.max()), 2)}

    rss = [(s["t"], s["rss_kb"]) for s in samples if s["rss_kb"] is not None]
    after = [(t, r) for t, r in rss if t >= args.warmup_s - 1e-6] or rss
    fit = (np.polyfit([t / 3600 for t, _ in after], [r / 1024 for _, r in after], 1)[0]
           if len(after) >= 2 else float("nan"))
    per_stream = [{"stream": "/".join(names[i]), "published": seq[i], "reported": field(statuses[i], "batches"),
                   "lost_batches": field(statuses[i], "lost_batches"), "queue_drops": field(statuses[i], "queue_drops"),
                   "decode_errors": field(statuses[i], "decode_errors"), "models": got[i], "models_expected": expected[i]}
                  for i in range(n)]
    return {
        "streams": n, "seconds": round(elapsed, 2), "flood": args.flood, "flood_factor": args.flood_factor,
        "batches_published": sum(seq), "batches_reported": sum(p["reported"] for p in per_stream),
        "lost_batches": sum(p["lost_batches"] for p in per_stream),
        "queue_drops": sum(p["queue_drops"] for p in per_stream),
        "decode_errors": sum(p["decode_errors"] for p in per_stream),
        "models_received": sum(got), "models_expected": sum(expected),
        "models_republished": len(received["models"]) - sum(got),
        "latency_ms": pct(latencies), "flood_latency_ms": pct(flood_lat) if args.flood else None,
        "rss_start_mib": round(after[0][1] / 1024, 2) if after else None, "rss_start_t": after[0][0] if after else None,
        "rss_end_mib": round(after[-1][1] / 1024, 2) if after else None, "rss_end_t": after[-1][0] if after else None,
        "rss_max_mib": round(max(r for _, r in rss) / 1024, 2) if rss else None,
        "rss_growth_mib_per_h": round(float(fit), 2),
        "hwm_end_mib": round((final.get("status", {}).get("VmHWM") or 0) / 1024, 2),
        "service_cpu_pct": round(100 * final["cpu_s"] / elapsed, 1),
        "worker_runqueue_wait_pct": round(100 * final["runq_s"] / elapsed, 1),
        "publisher_lag_max_ms": round(1e3 * lag_max, 2),
        "alive_at_end": final["alive"], "died_at_s": final["died_at"], "returncode": final["returncode"],
        "final_get": f"{final['get_replies']}/{final['get_keys']} in {final['get_ms']:.1f} ms",
        "gets_during_run": f"{sum(s['get_replies'] for s in samples)}/{sum(s['get_keys'] for s in samples)}, "
                           f"slowest {max((s['get_ms'] for s in samples), default=float('nan')):.1f} ms",
        "recording_files": len(final["recording"]),
        "recording_mib": round(sum(size for _, size in final["recording"]) / (1 << 20), 1),
        "serve_tail": final["serve_tail"], "per_stream": per_stream, "samples": samples,
    }


def report(res: dict) -> None:
    print(f"# {res['streams']} streams for {res['seconds']} s"
          + (f", stream 0 flooded at {res['flood_factor']}x" if res["flood"] else ""))
    print(f"memory (VmRSS): start {res['rss_start_mib']} MiB (t = {res['rss_start_t']} s), end {res['rss_end_mib']} MiB "
          f"(t = {res['rss_end_t']} s), max {res['rss_max_mib']} MiB, VmHWM {res['hwm_end_mib']} MiB; "
          f"growth {res['rss_growth_mib_per_h']} MiB/h (linear fit after warm-up)")
    if res["recording_files"]:
        print(f"recording: {res['recording_files']} file(s), {res['recording_mib']} MiB")
    print(f"batches: published {res['batches_published']}, counted by the service {res['batches_reported']}; "
          f"lost {res['lost_batches']}, queue drops {res['queue_drops']}, decode errors {res['decode_errors']}")
    print(f"models: {res['models_received']} windows received / {res['models_expected']} expected, "
          f"{res['models_republished']} republished with a later judgement")
    lat = res["latency_ms"]
    print(f"latency (last sample -> model arrival, warm-up excluded{', flood stream excluded' if res['flood'] else ''}): "
          f"p50 {lat['p50']} / p95 {lat['p95']} / p99 {lat['p99']} / max {lat['max']} ms")
    if res["flood"]:
        f = res["flood_latency_ms"]
        print(f"flood stream latency: p50 {f['p50']} / p95 {f['p95']} / p99 {f['p99']} / max {f['max']} ms")
        p = res["per_stream"][0]
        print(f"flood stream {p['stream']}: published {p['published']}, counted {p['reported']}, lost "
              f"{p['lost_batches']}, queue drops {p['queue_drops']}, decode errors {p['decode_errors']}, models "
              f"{p['models']}/{p['models_expected']}")
    print(f"service CPU {res['service_cpu_pct']} %, worker run-queue wait {res['worker_runqueue_wait_pct']} %, "
          f"publisher lag max {res['publisher_lag_max_ms']} ms")
    print(f"alive at end: {res['alive_at_end']} (died at {res['died_at_s']}), get on model keys during the run "
          f"{res['gets_during_run']}, at the end {res['final_get']}; exit code after SIGINT {res['returncode']}")
    print("serve: " + " | ".join(res["serve_tail"][-1:]))
    bad = [p for p in res["per_stream"] if p["published"] != p["reported"] or p["lost_batches"] or p["queue_drops"]
           or p["decode_errors"] or p["models"] != p["models_expected"]]
    for p in bad[:10]:
        print(f"  stream with a difference: {p}")
    print(f"# {'no loss' if not bad else f'{len(bad)} streams with a difference'}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0, help="length of the run [10]")
    p.add_argument("--streams", type=int, default=50, help="1 kHz actuator streams [50]")
    p.add_argument("--warmup-s", type=float, default=30.0, help="memory 'start' is taken after this [30]")
    p.add_argument("--sample-s", type=float, default=10.0, help="RSS / get sampling period [10]")
    p.add_argument("--flood", action="store_true", help="stream 0 at --flood-factor x its rate after the warm-up")
    p.add_argument("--flood-factor", type=int, default=10, help="batches per period of the flooded stream [10]")
    p.add_argument("--flood-s", type=float, default=60.0, help="length of the flood [60]")
    p.add_argument("--rate", type=float, default=1000.0, help="samples per second per stream [1000]")
    p.add_argument("--batch-ms", type=float, default=50.0, help="batch period of a driver [50]")
    p.add_argument("--window-s", type=float, default=20.0, help="service window [20]")
    p.add_argument("--update-s", type=float, default=1.0, help="service update period [1]")
    p.add_argument("--service-cpu", type=int, default=0)
    p.add_argument("--workers", type=int, default=0, help="shards (servoid serve --workers N) [0]")
    p.add_argument("--service-cpus", default="0,1", help="CPUs of the hub and shards with --workers [0,1]")
    p.add_argument("--publisher-cpu", type=int, default=1)
    p.add_argument("--bundle", action="store_true", help="each vehicle's batches (8 streams) as one sample on its "
                   "bundle key (a driver's --bundle), the vehicles spread over the period")
    p.add_argument("--rrd", action="store_true", help="let the service record to a .rrd (temporary)")
    p.add_argument("--rrd-segment-mib", type=float, help="the service's --rrd-segment-mib [its default]")
    p.add_argument("--state-dir", action="store_true", help="let the service persist models (temporary)")
    p.add_argument("--quiet", action="store_true", help="no per-sample lines on stderr")
    p.add_argument("--json", type=Path, help="write every figure (and the RSS samples) to this file")
    args = p.parse_args(argv)
    if args.bundle and args.flood:
        p.error("--bundle and --flood: choose one (a flood is one stream's, a bundle a vehicle's)")
    args.aligned = args.burst = False  # for bench_service's helpers
    args.duration = args.minutes * 60
    os.sched_setaffinity(0, {args.publisher_cpu})
    data = fleet_data(args.rate, 120.0)
    print(header(args).replace("bench_service", "soak_service").replace("per level", "run"), flush=True)
    stalls, worst = stall_probe(args.service_cpu)
    print(f"# before the run, a busy loop on CPU {args.service_cpu} saw {stalls} scheduler stalls > 10 ms in 3 s "
          f"(longest {worst:.0f} ms)", flush=True)
    res = run(args, data)
    report(res)
    if args.json:
        options = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
        args.json.write_text(json.dumps({"args": options, "result": res}, indent=2))
    return 0 if res["alive_at_end"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
