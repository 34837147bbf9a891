"""The floor under ``servoid serve`` (not a test): what receiving a fleet's batches costs one Python process
on one core before any identification — the part of the service's budget no numerical change can win back.

The drivers are those of ``benchmarks/bench_service.py`` (the fleet loops, real time, one batch per
stream every ``--batch-ms``, puts spread over the period, BLOCK); the service is replaced by a bare
zenoh peer on ``--service-cpu`` listening on 127.0.0.1 (scouting off) that does, per batch, only:

* ``count``: its subscriber callback counts the sample (zenoh's receive path and the callback);
* ``intake``: the service's intake without the pipeline — the callback copies the payload and queues it
  (``sample.payload.to_bytes()``, a deque), a worker thread takes it and reads its header
  (:func:`servoid.core.wire.peek`, names checked against the key), polling every
  :data:`servoid.service.app.POLL_ACTIVE_S` when the queue is empty, as ``servoid serve`` does before
  :meth:`servoid.service.pipeline.Pipeline.offer`;
* ``channel``: the same work, the samples taken from zenoh's FIFO channel by the worker
  (``zenoh.handlers.FifoChannel``, ``try_recv``) instead of handed over by a callback.

``--via-hub``: the peer is instead a client of a zenoh router (its own process, on ``--hub-cpu``) to which the
drivers connect, as a shard of ``servoid serve --workers N`` receives through its hub.

``--relay``: a second subscriber to every batch (a recorder, say), a zenoh client of the peer on ``--relay-cpu``
that counts what it gets: the peer, on the threads ``servoid serve`` gives a peer, then forwards every batch too.

Reported per level: batches received of those put, the peer's CPU (% of one core) and per batch, what is
left of the core for everything else, per stream and second, and the CPUs' speed during the level (as
``bench_service.py`` samples it: this VM's CPUs run at one of two speeds 2× apart).

    python benchmarks/bench_intake.py --streams 112,250,500 --duration 30
    python benchmarks/bench_intake.py --streams 112,250 --duration 20 --via-hub
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import tempfile
import threading
import time
from collections import deque
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_service import (add_driver_arguments, cpu_seconds, fleet_blocks, fleet_data, fleet_names,  # noqa: E402
                           fleet_offsets, free_port, put_mode, speed_probe, speed_samples, speed_summary, speed_text,
                           start_publishers, start_speed_sampler)

MODES = ("count", "intake", "channel")


def hub(endpoint: str, cpu: int, ready, stop) -> None:
    """Child process (``--via-hub``): a zenoh router the drivers and the peer connect to, as ``servoid serve
    --workers N``'s hub is to its shards."""
    from servoid.edge.bus import make_config, open_session
    from servoid.edge.process import die_with_parent

    die_with_parent()
    os.sched_setaffinity(0, {cpu})
    with open_session(make_config(mode="router", listen=[endpoint])):
        ready.set()
        stop.wait()


def floor_peer(endpoint: str, mode: str, cpu: int, out_path: str, ready, stop, client: bool = False,
               zenoh_runtime: str | None = None, bundles: bool = False) -> None:
    """Child process: a zenoh peer that receives every batch and does only what ``mode`` says."""
    from servoid.edge.process import die_with_parent

    if zenoh_runtime is not None:  # read by zenoh when its first session opens
        os.environ["ZENOH_RUNTIME"] = zenoh_runtime
    die_with_parent()
    import zenoh

    from servoid.core.wire import bundle_parts, peek
    from servoid.edge.bus import make_config, open_session

    from servoid.service.app import POLL_ACTIVE_S

    os.sched_setaffinity(0, {cpu})
    received = [0, 0]  # callbacks, headers read
    queue: deque = deque()
    finished = threading.Event()  # a thread's event, as the service's worker polls (not the processes' ``stop``)

    def on_count(sample) -> None:
        received[0] += 1

    def on_intake(sample) -> None:
        received[0] += 1
        queue.append((str(sample.key_expr), sample.payload.to_bytes()))

    def read(key: str, payload: bytes) -> None:
        if bundles:  # as servoid serve reads a vehicle's bundle: its batches one by one, each named by the vehicle
            vehicle = key.split("/")[1]
            received[1] += sum(peek(part).vehicle == vehicle for part in bundle_parts(payload))
            return
        header = peek(payload)
        received[1] += key == f"servoid/{header.vehicle}/{header.actuator}/samples"

    def worker() -> None:
        while not finished.is_set() or queue:
            try:
                key, payload = queue.popleft()
            except IndexError:
                finished.wait(POLL_ACTIVE_S)
                continue
            read(key, payload)

    def channel_worker() -> None:
        while not finished.is_set():
            sample = sub.try_recv()
            if sample is None:
                finished.wait(POLL_ACTIVE_S)
                continue
            received[0] += 1
            read(str(sample.key_expr), sample.payload.to_bytes())

    config = make_config(mode="client", connect=[endpoint]) if client else make_config(mode="peer", listen=[endpoint])
    with open_session(config) as session:
        handler = {"count": on_count, "intake": on_intake, "channel": zenoh.handlers.FifoChannel(1 << 16)}[mode]
        sub = session.declare_subscriber("servoid/*/@all/samples" if bundles else "servoid/*/*/samples", handler)
        thread = threading.Thread(target=channel_worker if mode == "channel" else worker, daemon=True)
        if mode != "count":
            thread.start()
        ready.set()
        stop.wait()
        time.sleep(0.5)
        finished.set()
        if mode != "count":
            thread.join(10)
        sub.undeclare()
    Path(out_path).write_text(json.dumps({"callbacks": received[0], "headers": received[1]}))


