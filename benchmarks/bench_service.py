"""Load benchmark of ``servoid serve`` (not a test): how many 1 kHz actuator streams one service
process sustains on one core, with a model update every second, no batch lost, and the latency
from the last sample of a window to the published model.

Setup (all on 127.0.0.1, scouting off):

* ``servoid serve`` as a subprocess pinned to one CPU (``--service-cpu``, default 0), default
  options except ``--window-s`` / ``--update-s`` (and ``--rrd`` / ``--state-dir`` when asked);
* this process, pinned to another CPU, plays N drivers in real time: every ``--batch-ms`` it puts
  one batch per stream (``rate · batch`` samples of the simulated 1 kHz servo loop, BLOCK, seq
  attachment), on one zenoh client session, the streams' puts spread over the period as
  independent drivers would (``--burst``: all at once);
* stream ``i`` runs its vehicle clock with an offset of ``(i mod P)`` batches (``P`` batches per
  update), so block ends — and identifications — are spread over the update period the way
  independent vehicles are; ``--aligned`` puts every block end on the same tick (worst case).

Latency = arrival of the model put at a receiver process − put time of the batch that holds the
window's last sample (same host, ``CLOCK_MONOTONIC``: transport both ways included); "in-service"
is the service's own receive-to-publish maximum from its status. The first two updates per stream
are warm-up and not counted. "No batch lost" = every stream's final status reports all published
batches, 0 lost batches, 0 queue drops, 0 decode errors, and every expected model arrived.

    python benchmarks/bench_service.py                        # 100, 200, 250, 300 streams, 30 s each
    python benchmarks/bench_service.py --streams 200 --duration 60 --rrd --state-dir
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
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import zenoh

from servoid.core.wire import (ENCODING, MAGIC, MODEL_KEYS, STATUS_KEYS, VERSION, SampleBatch, model_key, samples_key,
                               status_key)
from servoid.edge.bus import make_config
from servoid.sim import simulate_closed_loop
from servoid.sim.plants.specs import servo

#: The sample-batch header as documented in servoid.core.wire (payloads are built here without the
#: per-batch validation of SampleBatch, so that the publisher is not the bottleneck; checked by decode).
HEADER = struct.Struct("<4sHHIHHHBBQQd")
TARGET_STREAMS = 200
TARGET_LATENCY_MS = 50.0


@dataclass(frozen=True, slots=True)
class LevelResult:
    streams: int
    seconds: float
    batches_per_s: float
    samples_per_s: float
    models_received: int
    models_expected: int
    batches_reported: int
    batches_published: int
    lost_batches: int
    queue_drops: int
    decode_errors: int
    latency_p50_ms: float
    latency_p95_ms: float
    latency_p99_ms: float
    latency_max_ms: float
    in_service_max_ms: float
    service_cpu_pct: float
    worker_runqueue_wait_pct: float
    publisher_lag_max_ms: float

    @property
    def no_loss(self) -> bool:
        return (self.lost_batches == self.queue_drops == self.decode_errors == 0
                and self.batches_reported == self.batches_published and self.models_received == self.models_expected)

    @property
    def passed(self) -> bool:
        return self.no_loss and self.latency_max_ms <= TARGET_LATENCY_MS


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def runqueue_wait_s(pid: int) -> float:
    """Time the service's worker (its main thread) was runnable but not running: other load on its CPU."""
    return int(Path(f"/proc/{pid}/task/{pid}/schedstat").read_text().split()[1]) / 1e9


def stall_probe(cpu: int, seconds: float = 3.0) -> tuple[int, float]:
    """Scheduler stalls (> 10 ms) seen by a busy loop on ``cpu`` before the run: how quiet the machine is."""
    code = ("import os, time; os.sched_setaffinity(0, {%d}); t = time.perf_counter(); end = t + %g; gaps = []\n"
            "while t < end:\n    n = time.perf_counter(); gaps += [n - t] if n - t > 0.01 else []; t = n\n"
            "print(len(gaps), max(gaps, default=0.0))" % (cpu, seconds))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    return int(out[0]), 1e3 * float(out[1])


