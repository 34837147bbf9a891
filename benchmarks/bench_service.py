"""Load benchmark of ``servoid serve`` (not a test): how many 1 kHz actuator streams one service
process sustains on one core, and N shards (``--workers N``) on several, with a model update every
second, no batch lost, and the latency from the last sample of a window to the published model.

Setup (all on 127.0.0.1, scouting off):

* ``servoid serve`` as a subprocess: with ``--workers 0`` one process pinned to ``--service-cpu``;
  with ``--workers N`` the hub and N shard processes (``servoid serve --workers N``), on
  ``--service-cpus``; default options except ``--window-s`` / ``--update-s`` (and ``--rrd`` /
  ``--state-dir`` when asked);
* a fleet of V vehicles × A actuators (``--layouts VxA``; ``--streams N`` = N streams, 8 per vehicle),
  actuator ``i`` flying loop ``i mod 3`` of :func:`servoid.sim.plants.fleet.fleet_plants` (ESC, rate
  axis, servo: every one identifiable, so the service does its full work — judgement, band,
  structure search, tracking);
* ``--publishers P`` processes (pinned to ``--publisher-cpus``) play the drivers in real time:
  every ``--batch-ms`` one batch per stream (``rate · batch`` samples, BLOCK, seq attachment), the
  streams' puts spread over the period as independent drivers would (``--burst``: all at once;
  ``--vehicle-puts``: one driver per vehicle putting its actuators' batches one after the other, the
  vehicles spread over the period, as a vehicle's driver does when its actuators share a clock);
* stream ``i`` runs its vehicle clock with an offset of ``(i mod P)`` batches (``P`` batches per
  update), so block ends — and identifications — are spread over the update period the way
  independent vehicles are; ``--aligned`` puts every block end on the same tick (worst case).

Latency = arrival of a window's first model at a receiver process − put time of the batch that holds
the window's last sample (same host, ``CLOCK_MONOTONIC``: transport both ways included); a judgement
that finishes later republishes the stream's latest window with its verdict (counted apart: "verdict
delay", arrival of the republished model − that put time); "in-service" is
the service's own receive-to-publish maximum from its status. Latency counts the windows ending
after ``--warmup-s`` of each stream's data (default: the window + 10 s, when every stream has its
first structure search behind it); loss is counted over the whole run. "No batch lost" = every
stream's final status reports all published batches, 0 lost batches, 0 queue drops, 0 decode errors,
and every expected model arrived. "Judged in time" = windows after the warm-up whose last model rests on a
judgement at most one window length old (its own, or the one it was tracked or carried from; not "the first
judgement … is under way" nor "no structure yet"). A level passes with no loss, p99 ≤ 50 ms and ≥ 95 %
judged in time. CPU and memory are the service's whole process tree (hub, shards, judge processes); the
judge's CPU (at niceness 10, it takes what the worker leaves) is also shown apart, and CPU per stream is
the rest (the worker, its zenoh threads, the hub); memory per stream = (RSS at the end − RSS before the
first batch) / streams.

Every level carries the speed of the CPUs: :func:`speed_probe` on each before and after it, and one sampler per
CPU during it (:data:`SPEED_SAMPLER`: the share of the level each CPU ran at its fast speed). This VM's CPUs run
the same work at one of two speeds 2× apart (docs/resources.md, "The host's two speeds"), which moves a level
more than most changes do.

``--breakdown`` measures, in this process and without the bus, what one batch and one model cost
the service (decode, window sums, tracked / judged / searched models, JSON) on the same fleet.

    python benchmarks/bench_service.py                              # 32, 48, 64 streams on one core
    python benchmarks/bench_service.py --workers 2 --layouts 100x8,125x8 --publishers 2 --json two.json
    python benchmarks/bench_service.py --breakdown --streams 60
    python benchmarks/bench_service.py --aligned --streams 50,100,200
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import zenoh

from servoid.core.wire import (BUNDLE_ENCODING, ENCODING, MAGIC, MODEL_KEYS, STATUS_KEYS, VERSION, SampleBatch,
                               bundle_key, encode_bundle, model_key, samples_key, status_key)
from servoid.edge.bus import make_config, open_session
from servoid.edge.process import die_with_parent
from servoid.service.pipeline import DEFERRED, JUDGING
from servoid.sim import simulate_closed_loop
from servoid.sim.plants.fleet import fleet_plants

#: The sample-batch header as documented in servoid.core.wire (payloads are built here without the
#: per-batch validation of SampleBatch, so that the publisher is not the bottleneck; checked by decode).
HEADER = struct.Struct("<4sHHIHHHBBQQd")
TARGET_LATENCY_MS = 50.0
#: Windows (after the warm-up) whose final model rests on a judgement at most one window length old, at
#: least: a service that publishes on time but judges too little does not pass.
TARGET_JUDGED_PCT = 95.0


@dataclass(frozen=True, slots=True)
class LevelResult:
    layout: str
    streams: int
    workers: int
    seconds: float
    batches_per_s: float
    samples_per_s: float
    models_received: int
    models_expected: int
    models_ok_pct: float
    batches_reported: int
    batches_published: int
    lost_batches: int
    queue_drops: int
    decode_errors: int
    latency_p50_ms: float
    latency_p95_ms: float
    latency_p99_ms: float
    latency_max_ms: float
    republished: int
    judged_in_time_pct: float
    final_ok_pct: float
    verdict_delay_p50_ms: float
    verdict_delay_p99_ms: float
    in_service_max_ms: float
    service_cpu_pct: float
    steady_cpu_pct: float
    judge_cpu_pct: float
    worker_cpu_pct: float
    cpu_per_stream_pct: float
    cpu_per_batch_us: float
    worker_runqueue_wait_pct: float
    publisher_cpu_pct: float
    publisher_lag_max_ms: float
    rss_start_mib: float
    rss_end_mib: float
    rss_per_stream_kib: float
    judged: int
    tracked: int
    rejudged_on_change: int
    structure_searches: int
    searches_at_once: int = 0
    stale_structures: int = 0
    spare_searches: int = 0
    statuses: dict = field(default_factory=dict)
    probe_before: dict = field(default_factory=dict)  # speed_probe of every CPU before the level and after it
    probe_after: dict = field(default_factory=dict)
    speed_during: dict = field(default_factory=dict)  # speed_summary of every CPU during the level
    service_said: list = field(default_factory=list)  # the service's "the judge is behind" lines and its stop line

    @property
    def no_loss(self) -> bool:
        return (self.lost_batches == self.queue_drops == self.decode_errors == 0
                and self.batches_reported == self.batches_published and self.models_received == self.models_expected)

    @property
    def judged_enough(self) -> bool:
        return self.judged_in_time_pct >= TARGET_JUDGED_PCT

    @property
    def passed(self) -> bool:
        return self.no_loss and self.latency_p99_ms <= TARGET_LATENCY_MS and self.judged_enough


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_tree(pid: int) -> list[int]:
    """``pid`` and its descendants (the hub's shards)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                todo += [int(c) for c in Path(f"/proc/{p}/task/{task}/children").read_text().split()]
        except OSError:
            pass
    return out


def cpu_seconds(pid: int, *, niced: bool | None = None) -> float:
    """User + system CPU of ``pid`` and its descendants [s]; ``niced``: only those at a positive niceness
    (the judge process) or only the others (the worker, its zenoh threads, the hub and shards)."""
    total = 0.0
    for p in process_tree(pid):
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if niced is None or (int(fields[16]) > 0) == niced:
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def rss_kib(pid: int) -> float:
    """Resident memory of ``pid`` and its descendants [KiB]."""
    total = 0
    for p in process_tree(pid):
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except OSError:
            continue
    return float(total)


def runqueue_wait_s(pid: int) -> float:
    """Time the service's workers (main threads) were runnable but not running: other load on their CPU."""
    total = 0.0
    for p in process_tree(pid):
        try:
            total += int(Path(f"/proc/{p}/task/{p}/schedstat").read_text().split()[1]) / 1e9
        except OSError:
            continue
    return total


def stall_probe(cpu: int, seconds: float = 3.0) -> tuple[int, float]:
    """Scheduler stalls (> 10 ms) seen by a busy loop on ``cpu`` before the run: how quiet the machine is."""
    code = ("import os, time; os.sched_setaffinity(0, {%d}); t = time.perf_counter(); end = t + %g; gaps = []\n"
            "while t < end:\n    n = time.perf_counter(); gaps += [n - t] if n - t > 0.01 else []; t = n\n"
            "print(len(gaps), max(gaps, default=0.0))" % (cpu, seconds))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    return int(out[0]), 1e3 * float(out[1])


def speed_probe(cpus) -> dict[str, dict[str, float]]:
    """How fast each CPU runs right now: the best of three of a fixed pure-Python loop (10⁶ iterations) and of
    a fixed set of small FFTs (200 × 4 × 2 048 points), pinned to it [ms]. This VM's CPUs each run at one of
    two speeds that change within seconds and leave no steal time (docs/resources.md, "The host's two
    speeds"): a level's figures are read with the probes before and after it."""
    saved = os.sched_getaffinity(0)
    signal = np.random.default_rng(0).standard_normal((4, 2048))

    def loop():
        s = 0
        for i in range(1_000_000):
            s += i * i

    def ffts():
        for _ in range(200):
            np.fft.irfft(np.fft.rfft(signal, axis=-1) * 1.5, 2048, axis=-1)

    def best(work):
        times = []
        for _ in range(3):
            t = time.perf_counter()
            work()
            times.append(time.perf_counter() - t)
        return round(1e3 * min(times), 1)

    out = {}
    try:
        for cpu in sorted(cpus):
            os.sched_setaffinity(0, {cpu})
            out[str(cpu)] = {"python_ms": best(loop), "fft_ms": best(ffts)}
    finally:
        os.sched_setaffinity(0, saved)
    return out


#: A sample of the speed during a level: the CPU time of 10⁵ pure-Python iterations (≈ 3.5 ms on a fast CPU, 7 on
#: a slow one; CPU time, not wall time, so that sharing the core with the service does not count) every 2 s,
#: one sampler pinned to each CPU: ≈ 0.3 % of it. An idle CPU comes back slow (docs/resources.md): under load the
#: samples read the speed the service gets.
SPEED_SAMPLER = ("import os, sys, time\nos.sched_setaffinity(0, {int(sys.argv[1])})\nparent = os.getppid()\n"
                 "def loop():  # in a function, as speed_probe's: local names (module-level ones take 2x longer)\n"
                 "    s = 0\n    for i in range(100_000):\n        s += i * i\n"
                 "while os.getppid() == parent:  # a benchmark that dies leaves no sampler behind\n"
                 "    t = time.thread_time()\n    loop()\n    try:\n"
                 "        print(round(1e4 * (time.thread_time() - t), 2), flush=True)\n"
                 "    except OSError:  # the benchmark has gone: nobody reads\n        break\n    time.sleep(2.0)\n")


def start_speed_sampler(cpu: int) -> subprocess.Popen:
    """:data:`SPEED_SAMPLER` on ``cpu``: one line per sample, in ms per 10⁶ iterations (as :func:`speed_probe`)."""
    return subprocess.Popen([sys.executable, "-c", SPEED_SAMPLER, str(cpu)], stdout=subprocess.PIPE, text=True)


def speed_samples(sampler: subprocess.Popen) -> list[float]:
    sampler.terminate()
    out, _ = sampler.communicate(timeout=30)
    return [float(line) for line in out.split()]


def speed_summary(samples: list[float], probes: list[dict], cpu: int) -> dict:
    """The samples' median and the share of them at the CPU's fast speed (within 1.4× of the fastest probe or
    sample seen this level on that CPU), and the samples themselves (one every 2 s). The share is relative: a
    level whose probes and samples were all slow reads 100 %; the median is the absolute figure (on this host
    28–37 ms fast, 62–76 ms slow)."""
    if not samples:
        return {}
    fastest = min([*samples, *(p[str(cpu)]["python_ms"] for p in probes if str(cpu) in p)])
    return {"median_ms": round(float(np.median(samples)), 1),
            "fast_pct": round(100 * float(np.mean(np.array(samples) <= 1.4 * fastest)), 1), "samples": samples}


def speed_text(during: dict) -> str:
    return ", ".join(f"CPU {c} {v['median_ms']:g} ({v['fast_pct']:g})" for c, v in during.items() if v)


def probe_text(probe: dict) -> str:
    return ", ".join(f"CPU {c} {v['python_ms']:g}/{v['fft_ms']:g}" for c, v in probe.items())


def _cpus(text: str) -> set[int]:
    return {int(c) for c in str(text).split(",")}


def put_mode(args) -> str:
    if args.burst:
        return "burst"
    if getattr(args, "bundle", False):  # soak_service.py has --bundle but no --vehicle-puts
        return "bundled per-vehicle"
    return "per-vehicle" if getattr(args, "vehicle_puts", False) else "spread"


def start_service(args, endpoint: str, workdir: Path) -> subprocess.Popen:
    workers = getattr(args, "workers", 0)
    cmd = [sys.executable, "-m", "servoid.cli", "serve", "--listen", endpoint, "--id", "bench",
           "--window-s", str(args.window_s), "--update-s", str(args.update_s)]
    cmd += ["--workers", str(workers)] if workers else []
    cmd += ["--judge", args.judge] if getattr(args, "judge", None) else []
    cmd += ["--structure-every", str(args.structure_every)] if getattr(args, "structure_every", None) else []
    if args.rrd:
        cmd += ["--rrd", str(workdir / "bench.rrd")]
        segment = getattr(args, "rrd_segment_mib", None)
        cmd += [] if segment is None else ["--rrd-segment-mib", str(segment)]
    if args.state_dir:
        cmd += ["--state-dir", str(workdir / "state")]
    env = {**os.environ, "CI": "1", "TELEMETRY_ENABLED": "false"}
    if getattr(args, "zenoh_runtime", None) is not None:
        env["ZENOH_RUNTIME"] = args.zenoh_runtime
    out = open(workdir / "serve.out", "w")
    cpus = {args.service_cpu} if not workers else _cpus(getattr(args, "service_cpus", "0,1"))
    proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env,
                            preexec_fn=lambda: (os.sched_setaffinity(0, cpus), die_with_parent()))
    deadline = time.monotonic() + 90
    while "servoid serve: ready" not in (workdir / "serve.out").read_text():
        if proc.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"servoid serve did not start:\n{(workdir / 'serve.out').read_text()}")
        time.sleep(0.05)
    return proc


