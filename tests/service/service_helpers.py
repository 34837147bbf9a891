"""Helpers of the service tests: simulated streams as sample batches, a ``servoid serve`` subprocess
on a free loopback port, and driver-like publishing (every socket on 127.0.0.1, scouting off)."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from servoid.core.signals import Signals
from servoid.core.wire import SampleBatch
from servoid.sim import PlantSpec, plant

TIMEOUT_S = 30.0


def quiet(name: str) -> PlantSpec:
    """Benchmark plant ``name`` with quiet sensors: windows of 10 s give ``ok`` models."""
    return dataclasses.replace(plant(name), output_noise_std=0.02, input_noise_std=0.01)


def to_batches(signals: Signals, vehicle: str, actuator: str, sizes, *, t0_us: int = 0, seq0: int = 0,
               segment_id: int = 0) -> list[SampleBatch]:
    """Cut ``signals`` into consecutive batches of the given sizes (an int: all the same)."""
    n = signals.n_samples
    ts_us = int(round(signals.ts * 1e6))
    if isinstance(sizes, int):
        sizes = [sizes] * (n // sizes + 1)
    out, i = [], 0
    for size in sizes:
        if i >= n:
            break
        j = min(n, i + int(size))
        t = t0_us + ts_us * np.arange(i, j, dtype=np.int64)
        out.append(SampleBatch.of(vehicle, actuator, segment_id, seq0 + len(out), 1.0 / signals.ts, t,
                               signals.r[i:j], signals.u[i:j], signals.y[i:j]))
        i = j
    return out


def load_script(folder: str, name: str):
    """A script of the repository's ``folder`` (``tools``, ``benchmarks``) as a module, its folder importable
    while it loads (benchmarks import each other)."""
    import importlib.util

    where = Path(__file__).resolve().parents[2] / folder
    spec = importlib.util.spec_from_file_location(name, where / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # its dataclasses look their module up
    sys.path.insert(0, str(where))
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(where))
    return module


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout_s: float = TIMEOUT_S, interval_s: float = 0.05, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def children_of(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (from /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
        except OSError:  # gone meanwhile
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            out.append(int(entry))
    return out


def zenoh_threads(pid: int) -> list[str]:
    """The names of a process's zenoh runtime threads (``<runtime>-<k>``: ``rx-0``, ``app-1``, …)."""
    names = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/comm") as f:
            names.append(f.read().strip())
    return sorted(n for n in names if re.fullmatch(r"(app|rx|tx|acc|net)-\d+", n))


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


class ServeProcess:
    """``python -m servoid.cli serve …`` with its output in files (no pipe can fill up)."""

    def __init__(self, tmp_path: Path, args: list[str], name: str = "serve",
                 env: dict[str, str | None] | None = None):
        """``env``: variables set for the service over this process's (``None``: unset)."""
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.out_path, self.err_path = tmp_path / f"{name}.out", tmp_path / f"{name}.err"
        env = {k: v for k, v in {**os.environ, "CI": "1", "TELEMETRY_ENABLED": "false", **(env or {})}.items()
               if v is not None}
        with open(self.out_path, "wb") as out, open(self.err_path, "wb") as err:
            self.proc = subprocess.Popen([sys.executable, "-m", "servoid.cli", "serve", "--listen", self.endpoint,
                                          *args], stdout=out, stderr=err, env=env)

    @property
    def stdout(self) -> str:
        return self.out_path.read_text()

    @property
    def stderr(self) -> str:
        return self.err_path.read_text()

    def wait_ready(self) -> "ServeProcess":
        def ready():
            if self.proc.poll() is not None:
                raise AssertionError(f"serve exited with {self.proc.returncode}: {self.stderr}")
            return "ready" in self.stdout

        wait_for(ready, what="servoid serve to be ready")
        return self

    def stop(self, sig: int = signal.SIGINT) -> int:
        self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGUSR1)  # the service prints every thread's stack (faulthandler)
            time.sleep(1.0)
            self.kill()
            raise AssertionError(f"serve did not stop within {TIMEOUT_S} s of signal {sig}; its output ends "
                                 f"{self.stdout[-2000:]!r}; its threads:\n{self.stderr[-8000:]}") from None

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=TIMEOUT_S)


def publish(session, batches: list[SampleBatch]) -> None:
    """Put batches as a driver does (BLOCK, encoding, seq attachment), once the service listens."""
    import zenoh

    from servoid.core.wire import ENCODING, samples_key

    publishers = {}
    for b in batches:
        key = samples_key(b.vehicle, b.actuator)
        if key not in publishers:
            pub = session.declare_publisher(key, encoding=zenoh.Encoding(ENCODING),
                                            congestion_control=zenoh.CongestionControl.BLOCK)
            wait_for(lambda p=pub: p.matching_status.matching, what=f"a subscriber on {key}")
            publishers[key] = pub
        publishers[key].put(b.encode(), attachment=f"seq={b.seq}".encode())
    for pub in publishers.values():
        pub.undeclare()


def get_models(session, selector: str = "servoid/*/*/model", timeout_s: float = 5.0) -> dict[str, dict]:
    return {str(r.ok.key_expr): json.loads(r.ok.payload.to_string())
            for r in session.get(selector, timeout=timeout_s) if r.ok is not None}