def start_service(args, endpoint: str, workdir: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "servoid.cli", "serve", "--listen", endpoint, "--id", "bench",
           "--window-s", str(args.window_s), "--update-s", str(args.update_s)]
    if args.rrd:
        cmd += ["--rrd", str(workdir / "bench.rrd")]
    if args.state_dir:
        cmd += ["--state-dir", str(workdir / "state")]
    env = {**os.environ, "CI": "1", "TELEMETRY_ENABLED": "false"}
    out = open(workdir / "serve.out", "w")
    proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env,
                            preexec_fn=lambda: os.sched_setaffinity(0, {args.service_cpu}))
    deadline = time.monotonic() + 60
    while "ready" not in (workdir / "serve.out").read_text():
        if proc.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"servoid serve did not start:\n{(workdir / 'serve.out').read_text()}")
        time.sleep(0.05)
    return proc


def receive(endpoint: str, out_path: str, ready, stop) -> None:
    """Child process: stamp model puts on arrival (CLOCK_MONOTONIC, shared with the publisher), keep statuses."""
    os.sched_setaffinity(0, os.sched_getaffinity(0))
    models: list[tuple[int, str, bytes]] = []
    statuses: dict[str, dict] = {}
    with zenoh.open(make_config(mode="client", connect=[endpoint])) as session:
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
    ends = [(t, key, json.loads(body)["window"]["end"]) for t, key, body in models]
    Path(out_path).write_text(json.dumps({"models": ends, "statuses": statuses}))


def open_publishers(endpoint: str, names) -> tuple:
    """A client session and one BLOCK publisher per ``(vehicle, actuator)``, once the service subscribes."""
    session = zenoh.open(make_config(mode="client", connect=[endpoint]))
    pubs = [session.declare_publisher(samples_key(v, a), encoding=zenoh.Encoding(ENCODING),
                                      congestion_control=zenoh.CongestionControl.BLOCK) for v, a in names]
    while not all(p.matching_status.matching for p in pubs):
        time.sleep(0.01)
    return session, pubs


def payload(vehicle: bytes, actuator: bytes, seq: int, rate: float, t: np.ndarray, values: bytes) -> bytes:
    """A sample batch in the wire format of :mod:`servoid.core.wire` (checked against ``SampleBatch.decode``)."""
    head = HEADER.pack(MAGIC, VERSION, 0, len(t), 1, 1, 1, len(vehicle), len(actuator), 0, seq, rate)
    return b"".join([head, vehicle, actuator, t.astype("<u8").tobytes(), values])


