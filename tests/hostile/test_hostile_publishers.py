"""Hostile (or buggy) publishers against a real ``servoid serve`` on loopback (docs/resources.md).

Each attack of the resource model is replayed on a real zenoh session and bounded: the service's
RSS growth, the models it publishes, the model latency of a legitimate stream published after the
attack, and the time it takes to stop. Figures printed here (``-s``) are the README's reliability
table.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from servoid.core.wire import ENCODING, SampleBatch, samples_key
from servoid.edge.bus import make_config
from servoid.sim import plant, simulate_closed_loop

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
from service_helpers import ServeProcess, free_port, get_models, publish, to_batches, wait_for  # noqa: E402

pytestmark = pytest.mark.bus

MIB = 1 << 20
SERVE_ARGS = ["--window-s", "10", "--update-s", "5", "--order", "2", "--horizon", "10"]


def rss(pid: int) -> int:
    """Resident set size of a process [bytes]."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS")


@pytest.fixture
def service(tmp_path):
    started = []

    def start(*extra: str) -> ServeProcess:
        proc = ServeProcess(tmp_path, [*SERVE_ARGS, *extra], f"serve{len(started)}")
        started.append(proc)
        return proc.wait_ready()

    yield start
    for proc in started:
        proc.kill()


@pytest.fixture
def session():
    """Factory of zenoh client sessions connected to an endpoint (closed at the end)."""
    sessions = []

    def connect(endpoint: str) -> zenoh.Session:
        sessions.append(zenoh.open(make_config(mode="client", connect=[endpoint])))
        return sessions[-1]

    yield connect
    for s in sessions:
        s.close()


def legit_stream(vehicle: str = "good", seed: int = 1) -> list[SampleBatch]:
    data = simulate_closed_loop(plant("servo"), 2001, np.random.default_rng(seed)).signals  # 10 s at 200 Hz
    return to_batches(data, vehicle, "roll", 10)


def warm_rss(svc: ServeProcess, session) -> int:
    """The service's RSS once it has identified a first stream (lazy imports and caches loaded)."""
    legit_latency(session, "warmup")
    return rss(svc.proc.pid)


def legit_latency(session, vehicle: str = "good") -> float:
    """Publish a legitimate 10 s stream; seconds from its last batch to its 10 s model."""
    batches = legit_stream(vehicle)
    publish(session, batches[:-1])
    t0 = time.monotonic()
    publish(session, batches[-1:])
    key = f"servoid/{vehicle}/roll/model"
    wait_for(lambda: get_models(session, key).get(key, {}).get("window", {}).get("end") == pytest.approx(10.0),
             what="the legitimate stream's model")
    return time.monotonic() - t0