def receive(endpoint: str, out_path: str, ready, stop) -> None:
    """Child process: stamp model puts on arrival (CLOCK_MONOTONIC, shared with the publishers), keep statuses."""
    die_with_parent()  # a benchmark stopped by a signal leaves no receiver behind
    models: list[tuple[int, str, bytes]] = []
    statuses: dict[str, dict] = {}
    with open_session(make_config(mode="client", connect=[endpoint])) as session:
        subs = [session.declare_subscriber(
                    MODEL_KEYS,
                    lambda smp: models.append((time.monotonic_ns(), str(smp.key_expr), smp.payload.to_bytes()))),
                session.declare_subscriber(
                    STATUS_KEYS,
                    lambda smp: statuses.__setitem__(str(smp.key_expr), json.loads(smp.payload.to_bytes())))]
        ready.set()
        stop.wait()
        for sub in subs:
            sub.undeclare()
    ends = []
    for t, key, body in models:
        obj = json.loads(body)
        info = obj.get("info") or {}
        ends.append((t, key, obj["window"]["end"], obj["status"], info.get("judged_at_block"),
                     info.get("judging_block"), obj.get("message", "")))
    Path(out_path).write_text(json.dumps({"models": ends, "statuses": statuses}))


def open_publishers(endpoint: str, names, *, bundles: bool = False) -> tuple:
    """A client session (a servoid driver's: :func:`servoid.edge.bus.open_session`) and one BLOCK publisher per
    ``(vehicle, actuator)`` (``bundles``: per vehicle, on its bundle key, in order), once the service subscribes."""
    session = open_session(make_config(mode="client", connect=[endpoint]))
    keys = list(dict.fromkeys(bundle_key(v) for v, _ in names)) if bundles else [samples_key(v, a) for v, a in names]
    encoding = zenoh.Encoding(BUNDLE_ENCODING if bundles else ENCODING)
    pubs = [session.declare_publisher(key, encoding=encoding, congestion_control=zenoh.CongestionControl.BLOCK)
            for key in keys]
    while not all(p.matching_status.matching for p in pubs):
        time.sleep(0.01)
    return session, pubs


