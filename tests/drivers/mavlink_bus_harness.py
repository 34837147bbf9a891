"""Test harness of the driver tests: a zenoh hub recording the bus, CLI subprocesses, comparisons.

Not a test module. Every socket is on 127.0.0.1; the hub is a peer-mode zenoh session listening on a
free port with scouting off (``servoid.edge.bus.make_config``), the drivers connect to it as clients.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import defaultdict

import numpy as np
import zenoh

from servoid.core.wire import SampleBatch
from servoid.drivers.stream import batches_to_arrays
from servoid.edge.bus import make_config

TIMEOUT_S = 60.0


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate, what: str, timeout: float = TIMEOUT_S):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


class Hub:
    """The zenoh hub of a test: peer mode, listening on a free port of 127.0.0.1, recording the bus."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.session = zenoh.open(make_config(mode="peer", listen=[self.endpoint]))
        self._lock = threading.Lock()
        self.batches: dict[tuple[str, str], list[SampleBatch]] = defaultdict(list)
        self.statuses: dict[str, list[dict]] = defaultdict(list)
        self._subs = [self.session.declare_subscriber("servoid/*/*/samples", self._on_batch),
                      self.session.declare_subscriber("servoid/*/link/status", self._on_status)]

    def _on_batch(self, sample) -> None:
        batch = SampleBatch.decode(sample.payload.to_bytes())
        with self._lock:
            self.batches[(batch.vehicle, batch.actuator)].append(batch)

    def _on_status(self, sample) -> None:
        body = json.loads(sample.payload.to_bytes())
        with self._lock:
            self.statuses[body["vehicle"]].append(body)

    def clear(self) -> None:
        with self._lock:
            self.batches.clear()
            self.statuses.clear()

    def last_status(self, vehicle: str = "uav1") -> dict | None:
        with self._lock:
            return self.statuses[vehicle][-1] if self.statuses[vehicle] else None

    def final_run(self, vehicle: str = "uav1", actuator: str = "roll") -> tuple[dict, list[SampleBatch]]:
        """Wait for the final link status and for every batch it counts; returns both."""
        def done():
            with self._lock:
                finals = [s for s in self.statuses[vehicle] if s.get("final")]
                got = list(self.batches[(vehicle, actuator)])
            if finals and len(got) >= finals[-1]["actuators"][actuator]["seq"]:
                return finals[-1], got
            return None
        return wait_until(done, "the final link status and all its batches")

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.session.close()


class Cli:
    """``python -m servoid.cli ARGS`` as a subprocess; stdout/stderr collected by reader threads."""

    def __init__(self, args: list[str]) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "servoid.cli", *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
        self.out: list[str] = []
        self.err: list[str] = []
        self._threads = [threading.Thread(target=self._pump, args=(s, lines), daemon=True)
                         for s, lines in ((self.proc.stdout, self.out), (self.proc.stderr, self.err))]
        for t in self._threads:
            t.start()

    @staticmethod
    def _pump(stream, lines: list[str]) -> None:
        for line in stream:
            lines.append(line.rstrip("\n"))

    def wait_line(self, text: str, timeout: float = TIMEOUT_S) -> str:
        def found():
            if self.proc.poll() is not None and not any(text in line for line in self.out):
                raise AssertionError(f"exited {self.proc.returncode} before {text!r}: {self.err}")
            return next((line for line in self.out if text in line), None)
        return wait_until(found, f"{text!r} on stdout")

    def interrupt(self, signum: int = signal.SIGINT, timeout: float = TIMEOUT_S) -> int:
        """Send ``signum`` (SIGINT or SIGTERM) and wait for the exit status."""
        self.proc.send_signal(signum)
        return self.wait(timeout)

    def wait(self, timeout: float = TIMEOUT_S) -> int:
        rc = self.proc.wait(timeout)
        for t in self._threads:
            t.join(timeout)
        return rc

    def kill(self) -> None:
        """Kill if still running; always reap it and close its pipes."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(TIMEOUT_S)
        for t in self._threads:
            t.join(TIMEOUT_S)
        self.proc.stdout.close()
        self.proc.stderr.close()


def arrays(batches: list[SampleBatch]) -> dict[str, np.ndarray]:
    ordered = sorted(batches, key=lambda b: b.seq)
    assert [b.seq for b in ordered] == list(range(len(ordered))), "batches lost or duplicated"
    return batches_to_arrays(ordered)


def assert_same_windows(a: dict[str, np.ndarray], b: dict[str, np.ndarray], what: str) -> None:
    assert len(a["t_us"]) == len(b["t_us"]), what
    np.testing.assert_array_equal(a["t_us"], b["t_us"], err_msg=f"{what}: t_us grid")
    np.testing.assert_array_equal(a["segment"], b["segment"], err_msg=f"{what}: segment ids")
    for role in ("r", "u", "y"):
        np.testing.assert_allclose(a[role], b[role], rtol=0, atol=1e-12, err_msg=f"{what}: {role}")
