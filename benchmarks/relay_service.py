"""A real ``servoid serve`` forwarding the fleet's samples to a client of its own (not a test).

``servoid serve`` (one process, on ``--service-cpu``) listens on 127.0.0.1; the drivers of
``benchmarks/bench_service.py`` (real time, BLOCK puts) connect to it, and so does a recorder — a zenoh client on
``--relay-cpu`` subscribed to every batch (``bench_intake.py``'s counting peer), which the service must forward.
Reported: what the recorder got of what was put, how far the drivers fell behind their schedule, and the service's
own stop line (batches taken, queue drops). docs/resources.md, "A peer that forwards".

    python benchmarks/relay_service.py --streams 496 --duration 20 --bundle
    python benchmarks/relay_service.py --streams 496 --duration 20 --bundle \\
        --zenoh-runtime '(rx: (handover: app), acc: (handover: app), tx: (handover: app), net: (handover: app))'
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_intake import floor_peer  # noqa: E402
from bench_service import (add_driver_arguments, fleet_blocks, fleet_data, fleet_names, fleet_offsets,  # noqa: E402
                           free_port, start_publishers, start_service)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--streams", type=int, default=496, help="streams (8 per vehicle) [496]")
    p.add_argument("--duration", type=float, default=20.0, help="seconds of load [20]")
    p.add_argument("--service-cpu", type=int, default=0, help="CPU of the service [0]")
    p.add_argument("--relay-cpu", type=int, default=1, help="CPU of the recorder [1]")
    add_driver_arguments(p)
    # the service's defaults and the drivers' spread puts, as bench_service.py's
    p.set_defaults(window_s=20.0, update_s=1.0, burst=False, aligned=False, rrd=False, state_dir=False)
    args = p.parse_args(argv)
    names = fleet_names(str(args.streams))
    blocks = fleet_blocks(fleet_data(args.rate, args.duration), int(round(args.rate * args.batch_ms / 1000)))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory(prefix="relay-service-") as tmp:
        log = Path(tmp) / "serve.out"
        serve = start_service(args, endpoint, Path(tmp))
        try:
            print(next(line for line in log.read_text().splitlines() if "listening" in line), flush=True)
            ctx = multiprocessing.get_context("spawn")
            ready, stop = ctx.Event(), ctx.Event()
            recorder = ctx.Process(target=floor_peer, args=(endpoint, "count", args.relay_cpu, f"{tmp}/relay.json",
                                                            ready, stop, True, None, args.bundle))
            recorder.start()
            ready.wait(60)
            start = time.monotonic() + 5.0 + args.streams / 200
            for child, _ in start_publishers(ctx, endpoint, names, blocks, args, start, fleet_offsets(args.streams,
                                                                                                        args), tmp):
                child.join()
            time.sleep(1.0)
            stop.set()
            recorder.join(20)
        finally:
            serve.terminate()
            serve.wait(30)
        per_sample = args.streams / len({v for v, _ in names}) if args.bundle else 1
        got = round(json.loads(Path(f"{tmp}/relay.json").read_text())["callbacks"] * per_sample)
        lag = max(json.loads(Path(f"{tmp}/pub{k}.json").read_text())["lag_max"] for k in range(args.publishers))
        put = args.streams * int(round(args.duration * 1000 / args.batch_ms))
        print(f"recorder got {got} / {put} batches; the drivers at most {1e3 * lag:.1f} ms behind")
        print(next((line for line in log.read_text().splitlines() if "stopped" in line), "(no stop line)"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