def payload(vehicle: bytes, actuator: bytes, seq: int, rate: float, t: np.ndarray, values: bytes) -> bytes:
    """A sample batch in the wire format of :mod:`servoid.core.wire` (checked against ``SampleBatch.decode``)."""
    head = HEADER.pack(MAGIC, VERSION, 0, len(t), 1, 1, 1, len(vehicle), len(actuator), 0, seq, rate)
    return b"".join([head, vehicle, actuator, t.astype("<u8").tobytes(), values])


def fleet_names(layout: str) -> list[tuple[str, str]]:
    """``VxA`` → V vehicles ``v000…`` × A actuators ``a0…``; a plain ``N`` → N streams, 8 per vehicle."""
    if "x" in layout:
        vehicles, actuators = (int(x) for x in layout.split("x"))
        return [(f"v{v:03d}", f"a{a}") for v in range(vehicles) for a in range(actuators)]
    return [(f"v{i // 8:03d}", f"a{i % 8}") for i in range(int(layout))]


def fleet_data(rate: float, seconds: float) -> list[np.ndarray]:
    """``(n, 3)`` rows ``[r u y]`` of every fleet loop, ``seconds`` long (replayed in a loop beyond)."""
    n = int(round(rate * max(seconds, 60.0)))
    return [(lambda sig: np.hstack([sig.r, sig.u, sig.y]))(
                simulate_closed_loop(spec, n, np.random.default_rng(1 + k)).signals)
            for k, spec in enumerate(fleet_plants(ts=1.0 / rate))]