def run_level(n: int, args, data) -> LevelResult:
    batch = int(round(args.rate * args.batch_ms / 1000))
    step_us = int(round(1e6 / args.rate))
    phases = max(int(round(args.update_s * 1000 / args.batch_ms)), 1)
    ticks = int(round(args.duration * 1000 / args.batch_ms))
    offset_us = [0 if args.aligned else (i % phases) * batch * step_us for i in range(n)]
    update_us = int(round(args.update_s * 1e6))
    names = [(f"v{i // 8:03d}", f"a{i % 8}") for i in range(n)]
    length = len(data) - len(data) % batch
    blocks = [data[i:i + batch].astype("<f8").tobytes() for i in range(0, length, batch)]
    check = SampleBatch.decode(payload(b"v", b"a", 7, args.rate, np.arange(batch) * step_us, blocks[0]))
    assert check.seq == 7 and np.array_equal(np.hstack([check.r, check.u, check.y]), data[:batch])
    ctx = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory(prefix="bench-serve-") as tmp:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        proc = start_service(args, endpoint, Path(tmp))
        ready, stop = ctx.Event(), ctx.Event()
        receiver = ctx.Process(target=receive, args=(endpoint, f"{tmp}/received.json", ready, stop))
        receiver.start()
        try:
            ready.wait(60)
            session, pubs = open_publishers(endpoint, names)
            wire_names = [(v.encode(), a.encode()) for v, a in names]
            put_ns: dict[tuple[int, int], int] = {}
            cpu0, wait0, lag_max = cpu_seconds(proc.pid), runqueue_wait_s(proc.pid), 0.0
            start = time.monotonic() + 0.2
            period = args.batch_ms / 1000
            for k in range(ticks):
                values = blocks[k % len(blocks)]
                t_rel = step_us * np.arange(k * batch, (k + 1) * batch, dtype=np.int64)
                for i, ((vehicle, actuator), pub) in enumerate(zip(wire_names, pubs)):
                    due = start + k * period + (0.0 if args.burst else i * period / n)
                    while (now := time.monotonic()) < due:
                        time.sleep(min(due - now, 0.002))
                    lag_max = max(lag_max, now - due)
                    t = offset_us[i] + t_rel
                    pub.put(payload(vehicle, actuator, k, args.rate, t, values), attachment=f"seq={k}".encode())
                    end_us = int(t[-1]) + step_us
                    if end_us % update_us == 0:
                        put_ns[(i, end_us)] = time.monotonic_ns()
            elapsed = time.monotonic() - start
            time.sleep(max(2.5, 2 * args.update_s))  # last models and the periodic statuses
            cpu, wait = cpu_seconds(proc.pid) - cpu0, runqueue_wait_s(proc.pid) - wait0
            for p in pubs:
                p.undeclare()
            session.close()
        finally:
            stop.set()
            receiver.join(60)
            proc.send_signal(2)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
        received = json.loads(Path(f"{tmp}/received.json").read_text())
    return summarise(n, names, offset_us, ticks, batch, step_us, update_us, put_ns, received, elapsed, cpu, wait,
                     lag_max)


