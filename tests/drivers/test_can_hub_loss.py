"""The CAN hub going away and coming back: the driver keeps running without spinning on the dead socket,
reports the link as down and reconnects to the restarted hub on the same port."""

from __future__ import annotations

import json
import os
import signal
import threading
import socket
import subprocess
import sys
import time

import pytest
import zenoh

from servoid.edge.bus import make_config

MAPPING = """
[[actuator]]
vehicle = "bench"
name = "servo3"
rate_hz = 200
r = ["uavcan.protocol.debug.KeyValue:SID_R"]
u = ["uavcan.equipment.actuator.ArrayCommand[actuator_id=3].command_value"]
y = ["uavcan.equipment.actuator.Status[actuator_id=3].position"]
"""


def _start(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "servoid.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def _wait_file(path, proc, timeout=30.0) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and path.read_text().strip():
            return path.read_text().strip()
        if proc.poll() is not None:
            pytest.fail(f"hub exited early: {proc.stderr.read()}")
        time.sleep(0.05)
    pytest.fail("hub did not write its port")


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


class _Statuses:
    """Link statuses of vehicle ``bench`` as they arrive on zenoh."""

    def __init__(self, session):
        self._lock = threading.Lock()
        self.items: list[dict] = []
        self._sub = session.declare_subscriber("servoid/bench/link/status", self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.items.append(json.loads(sample.payload.to_bytes()))

    def wait_for(self, predicate, what: str, proc, timeout: float = 20.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                hit = next((s for s in reversed(self.items) if predicate(s)), None)
            if hit is not None:
                return hit
            if proc.poll() is not None:
                pytest.fail(f"driver exited ({proc.returncode}) waiting for {what}: {proc.stderr.read()}")
            time.sleep(0.05)
        pytest.fail(f"no link status with {what} within {timeout} s")


def test_driver_survives_a_hub_restart(tmp_path):
    port_file, mapping = tmp_path / "port", tmp_path / "m.toml"
    mapping.write_text(MAPPING)
    hub = _start("sim", "canbus", "--port", "0", "--port-file", str(port_file))
    hub2 = driver = None
    try:
        port = _wait_file(port_file, hub)
        # The driver opens its zenoh session first: give it a peer to connect to.
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            zport = s.getsockname()[1]
        peer = zenoh.open(make_config(mode="peer", listen=[f"tcp/127.0.0.1:{zport}"]))
        try:
            statuses = _Statuses(peer)
            driver = _start("drive", "can", "--interface", "socketcand", "--channel", "vcan0", "--host", "127.0.0.1",
                            "--port", port, "--mapping", str(mapping), "--zenoh-connect", f"tcp/127.0.0.1:{zport}")
            first = statuses.wait_for(lambda s: s.get("link_up") is True, "link_up true", driver)
            assert first["bus_reconnects"] == 0 and first["bus_disconnects"] == 0
            hub.send_signal(signal.SIGINT)
            hub.wait(timeout=30)
            down = statuses.wait_for(lambda s: s.get("link_up") is False, "link_up false", driver)
            # The first status after the loss may follow the first retry (a loaded machine): its last error is then
            # the refused reconnect; the loss's own cause is checked in the log below.
            assert down["bus_disconnects"] == 1
            assert any(cause in down["bus_last_error"] for cause in ("closed the connection", "Connection refused"))
            # Down and retrying every second: alive, and not spinning on the dead socket.
            cpu0, t0 = _cpu_s(driver.pid), time.monotonic()
            time.sleep(3.0)
            cpu = _cpu_s(driver.pid) - cpu0
            assert driver.poll() is None
            assert cpu < 0.5 * (time.monotonic() - t0), f"driver used {cpu:.2f} s CPU in 3 s while the hub was down"
            assert statuses.wait_for(lambda s: s.get("link_up") is False, "link_up false", driver)["bus_reconnects"] == 0
            # The hub comes back on the same port: the driver reopens the bus.
            hub2 = _start("sim", "canbus", "--port", port)
            up = statuses.wait_for(lambda s: s.get("bus_reconnects", 0) >= 1 and s.get("link_up") is True,
                                   "a reconnect", driver)
            assert up["bus_disconnects"] == 1
            driver.send_signal(signal.SIGINT)
            out, err = driver.communicate(timeout=30)
            assert driver.returncode == 0, err
            assert "bus lost: the socketcand server closed the connection" in err, err
            assert f"bus reopened on socketcand vcan0@127.0.0.1:{port}" in out, out
            assert "stopped; batches=" in out and "bus_reconnects=1" in out, out
            assert "Traceback" not in err
        finally:
            peer.close()
    finally:
        for proc in (driver, hub, hub2):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
            if proc is not None:
                proc.stdout.close()
                proc.stderr.close()