def fleet_blocks(data: list[np.ndarray], batch: int) -> list[list[bytes]]:
    out = []
    for rows in data:
        length = len(rows) - len(rows) % batch
        out.append([rows[i:i + batch].astype("<f8").tobytes() for i in range(0, length, batch)])
    return out


def publish(endpoint: str, names: list, indices: list[int], blocks: list[list[bytes]], args_d: dict, start: float,
            offset_us: list[int], cpus: set[int], out_path: str, ready) -> None:
    """Child process: play the drivers of streams ``indices`` in real time; write put times and lag."""
    die_with_parent()
    os.sched_setaffinity(0, cpus)
    rate = args_d["rate"]
    phases = put_phases(names, args_d)
    batch = int(round(rate * args_d["batch_ms"] / 1000))
    step_us = int(round(1e6 / rate))
    ticks = int(round(args_d["duration"] * 1000 / args_d["batch_ms"]))
    update_us = int(round(args_d["update_s"] * 1e6))
    period = args_d["batch_ms"] / 1000
    bundles = args_d["bundle"]
    session, pubs = open_publishers(endpoint, [names[i] for i in indices], bundles=bundles)
    wire = [(names[i][0].encode(), names[i][1].encode()) for i in indices]
    # the puts of one tick: (the first stream's index, its publisher, the streams' positions in ``indices``)
    groups: dict[str, list[int]] = {}
    for j, i in enumerate(indices):
        groups.setdefault(names[i][0] if bundles else str(i), []).append(j)
    puts = [(indices[js[0]], pub, js) for js, pub in zip(groups.values(), pubs)]
    ready.set()
    put_ns: list[tuple[int, int, int]] = []
    lag_max = 0.0
    cpu0 = time.process_time()
    while time.monotonic() < start:
        time.sleep(0.001)
    for k in range(ticks):
        t_rel = step_us * np.arange(k * batch, (k + 1) * batch, dtype=np.int64)
        for first, pub, js in puts:
            due = start + k * period + phases[first] * period
            while (now := time.monotonic()) < due:
                time.sleep(min(due - now, 0.002))
            lag_max = max(lag_max, now - due)
            bodies, ends = [], []
            for j in js:
                i = indices[j]
                t = offset_us[i] + t_rel
                loop = blocks[int(names[i][1][1:]) % len(blocks)]
                bodies.append(payload(*wire[j], k, rate, t, loop[k % len(loop)]))
                ends.append((i, int(t[-1]) + step_us))
            if bundles:
                pub.put(encode_bundle(bodies))
            else:
                pub.put(bodies[0], attachment=f"seq={k}".encode())
            for i, end_us in ends:
                if end_us % update_us == 0:
                    put_ns.append((i, end_us, time.monotonic_ns()))
    cpu = time.process_time() - cpu0
    for p in pubs:
        p.undeclare()
    session.close()
    Path(out_path).write_text(json.dumps({"put_ns": put_ns, "lag_max": lag_max, "cpu_s": cpu}))


def vehicle_numbers(names) -> dict[str, int]:
    """Each vehicle of the fleet ``names`` numbered in order: ``{vehicle: k}``."""
    return {v: k for k, v in enumerate(sorted({v for v, _ in names}))}


def put_phases(names, args_d: dict) -> list[float]:
    """When each stream's batch is put, as a fraction of the batch period."""
    if args_d["burst"]:
        return [0.0] * len(names)
    if args_d["vehicle_puts"] or args_d["bundle"]:
        number = vehicle_numbers(names)
        return [number[v] / len(number) for v, _ in names]
    return [i / len(names) for i in range(len(names))]


def publisher_streams(names, publishers: int) -> list[list[int]]:
    """The streams of each publisher process: whole vehicles in turn (a vehicle has one driver)."""
    owner = {v: k % publishers for v, k in vehicle_numbers(names).items()}
    return [[i for i, (v, _) in enumerate(names) if owner[v] == p] for p in range(publishers)]


def fleet_offsets(n: int, args) -> list[int]:
    """Each stream's first sample time [µs]: the streams' batches spread over an update period (``--aligned``: all
    at 0)."""
    batch, step_us = int(round(args.rate * args.batch_ms / 1000)), int(round(1e6 / args.rate))
    phases = max(int(round(args.update_s * 1000 / args.batch_ms)), 1)
    return [0 if args.aligned else (i % phases) * batch * step_us for i in range(n)]