def summarise(n, names, offset_us, ticks, batch, step_us, update_us, put_ns, received, elapsed, cpu, wait,
              lag_max) -> LevelResult:
    index = {model_key(v, a): i for i, (v, a) in enumerate(names)}
    first_end = [(o // update_us + 1) * update_us for o in offset_us]
    span_end = [o + ticks * batch * step_us for o in offset_us]
    expected = sum(e // update_us - o // update_us for o, e in zip(offset_us, span_end))
    latencies = []
    for received_ns, key, end in received["models"]:
        i = index[key]
        end_us = int(round(end * 1e6))
        if end_us >= first_end[i] + 2 * update_us and (i, end_us) in put_ns:
            latencies.append((received_ns - put_ns[(i, end_us)]) / 1e6)
    lat = np.array(latencies) if latencies else np.array([np.nan])
    statuses = [received["statuses"].get(status_key(v, a), {}) for v, a in names]
    total = lambda field: int(sum(s.get(field, 0) or 0 for s in statuses))  # noqa: E731
    return LevelResult(
        streams=n, seconds=round(elapsed, 2), batches_per_s=round(n * ticks / elapsed, 1),
        samples_per_s=round(n * ticks * batch / elapsed, 0), models_received=len(received["models"]),
        models_expected=expected, batches_reported=total("batches"), batches_published=n * ticks,
        lost_batches=total("lost_batches"), queue_drops=total("queue_drops"), decode_errors=total("decode_errors"),
        latency_p50_ms=round(float(np.percentile(lat, 50)), 2), latency_p95_ms=round(float(np.percentile(lat, 95)), 2),
        latency_p99_ms=round(float(np.percentile(lat, 99)), 2), latency_max_ms=round(float(lat.max()), 2),
        in_service_max_ms=round(max((s.get("latency_max_ms") or 0.0) for s in statuses), 2),
        service_cpu_pct=round(100 * cpu / elapsed, 1), worker_runqueue_wait_pct=round(100 * wait / elapsed, 1),
        publisher_lag_max_ms=round(1e3 * lag_max, 2))


def header(args) -> str:
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        commit = "?"
    return (f"# bench_service: {platform.processor() or platform.machine()}, nproc {os.cpu_count()}, "
            f"python {platform.python_version()}, zenoh {zenoh.__version__ if hasattr(zenoh, '__version__') else '?'}, "
            f"commit {commit}, load {os.getloadavg()[0]:.2f}\n"
            f"# service on CPU {args.service_cpu}, publisher on CPU {args.publisher_cpu}; {args.rate:g} Hz streams, "
            f"{args.batch_ms:g} ms batches, window {args.window_s:g} s, update {args.update_s:g} s, "
            f"{'aligned' if args.aligned else 'staggered'} block ends, {'burst' if args.burst else 'spread'} puts, "
            f"{args.duration:g} s per level"
            f"{', recording to .rrd' if args.rrd else ''}{', state dir' if args.state_dir else ''}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--streams", default="100,200,250,300", help="stream counts to run [100,200,250,300]")
    p.add_argument("--duration", type=float, default=30.0, help="seconds of load per level [30]")
    p.add_argument("--rate", type=float, default=1000.0, help="samples per second per stream [1000]")
    p.add_argument("--batch-ms", type=float, default=50.0, help="batch period of a driver [50]")
    p.add_argument("--window-s", type=float, default=20.0, help="service window [20]")
    p.add_argument("--update-s", type=float, default=1.0, help="service update period [1]")
    p.add_argument("--aligned", action="store_true", help="every stream's block ends on the same tick")
    p.add_argument("--burst", action="store_true", help="put all streams' batches at once each period "
                   "(default: spread over the period, as independent drivers do)")
    p.add_argument("--rrd", action="store_true", help="let the service record to a .rrd (temporary)")
    p.add_argument("--state-dir", action="store_true", help="let the service persist models (temporary)")
    p.add_argument("--service-cpu", type=int, default=0)
    p.add_argument("--publisher-cpu", type=int, default=1)
    p.add_argument("--json", type=Path, help="write every figure to this file")
    args = p.parse_args(argv)
    os.sched_setaffinity(0, {args.publisher_cpu})
    spec = servo(ts=1.0 / args.rate)
    sig = simulate_closed_loop(spec, 60_000, np.random.default_rng(1)).signals
    data = np.hstack([sig.r, sig.u, sig.y])
    print(header(args), flush=True)
    stalls, worst = stall_probe(args.service_cpu)
    print(f"# before the run, a busy loop on CPU {args.service_cpu} saw {stalls} scheduler stalls > 10 ms in 3 s "
          f"(longest {worst:.0f} ms): latency tails below include such stalls", flush=True)
    cols = ["streams", "batches/s", "samples/s", "models", "lost", "drops", "p50 ms", "p95 ms", "p99 ms", "max ms",
            "in-service max ms", "service CPU %", "worker runq wait %", "pub lag ms", "result"]
    print(" | ".join(cols), flush=True)
    results = []
    for n in (int(s) for s in args.streams.split(",")):
        res = run_level(n, args, data)
        results.append(res)
        verdict = "PASS" if res.passed else ("MISS latency" if res.no_loss else "MISS loss")
        print(" | ".join(str(x) for x in [
            res.streams, res.batches_per_s, int(res.samples_per_s), f"{res.models_received}/{res.models_expected}",
            res.lost_batches, res.queue_drops, res.latency_p50_ms, res.latency_p95_ms, res.latency_p99_ms,
            res.latency_max_ms, res.in_service_max_ms, res.service_cpu_pct, res.worker_runqueue_wait_pct,
            res.publisher_lag_max_ms, verdict]),
              flush=True)
    best = max((r.streams for r in results if r.passed), default=0)
    print(f"# sustained with no loss and max latency <= {TARGET_LATENCY_MS:g} ms: {best} streams "
          f"({'PASS' if best >= TARGET_STREAMS else 'MISS'} target >= {TARGET_STREAMS})")
    if args.json:
        options = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
        args.json.write_text(json.dumps({"args": options, "results": [asdict(r) for r in results]}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