def put_raw(session, key: str, payloads: list[bytes]) -> None:
    pub = session.declare_publisher(key, encoding=zenoh.Encoding(ENCODING),
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    wait_for(lambda: pub.matching_status.matching, what=f"a subscriber on {key}")
    for p in payloads:
        pub.put(p)
    pub.undeclare()


class Statuses(dict):
    """The latest status put of every stream (statuses are published, not queryable)."""

    def __init__(self, session):
        super().__init__()
        self.sub = session.declare_subscriber("servoid/*/*/status",
                                              lambda x: self.__setitem__(str(x.key_expr),
                                                                         json.loads(x.payload.to_string())))

    def wait(self, key: str, done=lambda status: True) -> dict:
        return wait_for(lambda: (st := self.get(key)) is not None and done(st) and st, what=f"status {key}")


def stop_time(svc: ServeProcess) -> float:
    t0 = time.monotonic()
    assert svc.stop(signal.SIGTERM) == 0
    return time.monotonic() - t0


def report(name: str, **figures) -> None:
    print(f"\nHOSTILE {name}: " + ", ".join(f"{k} {v}" for k, v in figures.items()))


def test_nan_on_every_other_row_is_rejected_not_held(service, session):
    """Three rounds of five 1.4 MB batches with NaN on every other row (150 000 would-be segments
    each round): rejected whole, and memory does not grow with the rounds."""
    svc = service()
    s = session(svc.endpoint)
    statuses = Statuses(s)
    base = warm_rss(svc, s)
    rng = np.random.default_rng(0)
    n = 60_000
    t = (np.arange(n) * 5000).astype(np.int64)
    r = rng.standard_normal(n)
    r[::2] = np.nan
    growth = []
    for round_ in range(3):
        publish(s, [SampleBatch.of("evil", "roll", 0, k, 200.0, t + k * n * 5000, r, rng.standard_normal(n),
                                   rng.standard_normal(n)) for k in range(5 * round_, 5 * round_ + 5)])
        statuses.wait("servoid/evil/roll/status", lambda st, b=5 * round_ + 5: st["batches"] == b)
        growth.append((rss(svc.proc.pid) - base) / MIB)
    latency = legit_latency(s)
    status = statuses.wait("servoid/evil/roll/status")
    assert status["rejected_fragmented"] == 15 and status["samples"] == 0
    assert max(growth) < 80 and growth[2] - growth[1] < 16, f"RSS growth per round {growth} MiB"
    assert latency < 5.0
    took = stop_time(svc)
    assert took < 5.0 and "rejected by limits (fragmented 15)" in svc.stdout
    report("nan-every-other-row", rss_growth_mib="/".join(f"{g:.0f}" for g in growth),
           legit_latency_s=f"{latency:.2f}", stop_s=f"{took:.2f}")


def test_a_wide_stream_is_refused_and_small_batches_do_not_pile_up(service, session):
    svc = service()
    s = session(svc.endpoint)
    base = warm_rss(svc, s)
    rng = np.random.default_rng(1)
    batches = [SampleBatch.of("evil", "wide", 0, k, 200.0, (np.arange(10) + 10 * k) * 5000,
                              rng.standard_normal(10), rng.standard_normal((10, 64)), rng.standard_normal((10, 64)))
               for k in range(22)]
    publish(s, batches)
    latency = legit_latency(s)
    grown = (rss(svc.proc.pid) - base) / MIB
    assert "servoid/evil/wide/model" not in get_models(s)
    assert grown < 40, f"RSS grew {grown:.0f} MiB"
    took = stop_time(svc)
    assert "stream_too_large 22" in svc.stdout and took < 5.0
    report("wide-stream-1/64/64", rss_growth_mib=f"{grown:.1f}", legit_latency_s=f"{latency:.2f}",
           stop_s=f"{took:.2f}")


def test_samples_seconds_apart_give_no_flood_of_models(service, session):
    """One batch whose samples are 1 s apart (each in its own block), then one contiguous batch
    spanning 12 update blocks: no model flood, and the legitimate stream is not stuck behind."""
    svc = service()
    s = session(svc.endpoint)
    statuses = Statuses(s)
    seen: list[str] = []
    sub = s.declare_subscriber("servoid/evil/*/model", lambda sample: seen.append(str(sample.key_expr)))
    rng = np.random.default_rng(2)
    n = 30_000
    sparse = SampleBatch.of("evil", "sparse", 0, 0, 200.0, np.arange(n, dtype=np.int64) * 1_000_000,
                            *(rng.standard_normal(n) for _ in range(3)))
    data = simulate_closed_loop(plant("servo"), 12_000, np.random.default_rng(3)).signals  # 60 s: 12 blocks
    long = to_batches(data, "evil", "long", 12_000)
    t0 = time.monotonic()
    publish(s, [sparse, *long])
    latency = legit_latency(s)
    busy = time.monotonic() - t0
    wait_for(lambda: "servoid/evil/long/model" in seen, what="the long batch's model")
    sub.undeclare()
    assert statuses.wait("servoid/evil/sparse/status")["rejected_time_span"] == 1
    assert statuses.wait("servoid/evil/long/status")["coalesced_blocks"] == 10
    assert seen.count("servoid/evil/long/model") == 2 and "servoid/evil/sparse/model" not in seen
    assert latency < 5.0
    took = stop_time(svc)
    assert took < 5.0
    report("one-sample-per-block", models=len(seen), legit_latency_s=f"{latency:.2f}", busy_s=f"{busy:.2f}",
           stop_s=f"{took:.2f}")


def test_huge_payloads_are_refused_and_the_queue_is_bounded_in_bytes(service, session):
    svc = service("--queue-mib", "64", "--max-payload-mib", "16")
    s = session(svc.endpoint)
    base = warm_rss(svc, s)
    junk = os.urandom(15 * MIB)
    put_raw(s, samples_key("evil", "junk"), [junk] * 30)  # 450 MiB of undecodable payloads
    put_raw(s, samples_key("evil", "huge"), [os.urandom(20 * MIB)] * 3)  # over the payload limit
    latency = legit_latency(s)
    peak = (rss(svc.proc.pid) - base) / MIB
    took = stop_time(svc)
    stopped = svc.stdout.splitlines()[-1]
    drops = int(stopped.split(" queue drops")[0].rsplit(" ", 1)[1])
    errors = int(stopped.split(" decode errors")[0].rsplit(" ", 1)[1])
    assert errors + drops == 30, stopped  # each junk payload is either refused by the queue or undecodable
    assert "too_large 3" in stopped
    assert peak < 200, f"RSS grew {peak:.0f} MiB"
    report("15-MiB-junk-x30+20-MiB-x3", rss_growth_mib=f"{peak:.0f}", decode_errors=errors, queue_drops=drops,
           legit_latency_s=f"{latency:.2f}", stop_s=f"{took:.2f}")


def test_many_undecodable_keys_leave_no_state_behind(service, session):
    svc = service()
    s = session(svc.endpoint)
    statuses = Statuses(s)
    base = warm_rss(svc, s)
    for k in range(20_000):
        s.put(samples_key(f"v{k}", "x"), b"not a batch")
    latency = legit_latency(s)
    grown = (rss(svc.proc.pid) - base) / MIB
    assert not any(k.startswith("servoid/v") for k in statuses)  # no status for streams that never decoded
    took = stop_time(svc)
    assert "20000 decode errors" in svc.stdout and took < 5.0
    assert grown < 60, f"RSS grew {grown:.0f} MiB"
    report("20k-undecodable-keys", rss_growth_mib=f"{grown:.1f}", legit_latency_s=f"{latency:.2f}",
           stop_s=f"{took:.2f}")


def test_sigterm_in_the_middle_of_an_attack_stops_promptly(service, session):
    svc = service()
    s = session(svc.endpoint)
    rng = np.random.default_rng(4)
    n = 100_000
    batches = [SampleBatch.of("evil", "big", 0, k, 1000.0, (np.arange(n) + k * n) * 1000,
                              *(rng.standard_normal(n) for _ in range(3))) for k in range(20)]
    publish(s, batches)
    took = stop_time(svc)
    assert took < 5.0
    report("sigterm-under-load", stop_s=f"{took:.2f}")


def test_a_closed_stdout_stops_the_service_and_frees_its_port():
    """``servoid serve | head -1``: whether the closed pipe breaks a start-up line or a later one,
    the service ends at once on it or on SIGTERM, never lingering deaf on its port."""
    env = {**os.environ, "CI": "1", "TELEMETRY_ENABLED": "false"}
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "servoid.cli", "serve", "--listen", f"tcp/127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    assert proc.stdout.readline().startswith(b"servoid serve:")
    proc.stdout.close()  # what head does after its line
    time.sleep(1.0)
    t0 = time.monotonic()
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    code = proc.wait(timeout=10)
    took = time.monotonic() - t0
    err = proc.stderr.read().decode()
    proc.stderr.close()
    assert code in (0, 1) and "Traceback" not in err, err
    with socket.socket() as probe:  # the port is free again
        probe.bind(("127.0.0.1", port))
    report("broken-stdout", exit_after_sigterm_s=f"{took:.2f}", code=code)