def start_publishers(ctx, endpoint: str, names, blocks, args, start: float, offset_us: list[int], tmp: str) -> list:
    """``--publishers`` processes putting the fleet's batches from ``start`` (each writes ``tmp/pub<k>.json``), their
    sessions open: ``[(process, ready event), …]``."""
    args_d = {k: getattr(args, k) for k in ("rate", "batch_ms", "duration", "update_s", "burst", "vehicle_puts",
                                            "bundle")}
    cpus = sorted(_cpus(args.publisher_cpus))
    publishers = []
    for p, indices in enumerate(publisher_streams(names, args.publishers)):
        ev = ctx.Event()
        child = ctx.Process(target=publish, args=(endpoint, names, indices, blocks,
                                                  args_d, start, offset_us, {cpus[p % len(cpus)]},
                                                  f"{tmp}/pub{p}.json", ev))
        child.start()
        publishers.append((child, ev))
    for _, ev in publishers:
        ev.wait(120)
    if time.monotonic() > start:
        for child, _ in publishers:
            child.terminate()
        raise SystemExit(f"publishers were not ready before the start ({len(names)} streams): raise the lead time")
    return publishers


def run_level(layout: str, args, blocks) -> LevelResult:
    names = fleet_names(layout)
    n = len(names)
    batch = int(round(args.rate * args.batch_ms / 1000))
    step_us = int(round(1e6 / args.rate))
    ticks = int(round(args.duration * 1000 / args.batch_ms))
    offset_us = fleet_offsets(n, args)
    update_us = int(round(args.update_s * 1e6))
    check = SampleBatch.decode(payload(b"v", b"a", 7, args.rate, np.arange(batch) * step_us, blocks[0][0]))
    assert check.seq == 7 and len(check) == batch
    probe_before = speed_probe(range(os.cpu_count()))
    samplers, speeds = [], {}
    ctx = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory(prefix="bench-serve-") as tmp:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        proc = start_service(args, endpoint, Path(tmp))
        ready, stop = ctx.Event(), ctx.Event()
        receiver = ctx.Process(target=receive, args=(endpoint, f"{tmp}/received.json", ready, stop))
        receiver.start()
        publishers = []
        try:
            ready.wait(60)
            time.sleep(1.0)
            rss0 = rss_kib(proc.pid)
            start = time.monotonic() + 5.0 + n / 200  # publishers' sessions open before it
            publishers += start_publishers(ctx, endpoint, names, blocks, args, start, offset_us, tmp)
            cpu0, wait0 = None, None
            while time.monotonic() < start:
                time.sleep(0.001)
            cpu0, wait0, judge0 = cpu_seconds(proc.pid), runqueue_wait_s(proc.pid), cpu_seconds(proc.pid, niced=True)
            samplers = [(cpu, start_speed_sampler(cpu)) for cpu in range(os.cpu_count())]
            warm_at, warm_cpu = start + (args.warmup_s if args.warmup_s is not None else args.window_s + 10), None
            while any(child.is_alive() for child, _ in publishers):
                if warm_cpu is None and time.monotonic() >= warm_at:
                    warm_cpu = (cpu_seconds(proc.pid), time.monotonic(), cpu_seconds(proc.pid, niced=False))
                time.sleep(0.2)
            elapsed = time.monotonic() - start
            cpu, wait = cpu_seconds(proc.pid) - cpu0, runqueue_wait_s(proc.pid) - wait0
            steady = ((cpu_seconds(proc.pid) - warm_cpu[0]) / (time.monotonic() - warm_cpu[1]) if warm_cpu
                      else float("nan"))
            steady_worker = ((cpu_seconds(proc.pid, niced=False) - warm_cpu[2]) / (time.monotonic() - warm_cpu[1])
                             if warm_cpu else float("nan"))
            judge_cpu = cpu_seconds(proc.pid, niced=True) - judge0
            speeds = {cpu: speed_samples(sampler) for cpu, sampler in samplers}
            time.sleep(max(2.5, 2 * args.update_s))  # last models and the periodic statuses
            rss1 = rss_kib(proc.pid)
        finally:
            for _, sampler in samplers:
                if sampler.poll() is None:
                    sampler.kill()
            for child, _ in publishers:
                if child.is_alive():
                    child.terminate()
            stop.set()
            receiver.join(120)
            proc.send_signal(2)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
        received = json.loads(Path(f"{tmp}/received.json").read_text())
        pubs = [json.loads(Path(f"{tmp}/pub{p}.json").read_text()) for p in range(args.publishers)]
        said = [line for line in Path(f"{tmp}/serve.out").read_text(errors="replace").splitlines()
                if "the judge is behind" in line or "stopped:" in line]
    put_ns = {(i, e): t for pub in pubs for i, e, t in pub["put_ns"]}
    lag_max = max(pub["lag_max"] for pub in pubs)
    pub_cpu = sum(pub["cpu_s"] for pub in pubs)
    result = summarise(layout, names, offset_us, ticks, batch, update_us, put_ns, received, elapsed, cpu,
                       (steady, steady_worker, judge_cpu), wait, lag_max, pub_cpu, (rss0, rss1),
                       getattr(args, "workers", 0),
                       int(1e6 * (args.warmup_s if args.warmup_s is not None else args.window_s + 10)), step_us,
                       args.window_s)
    probe_after = speed_probe(range(os.cpu_count()))
    return replace(result, probe_before=probe_before, probe_after=probe_after,
                   speed_during={str(c): speed_summary(v, [probe_before, probe_after], c) for c, v in speeds.items()},
                   service_said=said)