def run_level(n: int, mode: str, args, blocks) -> dict:
    names = fleet_names(str(n))
    offset_us = fleet_offsets(n, args)
    ticks = int(round(args.duration * 1000 / args.batch_ms))
    ctx = multiprocessing.get_context("spawn")
    probe_before = speed_probe(range(os.cpu_count()))
    with tempfile.TemporaryDirectory(prefix="bench-intake-") as tmp:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        ready, stop = ctx.Event(), ctx.Event()
        router = None
        if args.via_hub:
            hub_ready = ctx.Event()
            router = ctx.Process(target=hub, args=(endpoint, args.hub_cpu, hub_ready, stop))
            router.start()
            hub_ready.wait(60)
        peer = ctx.Process(target=floor_peer, args=(endpoint, mode, args.service_cpu, f"{tmp}/peer.json", ready, stop,
                                                    args.via_hub, args.zenoh_runtime, args.bundle))
        peer.start()
        ready.wait(60)
        relay = None
        if args.relay:  # counts what the peer forwards to it (a client of the peer)
            relay_ready = ctx.Event()
            relay = ctx.Process(target=floor_peer, args=(endpoint, "count", args.relay_cpu, f"{tmp}/relay.json",
                                                         relay_ready, stop, True, None, args.bundle))
            relay.start()
            relay_ready.wait(60)
        start = time.monotonic() + 5.0 + n / 200
        publishers = start_publishers(ctx, endpoint, names, blocks, args, start, offset_us, tmp)
        while time.monotonic() < start:
            time.sleep(0.001)
        cpu0 = cpu_seconds(peer.pid)
        hub0 = cpu_seconds(router.pid) if router is not None else 0.0
        samplers = [(c, start_speed_sampler(c)) for c in range(os.cpu_count())]  # the CPUs' speed (bench_service)
        try:
            for child, _ in publishers:
                child.join()
            elapsed = time.monotonic() - start
            cpu = cpu_seconds(peer.pid) - cpu0
            hub_cpu = cpu_seconds(router.pid) - hub0 if router is not None else None
        finally:
            speeds = {c: speed_samples(sampler) for c, sampler in samplers}
        stop.set()
        peer.join(60)
        for child in (router, relay):
            if child is not None:
                child.join(10)
        got = json.loads(Path(f"{tmp}/peer.json").read_text())
        relayed = json.loads(Path(f"{tmp}/relay.json").read_text())["callbacks"] if relay is not None else None
        pubs = [json.loads(Path(f"{tmp}/pub{p}.json").read_text()) for p in range(args.publishers)]
    put = n * ticks
    per_sample = n / len({v for v, _ in names}) if args.bundle else 1  # batches per zenoh sample
    batches = got["headers"] if mode != "count" else round(got["callbacks"] * per_sample)
    probes = [probe_before, speed_probe(range(os.cpu_count()))]
    speeds = {str(c): speed_summary(v, probes, c) for c, v in speeds.items()}
    per_stream_left_ms = 1e3 * max(1.0 - cpu / elapsed, 0.0) / n
    return {"streams": n, "mode": mode, "seconds": round(elapsed, 2), "batches_put": put,
            "samples_received": got["callbacks"], "batches_received": batches, "headers_read": got["headers"],
            "batches_per_s": round(batches / elapsed, 1),
            "peer_cpu_pct": round(100 * cpu / elapsed, 1),
            "cpu_per_batch_us": round(1e6 * cpu / max(batches, 1), 1),
            "left_per_stream_ms_per_s": round(per_stream_left_ms, 2),
            "publisher_cpu_pct": round(100 * sum(p["cpu_s"] for p in pubs) / elapsed, 1),
            "hub_cpu_pct": None if hub_cpu is None else round(100 * hub_cpu / elapsed, 1),
            "batches_relayed": None if relayed is None else round(relayed * per_sample),
            "publisher_lag_max_ms": round(1e3 * max(p["lag_max"] for p in pubs), 1), "speed_during": speeds,
            "probe_before": probes[0], "probe_after": probes[1]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--streams", default="112,250,500", help="stream counts (8 per vehicle) [112,250,500]")
    p.add_argument("--modes", default=",".join(MODES), help=f"what the peer does per batch [{','.join(MODES)}]")
    p.add_argument("--duration", type=float, default=30.0, help="seconds of load per level [30]")
    p.add_argument("--service-cpu", type=int, default=0, help="CPU of the peer [0]")
    p.add_argument("--via-hub", action="store_true", help="the peer is a client of a zenoh router the drivers "
                   "connect to, as a shard of servoid serve --workers N is")
    p.add_argument("--hub-cpu", type=int, default=1, help="CPU of the router with --via-hub [1]")
    p.add_argument("--relay", action="store_true", help="a second subscriber, a client of the peer: the peer "
                   "forwards every batch to it")
    p.add_argument("--relay-cpu", type=int, default=1, help="CPU of the --relay subscriber [1]")
    add_driver_arguments(p)
    p.add_argument("--json", type=Path, help="write every figure to this file")
    p.set_defaults(update_s=1.0, burst=False, aligned=False)  # the drivers spread their puts as bench_service's do
    args = p.parse_args(argv)
    modes = args.modes.split(",")
    if not set(modes) <= set(MODES):
        p.error(f"--modes: choose among {', '.join(MODES)}")
    batch = int(round(args.rate * args.batch_ms / 1000))
    blocks = fleet_blocks(fleet_data(args.rate, args.duration), batch)
    print(f"# bench_intake: peer on CPU {args.service_cpu}"
          + (f" (a client of a router on CPU {args.hub_cpu})" if args.via_hub else "")
          + (f", forwarding to a client on CPU {args.relay_cpu}" if args.relay else "")
          + (f", ZENOH_RUNTIME={args.zenoh_runtime}" if args.zenoh_runtime is not None else "")
          + f", {args.publishers} publisher(s) on CPU(s) "
          f"{args.publisher_cpus}; {args.rate:g} Hz streams, {args.batch_ms:g} ms batches, "
          f"{put_mode(args)} puts, {args.duration:g} s per level")
    print("streams | mode | received / put | batches/s | peer CPU % | CPU/batch µs | left per stream ms/s "
          "| publisher CPU % | publisher lag max ms" + (" | hub CPU %" if args.via_hub else "")
          + (" | relayed" if args.relay else "")
          + " | CPU speed during: median ms per 10⁶ iterations (% fast)")
    results = []
    for n in (int(s) for s in args.streams.split(",")):
        for mode in modes:
            r = run_level(n, mode, args, blocks)
            results.append(r)
            print(f"{n} | {mode} | {r['batches_received']}/{r['batches_put']} | {r['batches_per_s']} | "
                  f"{r['peer_cpu_pct']} | {r['cpu_per_batch_us']} | {r['left_per_stream_ms_per_s']} | "
                  f"{r['publisher_cpu_pct']} | {r['publisher_lag_max_ms']} | "
                  + (f"{r['hub_cpu_pct']} | " if args.via_hub else "")
                  + (f"{r['batches_relayed']}/{r['batches_put']} | " if args.relay else "")
                  + speed_text(r['speed_during']),
                  flush=True)
    if args.json:
        args.json.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "results": results},
                                        indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