def summarise(layout, names, offset_us, ticks, batch, update_us, put_ns, received, elapsed, cpu, steady, wait,
              lag_max, pub_cpu, rss, workers, warmup_us, step_us, window_s) -> LevelResult:
    n = len(names)
    index = {model_key(v, a): i for i, (v, a) in enumerate(names)}
    span_end = [o + ticks * batch * step_us for o in offset_us]
    expected = sum(e // update_us - o // update_us for o, e in zip(offset_us, span_end))
    latencies, delays = [], []
    kinds = Counter()
    seen: set[tuple[int, int]] = set()
    final: dict[tuple[int, int], tuple] = {}  # per window after the warm-up: its last model
    for received_ns, key, end, status, judged_at, judging, message in sorted(received["models"]):
        i = index[key]
        kinds[status] += 1
        end_us = int(round(end * 1e6))
        if end_us >= offset_us[i] + warmup_us and (i, end_us) in put_ns:
            # a window's latency is its first model's; a judgement finished later republishes it (its delay)
            (delays if (i, end_us) in seen else latencies).append((received_ns - put_ns[(i, end_us)]) / 1e6)
            final[(i, end_us)] = (status, judged_at, judging, message)
        seen.add((i, end_us))
    window_blocks = round(window_s / (update_us / 1e6))
    in_time = sum(1 for (i, end_us), (status, judged_at, judging, message) in final.items()
                  if message not in (JUDGING, DEFERRED) and (judged_at is None and judging is None
                                             or judged_at is not None and end_us // update_us - 1 - judged_at
                                             <= window_blocks))
    lat = np.array(latencies) if latencies else np.array([np.nan])
    delay = np.array(delays) if delays else np.array([np.nan])
    statuses = [received["statuses"].get(status_key(v, a), {}) for v, a in names]
    total = lambda name: int(sum(s.get(name, 0) or 0 for s in statuses))  # noqa: E731
    models = len(seen)
    return LevelResult(
        layout=layout, streams=n, workers=workers, seconds=round(elapsed, 2),
        batches_per_s=round(n * ticks / elapsed, 1), samples_per_s=round(n * ticks * batch / elapsed, 0),
        models_received=models, models_expected=expected,
        models_ok_pct=round(100 * kinds.get("ok", 0) / max(models, 1), 1),
        batches_reported=total("batches"), batches_published=n * ticks,
        lost_batches=total("lost_batches"), queue_drops=total("queue_drops"), decode_errors=total("decode_errors"),
        latency_p50_ms=round(float(np.percentile(lat, 50)), 2), latency_p95_ms=round(float(np.percentile(lat, 95)), 2),
        latency_p99_ms=round(float(np.percentile(lat, 99)), 2), latency_max_ms=round(float(lat.max()), 2),
        republished=len(received["models"]) - models,
        judged_in_time_pct=round(100 * in_time / max(len(final), 1), 1),
        final_ok_pct=round(100 * sum(f[0] == "ok" for f in final.values()) / max(len(final), 1), 1),
        verdict_delay_p50_ms=round(float(np.percentile(delay, 50)), 1),
        verdict_delay_p99_ms=round(float(np.percentile(delay, 99)), 1),
        in_service_max_ms=round(max((s.get("latency_max_ms") or 0.0) for s in statuses), 2),
        service_cpu_pct=round(100 * cpu / elapsed, 1), steady_cpu_pct=round(100 * steady[0], 1),
        judge_cpu_pct=round(100 * steady[2] / elapsed, 1), worker_cpu_pct=round(100 * steady[1], 1),
        cpu_per_stream_pct=round(100 * steady[1] / n, 3),
        cpu_per_batch_us=round(1e6 * cpu / (n * ticks), 1),
        worker_runqueue_wait_pct=round(100 * wait / elapsed, 1),
        publisher_cpu_pct=round(100 * pub_cpu / elapsed, 1), publisher_lag_max_ms=round(1e3 * lag_max, 2),
        rss_start_mib=round(rss[0] / 1024, 1), rss_end_mib=round(rss[1] / 1024, 1),
        rss_per_stream_kib=round((rss[1] - rss[0]) / n, 1),
        judged=total("judged"), tracked=total("tracked"), rejudged_on_change=total("rejudged_on_change"),
        structure_searches=total("structure_searches"), searches_at_once=total("searches_at_once"),
        stale_structures=total("stale_structures"), spare_searches=total("spare_searches"), statuses=dict(kinds))


def header(args) -> str:
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        commit = "?"
    workers = getattr(args, "workers", 0)
    where = (f"service on CPU {args.service_cpu}" if not workers else
             f"{workers} shards + hub on CPUs {getattr(args, 'service_cpus', '0,1')}")
    return (f"# bench_service: {platform.processor() or platform.machine()}, nproc {os.cpu_count()}, "
            f"python {platform.python_version()}, zenoh {zenoh.__version__ if hasattr(zenoh, '__version__') else '?'}, "
            f"commit {commit}, load {os.getloadavg()[0]:.2f}\n"
            f"# {where}, {getattr(args, 'publishers', 1)} publisher(s) on CPU(s) "
            f"{getattr(args, 'publisher_cpus', args.publisher_cpu)}; {args.rate:g} Hz streams, "
            f"{args.batch_ms:g} ms batches, window {args.window_s:g} s, update {args.update_s:g} s, "
            f"{'aligned' if args.aligned else 'staggered'} block ends, {put_mode(args)} puts, "
            f"{args.duration:g} s per level, judgements {getattr(args, 'judge', None) or 'process (default)'}"
            f"{', recording to .rrd' if args.rrd else ''}{', state dir' if args.state_dir else ''}")


# --- in-process breakdown ---------------------------------------------------------------------------


def breakdown(args, data: list[np.ndarray]) -> dict:
    """What the service's worker spends per batch and per model, measured stage by stage in this process."""
    from servoid.service.pipeline import Pipeline, PipelineConfig
    try:
        from servoid.core.wire import peek
    except ImportError:
        peek = None

    pipeline = Pipeline(PipelineConfig(window_s=args.window_s, update_s=args.update_s))
    names = fleet_names(str(args.breakdown_streams))
    rate, batch = args.rate, int(round(args.rate * args.batch_ms / 1000))
    step_us = int(round(1e6 / rate))
    phases = max(int(round(args.update_s * 1000 / args.batch_ms)), 1)
    warm = int(round((args.window_s + 5) * 1000 / args.batch_ms))
    ticks = warm + int(round(args.breakdown_s * 1000 / args.batch_ms))
    times: dict[str, list[float]] = {k: [] for k in ("decode", "batch", "tracked", "reused", "holdout", "fixed",
                                                      "none", "model_json", "status_json")}
    for k in range(ticks):
        for i, (v, a) in enumerate(names):
            rows = data[int(a[1:]) % len(data)]
            lo = (k * batch) % (len(rows) - batch)
            t = (i % phases) * batch * step_us + step_us * np.arange(k * batch, (k + 1) * batch, dtype=np.int64)
            body = payload(v.encode(), a.encode(), k, rate, t, rows[lo:lo + batch].astype("<f8").tobytes())
            now = k * args.batch_ms / 1000  # host time runs with the data
            t0 = time.perf_counter()
            if peek is None:  # an older servoid (--breakdown of a baseline commit): every batch decoded and fed
                b = SampleBatch.decode(body)
                t1 = time.perf_counter()
                models = pipeline.on_batch(b, now=now).models
            else:  # as the service takes them: the header read, the batch held or fed with the held ones
                header = peek(body)
                t1 = time.perf_counter()
                models = tuple(u for _, result in pipeline.offer(header, body, now=now) for u in result.models)
            t2 = time.perf_counter()
            if k < warm:
                continue
            times["decode"].append(t1 - t0)
            if not models:
                times["batch"].append(t2 - t1)
                continue
            u = models[0]
            s = u.model.structure
            times["none" if s is None else s.selection].append(t2 - t1)
            t3 = time.perf_counter()
            if hasattr(u, "to_json"):
                u.to_json(identified_at=0.0, service="bench")
            else:  # an older servoid (--breakdown of a baseline commit)
                json.dumps(u.to_dict(identified_at=0.0, service="bench"))
            t4 = time.perf_counter()
            json.dumps(pipeline.status(v, a).to_dict(service="bench", time=0.0))
            t5 = time.perf_counter()
            times["model_json"].append(t4 - t3)
            times["status_json"].append(t5 - t4)
    out = {}
    for name, values in times.items():
        a = np.array(values) * 1e6
        out[name] = {"count": len(values), "median_us": round(float(np.median(a)), 1) if len(a) else None,
                     "mean_us": round(float(a.mean()), 1) if len(a) else None}
    batches_per_update = args.update_s * 1000 / args.batch_ms
    models = sum(out[k]["count"] for k in ("tracked", "reused", "holdout", "fixed", "none"))
    per_update = (batches_per_update * (out["decode"]["mean_us"] or 0) + (batches_per_update - 1)
                  * (out["batch"]["mean_us"] or 0)
                  + sum((out[k]["mean_us"] or 0) * out[k]["count"] for k in ("tracked", "reused", "holdout", "fixed",
                                                                                 "none")) / max(models, 1)
                  + (out["model_json"]["mean_us"] or 0) + (out["status_json"]["mean_us"] or 0))
    out["per_stream_update_us"] = round(per_update, 1)
    out["per_batch_us"] = round(per_update / batches_per_update, 1)
    out["streams_per_core_at_100pct"] = int(1e6 * args.update_s / per_update)
    return out


def print_breakdown(out: dict, args) -> None:
    print(f"# in-process cost per stage ({args.breakdown_streams} streams, {args.breakdown_s:g} s after a "
          f"{args.window_s + 5:g} s warm-up, window {args.window_s:g} s, update {args.update_s:g} s)")
    print("stage | count | median µs | mean µs")
    labels = {"decode": "decode (the header, where the service holds batches)",
              "batch": "take a batch (held, or fed with the held ones when it opens a block)"}
    for name in ("decode", "batch", "tracked", "reused", "holdout", "fixed", "none", "model_json", "status_json"):
        row = out[name]
        if row["count"]:
            print(f"{labels.get(name, name)} | {row['count']} | {row['median_us']} | {row['mean_us']}")
    print(f"# per stream and update: {out['per_stream_update_us']} µs ({out['per_batch_us']} µs per batch): at most "
          f"{out['streams_per_core_at_100pct']} streams on one core at 100 % (before zenoh, queue and puts)")
    if "probe_before" in out:
        print(f"# CPU speed probe, python/fft ms: {probe_text(out['probe_before'])} before, "
              f"{probe_text(out['probe_after'])} after (docs/resources.md, \"The host's two speeds\")")


def add_driver_arguments(p: argparse.ArgumentParser) -> None:
    """The drivers' flags: their streams' rate and batches, the publisher processes and their CPUs."""
    p.add_argument("--rate", type=float, default=1000.0, help="samples per second per stream [1000]")
    p.add_argument("--batch-ms", type=float, default=50.0, help="batch period of a driver [50]")
    p.add_argument("--publishers", type=int, default=1, help="publisher processes [1]")
    p.add_argument("--publisher-cpus", default="1", help="CPUs of the publishers, one each in turn [1]")
    p.add_argument("--vehicle-puts", action="store_true", help="a vehicle's actuators put their batches together "
                   "(one driver per vehicle), the vehicles spread over the period")
    p.add_argument("--bundle", action="store_true", help="a vehicle's batches of a tick in one sample on its bundle "
                   "key (a driver's --bundle; implies --vehicle-puts' spread)")
    p.add_argument("--zenoh-runtime", metavar="RON", help="ZENOH_RUNTIME of the receiving process(es) "
                   "(zenoh's threads; default: the service's own)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--streams", help="stream counts to run (8 per vehicle), e.g. 100,200")
    p.add_argument("--layouts", help="fleets to run as VEHICLESxACTUATORS, e.g. 25x8,50x8 [4x8,6x8,8x8]")
    p.add_argument("--duration", type=float, default=60.0, help="seconds of load per level [60]")
    p.add_argument("--judge", choices=("process", "inline"), help="the service's --judge [its default: process]")
    p.add_argument("--structure-every", type=int, metavar="N", help="the service's --structure-every [its default]")
    p.add_argument("--warmup-s", type=float, help="latency counts windows ending after this [window + 10 s]")
    add_driver_arguments(p)
    p.add_argument("--window-s", type=float, default=20.0, help="service window [20]")
    p.add_argument("--update-s", type=float, default=1.0, help="service update period [1]")
    p.add_argument("--workers", type=int, default=0, help="shards (servoid serve --workers N); 0: one process [0]")
    p.add_argument("--aligned", action="store_true", help="every stream's block ends on the same tick")
    p.add_argument("--burst", action="store_true", help="put all streams' batches at once each period "
                   "(default: spread over the period, as independent drivers do)")
    p.add_argument("--rrd", action="store_true", help="let the service record to a .rrd (temporary)")
    p.add_argument("--rrd-segment-mib", type=float, help="the service's --rrd-segment-mib [its default]")
    p.add_argument("--state-dir", action="store_true", help="let the service persist models (temporary)")
    p.add_argument("--service-cpu", type=int, default=0, help="CPU of the single service process [0]")
    p.add_argument("--service-cpus", default="0,1", help="CPUs of the hub and shards with --workers [0,1]")
    p.add_argument("--breakdown", action="store_true", help="measure the cost per stage in this process instead")
    p.add_argument("--breakdown-streams", type=int, default=30, help="streams of --breakdown [30]")
    p.add_argument("--breakdown-s", type=float, default=30.0, help="seconds measured by --breakdown [30]")
    p.add_argument("--json", type=Path, help="write every figure to this file")
    args = p.parse_args(argv)
    args.publisher_cpu = args.publisher_cpus
    data = fleet_data(args.rate, args.duration + args.window_s if not args.breakdown
                      else args.breakdown_s + args.window_s + 5)
    options = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    if args.breakdown:
        here = os.sched_getaffinity(0)
        before = speed_probe(here)
        out = breakdown(args, data) | {"probe_before": before, "probe_after": speed_probe(here)}
        print_breakdown(out, args)
        if args.json:
            args.json.write_text(json.dumps({"args": options, "breakdown": out}, indent=2))
        return 0
    batch = int(round(args.rate * args.batch_ms / 1000))
    blocks = fleet_blocks(data, batch)
    print(header(args), flush=True)
    probe_cpu = args.service_cpu if not args.workers else min(_cpus(args.service_cpus))
    stalls, worst = stall_probe(probe_cpu)
    print(f"# before the run, a busy loop on CPU {probe_cpu} saw {stalls} scheduler stalls > 10 ms in 3 s "
          f"(longest {worst:.0f} ms): latency tails below include such stalls", flush=True)
    print("# CPU speed probe: the best of three of 10⁶ pure-Python iterations / 200 small FFTs on each CPU, in ms "
          "(this VM's CPUs run at one of two speeds, ≈ 2× apart: docs/resources.md, \"The host's two speeds\")",
          flush=True)
    cols = ["layout", "streams", "models (ok %)", "lost", "drops", "p50 ms", "p95 ms", "p99 ms", "max ms",
            "service CPU % (after warm-up)", "worker CPU % (judge)", "worker CPU/stream %", "CPU/batch µs",
            "runq wait %", "pub CPU %", "pub lag ms",
            "RSS MiB", "KiB/stream", "judged/tracked/rejudged/searched", "republished (verdict delay p50/p99 ms)",
            "judged in time % (final ok %)", "CPU speed probe ms, python/fft (before → after)",
            "CPU speed during: median ms (% fast)",
            "result"]
    print(" | ".join(cols), flush=True)
    layouts = (args.layouts.split(",") if args.layouts else
               args.streams.split(",") if args.streams else ["4x8", "6x8", "8x8"])
    results = []
    for layout in layouts:
        res = run_level(layout, args, blocks)
        results.append(res)
        verdict = ("PASS" if res.passed else "MISS loss" if not res.no_loss else
                   "MISS latency" if res.latency_p99_ms > TARGET_LATENCY_MS else "MISS judged")
        print(" | ".join(str(x) for x in [
            res.layout, res.streams, f"{res.models_received}/{res.models_expected} ({res.models_ok_pct})",
            res.lost_batches, res.queue_drops, res.latency_p50_ms, res.latency_p95_ms, res.latency_p99_ms,
            res.latency_max_ms, f"{res.service_cpu_pct} ({res.steady_cpu_pct})",
            f"{res.worker_cpu_pct} ({res.judge_cpu_pct})", res.cpu_per_stream_pct,
            res.cpu_per_batch_us,
            res.worker_runqueue_wait_pct, res.publisher_cpu_pct, res.publisher_lag_max_ms,
            f"{res.rss_start_mib}→{res.rss_end_mib}", res.rss_per_stream_kib,
            f"{res.judged}/{res.tracked}/{res.rejudged_on_change}/{res.structure_searches}",
            f"{res.republished} ({res.verdict_delay_p50_ms}/{res.verdict_delay_p99_ms})",
            f"{res.judged_in_time_pct} ({res.final_ok_pct})",
            f"{probe_text(res.probe_before)} → {probe_text(res.probe_after)}",
            speed_text(res.speed_during), verdict]), flush=True)
    best = max((r.streams for r in results if r.passed), default=0)
    print(f"# sustained with no loss, p99 <= {TARGET_LATENCY_MS:g} ms and >= {TARGET_JUDGED_PCT:g} % of windows "
          f"judged within a window length: {best} streams")
    if args.json:
        args.json.write_text(json.dumps({"header": header(args), "args": options,
                                         "results": [asdict(r) | {"passed": r.passed} for r in results],
                                         "sustained_streams": best}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
