"""``servoid drive can``: the live DroneCAN driver against the emulators, judged by what it publishes.

Everything listens on 127.0.0.1 and nothing uses multicast: the CAN hub (``servoid sim canbus``)
and the servo emulator (``servoid sim canservo``) run as subprocesses on free ports, in-process runs
use a private python-can ``virtual`` channel, and a test zenoh hub (a peer session listening on
``tcp/127.0.0.1:<free port>``, scouting off) collects what the driver publishes. The emulator runs
in lock step, so published samples are compared bit for bit with
:func:`~servoid.sim.emulators.can_servo.expected_signals`; timeouts only turn a hang into a failure.
"""

from __future__ import annotations

import json
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest
import zenoh

from servoid.core import Model, Signals, frequency_response_error, identify
from servoid.core.wire import SampleBatch, bundle_parts
from servoid.drivers.can.decode import build_streams
from servoid.drivers.can.driver import DriveConfig, main, run
from servoid.drivers.files.canlog import replay_can_log
from servoid.drivers.mapping import MappingError, parse_mapping
from servoid.drivers.publish import BusPublisher
from servoid.edge.bus import make_config
from servoid.edge.dronecan import CanBusConfig
from servoid.sim import plant
from servoid.sim.emulators.can_servo import ACTUATOR, ServoConfig, expected_signals, run as run_servo

START_TIMEOUT_S = 30.0
RUN_TIMEOUT_S = 120.0
PERIOD_US = 5000
SEED = 0
#: Ticks of the hub run, the emulator author's identification length. The published samples are
#: the loop's samples bit for bit, so the frequency-response error is that of tests/sim/test_can_servo.py
#: (0.105, seed 0) up to where pauses split segments: measured 0.102 with one split, 0.089..0.110 with
#: 0..5 random splits; seeds 0..7 at this length: median 0.105, max 0.24.
HUB_TICKS = 12_000
IDENT_TOLERANCE = 0.2
VIRTUAL_TICKS = 2000


def mapping_toml(vehicle: str, *, extra: str = "", y: str = "uavcan.equipment.actuator.Status[actuator_id=3].position"
                 ) -> str:
    # max_gap_s = 0.5: the emulator (and a loaded test machine) pauses up to ~0.15 s now and then.
    return f"""
[[actuator]]
vehicle = "{vehicle}"
name = "servo3"
rate_hz = 200
max_gap_s = 0.5
{extra}
r = ["uavcan.protocol.debug.KeyValue:SID_R"]
u = ["uavcan.equipment.actuator.ArrayCommand[actuator_id=3].command_value"]
y = ["{y}"]
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stream_arrays(batches: list[SampleBatch]) -> dict[str, np.ndarray]:
    batches = sorted(batches, key=lambda b: b.seq)
    assert [b.seq for b in batches] == list(range(len(batches))), "lost or repeated batches"
    return {"t_us": np.concatenate([b.t_us for b in batches]).astype(np.int64),
            "r": np.vstack([b.r for b in batches]), "u": np.vstack([b.u for b in batches]),
            "y": np.vstack([b.y for b in batches]),
            "segment": np.concatenate([np.full(len(b), b.segment_id) for b in batches])}


def assert_loop_samples(arrays: dict, n: int) -> None:
    """Exactly the first ``n`` ticks of the emulator's loop, on consecutive grid points per segment."""
    expected = expected_signals(plant("servo"), n, SEED)
    assert len(arrays["t_us"]) == n
    for name in ("r", "u", "y"):
        np.testing.assert_array_equal(arrays[name], getattr(expected, name), err_msg=name)
    steps = np.diff(arrays["t_us"])
    assert np.all(steps[np.diff(arrays["segment"]) == 0] == PERIOD_US) and np.all(steps > 0)


# --- the test zenoh hub --------------------------------------------------------------------------

class ZenohHub:
    """A peer session listening on 127.0.0.1 that keeps every sample batch and link status it gets."""

    def __init__(self):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.session = zenoh.open(make_config(mode="peer", listen=[self.endpoint]))
        self._lock = threading.Lock()
        self._batches: dict[tuple[str, str], list[SampleBatch]] = {}
        self._statuses: dict[str, list[dict]] = {}
        self.bundles = 0
        self._subs = [self.session.declare_subscriber("servoid/*/*/samples", self._on_batch),
                      self.session.declare_subscriber("servoid/*/@all/samples", self._on_bundle),
                      self.session.declare_subscriber("servoid/*/link/status", self._on_status)]

    def _on_batch(self, sample) -> None:
        self._keep(SampleBatch.decode(sample.payload.to_bytes()))

    def _on_bundle(self, sample) -> None:
        parts = bundle_parts(sample.payload.to_bytes())
        with self._lock:
            self.bundles += 1
        for part in parts:
            self._keep(SampleBatch.decode(part))

    def _keep(self, batch: SampleBatch) -> None:
        with self._lock:
            self._batches.setdefault((batch.vehicle, batch.actuator), []).append(batch)

    def _on_status(self, sample) -> None:
        body = json.loads(sample.payload.to_bytes())
        with self._lock:
            self._statuses.setdefault(body["vehicle"], []).append(body)

    def batches(self, vehicle: str) -> list[SampleBatch]:
        with self._lock:
            return list(self._batches.get((vehicle, "servo3"), []))

    def statuses(self, vehicle: str) -> list[dict]:
        with self._lock:
            return list(self._statuses.get(vehicle, []))

    def take(self, vehicle: str) -> list[SampleBatch]:
        with self._lock:
            return self._batches.pop((vehicle, "servo3"), [])

    def wait_for_samples(self, vehicle: str, n: int, timeout: float = RUN_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout
        while (got := sum(len(b) for b in self.batches(vehicle))) < n:
            assert time.monotonic() < deadline, f"{vehicle}: {got} of {n} samples"
            time.sleep(0.02)

    def wait_for_token(self, key: str, timeout: float = START_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout
        while True:
            replies = self.session.liveliness().get("servoid/@live/driver/**", timeout=1.0)
            if key in [str(reply.ok.key_expr) for reply in replies if reply.ok]:
                return
            assert time.monotonic() < deadline, f"no liveliness token {key}"
            time.sleep(0.05)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def zenoh_hub():
    hub = ZenohHub()
    yield hub
    hub.close()


# --- subprocess helpers ----------------------------------------------------------------------

class Lines:
    """A subprocess's stdout read line by line in a thread, so waiting for a line can time out."""

    def __init__(self, process: subprocess.Popen):
        self.seen: list[str] = []
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._thread = threading.Thread(target=self._read, args=(process.stdout,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        with stream:
            for line in stream:
                self._queue.put(line)
        self._queue.put(None)

    def wait_for(self, text: str, timeout: float = START_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout
        while not any(text in line for line in self.seen):
            line = self._queue.get(timeout=max(0.01, deadline - time.monotonic()))
            assert line is not None, f"process ended before printing {text!r}: {self.seen}"
            self.seen.append(line)

    def rest(self) -> str:
        self._thread.join(RUN_TIMEOUT_S)
        while (line := self._queue.get_nowait()) is not None:
            self.seen.append(line)
        return "".join(self.seen)


def servoid_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "servoid.cli", *args]


@contextmanager
def reaped(process: subprocess.Popen):
    """Kill the process if it still runs at the end, reap it and close its stderr (stdout: see Lines)."""
    try:
        yield process
    finally:
        if process.poll() is None:
            process.kill()
        process.wait(timeout=RUN_TIMEOUT_S)
        if process.stderr is not None:
            process.stderr.close()


@contextmanager
def can_hub(directory: Path):
    """``servoid sim canbus`` on a free port; yields the port."""
    port_file = directory / "canbus.port"
    process = subprocess.Popen(servoid_cmd("sim", "canbus", "--port", "0", "--port-file", str(port_file)),
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    with reaped(process):
        deadline = time.monotonic() + START_TIMEOUT_S
        while not port_file.exists():
            assert process.poll() is None and time.monotonic() < deadline, "CAN hub did not start"
            time.sleep(0.02)
        yield int(port_file.read_text())
        process.send_signal(signal.SIGINT)


def start_driver(*args: str) -> tuple[subprocess.Popen, Lines]:
    process = subprocess.Popen(servoid_cmd("drive", "can", *args), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
    return process, Lines(process)


# --- the socketcand hub run: live, replayed, identified ------------------------------------------

@dataclass(frozen=True)
class HubRun:
    live: dict[str, np.ndarray]
    statuses: list[dict]
    driver_out: str
    driver_err: str
    driver_code: int
    emulator_out: str
    seconds: float
    truth: Model
    replay: dict[str, np.ndarray]
    replay_counters: dict


@pytest.fixture(scope="module")
def hub_run(tmp_path_factory, zenoh_hub) -> HubRun:
    """One emulator run through the socketcand hub, the driver listening; then its candump log replayed."""
    d = tmp_path_factory.mktemp("hubrun")
    mapping_file = d / "servo3.toml"
    mapping_file.write_text(mapping_toml("hubrun"))
    log, truth = d / "servo.log", d / "truth.json"
    with can_hub(d) as port:
        driver, lines = start_driver("--interface", "socketcand", "--channel", "vcan0", "--host", "127.0.0.1",
                                     "--port", str(port), "--mapping", str(mapping_file),
                                     "--zenoh-connect", zenoh_hub.endpoint, "--driver-id", "can-hubrun")
        with reaped(driver):
            lines.wait_for("publishing")
            started = time.monotonic()
            emulator = subprocess.run(
                servoid_cmd("sim", "canservo", "--interface", "socketcand", "--channel", "vcan0", "--host", "127.0.0.1",
                            "--port", str(port), "--actuator-id", "3", "--plant", "servo", "--seed", str(SEED),
                            "--fast", "--log", str(log), "--truth", str(truth),
                            "--duration", str(HUB_TICKS * PERIOD_US / 1e6)),
                capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
            assert emulator.returncode == 0, emulator.stderr
            zenoh_hub.wait_for_samples("hubrun", HUB_TICKS)
            seconds = time.monotonic() - started
            driver.send_signal(signal.SIGINT)
            driver_code = driver.wait(timeout=RUN_TIMEOUT_S)
            driver_err = driver.stderr.read()
    driver_out = lines.rest()
    live = stream_arrays(zenoh_hub.take("hubrun"))
    statuses = zenoh_hub.statuses("hubrun")
    # What `servoid replay servo.log` does: the same log, through BusPublisher, onto the same hub.
    with zenoh.open(make_config(connect=[zenoh_hub.endpoint])) as session:
        publisher = BusPublisher(session, "can-replay")
        counters = replay_can_log(log, parse_mapping(mapping_file.read_text(), str(mapping_file)), publisher,
                                  speed=None)
        zenoh_hub.wait_for_samples("hubrun", HUB_TICKS)
        publisher.close()
    replay = stream_arrays(zenoh_hub.take("hubrun"))
    return HubRun(live, statuses, driver_out, driver_err, driver_code, emulator.stdout, seconds,
                  Model.from_json(truth.read_text()), replay, counters)


def test_hub_driver_publishes_every_tick_of_the_loop(hub_run):
    assert hub_run.driver_code == 0, hub_run.driver_err
    assert "listening on socketcand vcan0@127.0.0.1:" in hub_run.driver_out
    assert "publishing servoid/hubrun/servo3/samples, servoid/hubrun/link/status" in hub_run.driver_out
    assert "stopped; batches=" in hub_run.driver_out and hub_run.driver_err == ""
    assert_loop_samples(hub_run.live, HUB_TICKS)
    final = hub_run.statuses[-1]
    actuator = final["actuators"]["servo3"]
    assert final["transfers"] == 3 * HUB_TICKS and final["resampled_samples"] == HUB_TICKS
    assert final["bad_packets_total"] == final["error_frames"] == final["bus_errors"] == 0
    assert actuator["lost"] == actuator["non_finite"] == actuator["late"] == 0
    # Segments change only where the sample clock says why (a pause the transfer ids cannot bridge).
    assert len(np.unique(hub_run.live["segment"])) - 1 == final["gaps"] == actuator["relocks"]
    print(f"hub run: {HUB_TICKS} ticks in {hub_run.seconds:.1f} s, {final['messages']} frames, "
          f"{len(hub_run.statuses)} link statuses, {final['gaps']} clock re-anchors")


def test_link_status_goes_out_every_second(hub_run):
    assert len(hub_run.statuses) >= int(hub_run.seconds) - 1
    assert all(s["schema"] == "servoid.link_status/1" and s["link"] == "dronecan" for s in hub_run.statuses)
    frames = [s["messages"] for s in hub_run.statuses]
    assert frames == sorted(frames) and frames[-1] >= 5 * HUB_TICKS


def test_candump_replay_gives_the_live_windows(hub_run):
    """Same samples; the grid anchors (live: receive at the driver, log: the servo's clock) differ by a
    whole number of periods, constant wherever neither clock re-anchored. A pause on a loaded machine
    re-anchors a clock and starts a new segment; the driver's receive clock and the servo's see it a few
    samples apart (measured: a 510 ms pause two samples into a live segment), so the offset is constant
    within each pair of a live and a replayed segment."""
    for name in ("r", "u", "y"):
        np.testing.assert_array_equal(hub_run.replay[name], hub_run.live[name], err_msg=name)
    offset = hub_run.live["t_us"] - hub_run.replay["t_us"]
    assert np.all(offset % PERIOD_US == 0), np.unique(offset)
    pairs = np.stack([hub_run.live["segment"], hub_run.replay["segment"]], axis=1)
    for pair in np.unique(pairs, axis=0):
        assert len(np.unique(offset[(pairs == pair).all(axis=1)])) == 1, pair
    assert hub_run.replay_counters["samples"] == HUB_TICKS and hub_run.replay_counters["log_errors"] == 0


def test_identification_from_the_published_samples_matches_the_truth(hub_run):
    live = hub_run.live
    model = identify(Signals(r=live["r"], u=live["u"], y=live["y"], ts=PERIOD_US / 1e6, segments=live["segment"]),
                     order=2)
    error = frequency_response_error(model, hub_run.truth)
    print(f"hub run identification: N={HUB_TICKS} frequency-response error {error:.3f}")
    assert model.ok and error < IDENT_TOLERANCE, error


# --- in-process runs on python-can virtual --------------------------------------------------------

class Announcements:
    """``out`` for :func:`run`: signals once the driver has said where it publishes."""

    def __init__(self):
        self.text: list[str] = []
        self.ready = threading.Event()

    def write(self, s: str) -> None:
        self.text.append(s)
        if "publishing" in s:
            self.ready.set()

    def flush(self) -> None:
        pass


def _hostile_frames() -> list[can.Message]:
    """Malformed DroneCAN traffic from node 99 on the types the driver decodes, and non-DroneCAN frames."""
    def frame_id(dtid: int) -> int:
        return (16 << 24) | (dtid << 8) | 99
    command, status = frame_id(ACTUATOR.ArrayCommand.default_dtid), frame_id(ACTUATOR.Status.default_dtid)
    ext = dict(is_extended_id=True)
    return [
        can.Message(arbitration_id=command, data=bytes([1, 2, 3, 4, 5, 6, 7, 0x80]), **ext),      # start …
        can.Message(arbitration_id=command, data=bytes([1, 2, 3, 0x40]), **ext),                  # … bad toggle
        can.Message(arbitration_id=status, data=bytes([0xDE, 0xAD, 7, 0, 0, 0, 0, 0x81]), **ext),  # start …
        can.Message(arbitration_id=status, data=bytes([0, 0, 0, 0x61]), **ext),                   # … bad CRC
        can.Message(arbitration_id=status, data=bytes([0xC2]), **ext),                            # no payload
        can.Message(arbitration_id=command, data=b"", **ext),
        can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False),
        can.Message(arbitration_id=0, is_error_frame=True, data=b""),
    ]


def drive_virtual(zenoh_hub: ZenohHub, vehicle: str, ticks: int, *, hostile: bool = False,
                  bundle: bool = False) -> tuple[dict, dict]:
    """The driver (a thread) and the emulator on one private virtual channel; returns samples, final status."""
    bus = CanBusConfig("virtual", f"servoid-drive-{uuid.uuid4().hex[:8]}")
    mapping = parse_mapping(mapping_toml(vehicle), f"{vehicle}.toml")
    stop, out, failure = threading.Event(), Announcements(), []

    def drive() -> None:
        try:
            run(DriveConfig(bus, f"can-{vehicle}", bundle=bundle), mapping, make_config(connect=[zenoh_hub.endpoint]),
                stop, out=out)
        except BaseException as exc:  # reported by the test thread
            failure.append(exc)
            out.ready.set()

    def spray() -> None:
        with can.Bus(interface="virtual", channel=bus.channel) as raw:
            while not stop.is_set():
                for message in _hostile_frames():
                    raw.send(message)
                stop.wait(0.002)

    threads = [threading.Thread(target=drive)] + ([threading.Thread(target=spray)] if hostile else [])
    threads[0].start()
    try:
        assert out.ready.wait(START_TIMEOUT_S) and not failure, failure
        for t in threads[1:]:
            t.start()
        with open("/dev/null", "w") as quiet:
            stats = run_servo(ServoConfig(bus, actuator_id=3, seed=SEED, fast=True, duration_s=ticks * PERIOD_US / 1e6),
                              out=quiet)
        assert stats.statuses_received == ticks and stats.missed_feedback == 0
        zenoh_hub.wait_for_samples(vehicle, ticks)
    finally:
        stop.set()
        for t in threads:
            if t.ident is not None:
                t.join(RUN_TIMEOUT_S)
    assert not failure, failure
    time.sleep(0.2)  # the final link status is the driver's last put
    return stream_arrays(zenoh_hub.take(vehicle)), zenoh_hub.statuses(vehicle)[-1]


def test_virtual_bus_gives_the_hub_windows(zenoh_hub, hub_run):
    arrays, status = drive_virtual(zenoh_hub, "virtual", VIRTUAL_TICKS)
    assert_loop_samples(arrays, VIRTUAL_TICKS)
    for name in ("r", "u", "y"):
        np.testing.assert_array_equal(arrays[name], hub_run.live[name][:VIRTUAL_TICKS], err_msg=name)
    assert status["transfers"] == 3 * VIRTUAL_TICKS and status["bad_packets_total"] == 0


def test_bundled_driver_gives_the_same_samples_in_vehicle_bundles(zenoh_hub, hub_run):
    before = zenoh_hub.bundles
    arrays, status = drive_virtual(zenoh_hub, "bundled", VIRTUAL_TICKS, bundle=True)
    for name in ("r", "u", "y"):
        np.testing.assert_array_equal(arrays[name], hub_run.live[name][:VIRTUAL_TICKS], err_msg=name)
    assert zenoh_hub.bundles > before  # the samples came in bundles (the per-actuator key carries none of them)
    assert status["transfers"] == 3 * VIRTUAL_TICKS and status["bad_packets_total"] == 0


def test_garbage_frames_on_the_bus_are_counted_never_fatal(zenoh_hub):
    ticks = 1000
    arrays, status = drive_virtual(zenoh_hub, "hostile", ticks, hostile=True)
    assert_loop_samples(arrays, ticks)
    bad = status["bad_packets"]
    assert bad.get("bad_framing", 0) > 0 and bad.get("bad_crc", 0) > 0 and bad.get("empty_frame", 0) > 0, bad
    assert status["error_frames"] > 0 and status["standard_frames"] > 0
    assert status["bad_packets_total"] == sum(bad.values())


# --- command line ----------------------------------------------------------------------------------

def test_sigterm_stops_the_driver_with_status_0(tmp_path, zenoh_hub):
    mapping_file = tmp_path / "m.toml"
    mapping_file.write_text(mapping_toml("sigterm"))
    driver, lines = start_driver("--interface", "virtual", "--channel", f"servoid-{uuid.uuid4().hex[:8]}",
                                 "--mapping", str(mapping_file), "--zenoh-connect", zenoh_hub.endpoint,
                                 "--driver-id", "can-sigterm")
    with reaped(driver):
        lines.wait_for("publishing")
        started = time.monotonic()
        zenoh_hub.wait_for_token("servoid/@live/driver/can-sigterm")
        print(f"liveliness token seen after {time.monotonic() - started:.3f} s")
        driver.send_signal(signal.SIGTERM)
        code = driver.wait(timeout=RUN_TIMEOUT_S)
        err = driver.stderr.read()
    assert code == 0, err
    assert "stopped; batches=0 samples=0" in lines.rest()
    deadline = time.monotonic() + 10
    while not zenoh_hub.statuses("sigterm") and time.monotonic() < deadline:
        time.sleep(0.02)
    assert zenoh_hub.statuses("sigterm")[-1]["messages"] == 0


def test_duration_ends_a_run(tmp_path, zenoh_hub, capsys):
    mapping_file = tmp_path / "m.toml"
    mapping_file.write_text(mapping_toml("duration"))
    code = main(["--interface", "virtual", "--channel", f"servoid-{uuid.uuid4().hex[:8]}", "--mapping",
                 str(mapping_file), "--zenoh-connect", zenoh_hub.endpoint, "--duration", "0.3"])
    assert code == 0 and "stopped;" in capsys.readouterr().out


@pytest.mark.parametrize("change, message", [
    (dict(y="uavcan.equipment.actuator.Statu[actuator_id=3].position"), "uavcan.equipment.actuator.Statu"),
    (dict(y="uavcan.equipment.actuator.Status[actuator_id=3].angle"), "no field 'angle'"),
    (dict(y="ATTITUDE.rollspeed"), "is a MAVLink selector"),
    (dict(extra="component_id = 20"), "component_id filters MAVLink sources"),
    (dict(args=["--interface", "socketcand", "--host", "10.0.0.1"]), "loopback"),
    (dict(args=["--interface", "udp_multicast"]), "multicast"),
    (dict(args=["--driver-id", "a/b"]), "--driver-id"),
    (dict(args=["--mapping", "/nonexistent/m.toml"]), "cannot read mapping file"),
    (dict(zenoh="tcp/127.0.0.1:PORT"), "Unable to connect"),
    (dict(zenoh="tcp/10.1.2.3:7447"), "refused"),
])
def test_unusable_arguments_exit_2_with_one_line(change, message, tmp_path, zenoh_hub, capsys):
    mapping_file = tmp_path / "m.toml"
    mapping_file.write_text(mapping_toml("cli", **{k: v for k, v in change.items() if k in ("y", "extra")}))
    port = str(free_port())
    argv = ["--interface", "virtual", "--channel", f"servoid-{uuid.uuid4().hex[:8]}", "--mapping", str(mapping_file),
            "--zenoh-connect", change.get("zenoh", zenoh_hub.endpoint).replace("PORT", port), "--duration", "0"]
    argv += [a.replace("PORT", port) for a in change.get("args", [])]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


# --- selector resolution -------------------------------------------------------------------------

@pytest.mark.parametrize("selector, message", [
    ("uavcan.equipment.actuator.Statu.position", "not a DroneCAN message type"),
    ("uavcan.protocol.GetNodeInfo.name", "a service, not a message"),
    ("uavcan.Timestamp.usec", "no default data type id"),
    ("uavcan.equipment.actuator.Status[actuator_id=3].angle", "has no field 'angle'"),
    ("uavcan.equipment.actuator.Status[node=3].position", "no field 'node' to filter on"),
    ("uavcan.equipment.actuator.Status[actuator_id=300].position", "outside its range 0..255"),
    ("uavcan.equipment.esc.Status[voltage=3].rpm", "not an integer field"),
    ("uavcan.equipment.esc.RawCommand.cmd", "is an array; add [i]"),
    ("uavcan.equipment.esc.RawCommand.cmd[20]", "at most 20 elements"),
    ("uavcan.equipment.esc.Status.rpm[0]", "is not an array"),
    ("uavcan.equipment.actuator.ArrayCommand.commands[0]", "not numbers"),
    ("uavcan.equipment.actuator.Status:SID_R", "no key/value fields"),
    ("uavcan.protocol.debug.KeyValue:" + "K" * 59, "longer than the 58 bytes"),
    ("ATTITUDE.rollspeed", "is a MAVLink selector"),
])
def test_unusable_selectors_name_themselves(selector, message):
    mapping = parse_mapping(mapping_toml("sel", y=selector), "sel.toml")
    with pytest.raises(MappingError) as err:
        build_streams(mapping)
    assert message in str(err.value) and selector in str(err.value) and "sel.toml" in str(err.value)


def test_design_selectors_resolve():
    mapping = parse_mapping(mapping_toml("sel", y="uavcan.equipment.esc.Status[esc_index=0].rpm")
                            .replace('u = ["', 'u = ["uavcan.equipment.esc.RawCommand.cmd[0]", "'), "ok.toml")
    (stream,) = build_streams(mapping)
    kinds = [(c.type_name, c.field, c.index, c.elements, c.key) for c in stream.channels]
    assert kinds == [("uavcan.protocol.debug.KeyValue", "value", None, None, b"SID_R"),
                     ("uavcan.equipment.esc.RawCommand", "cmd", 0, None, None),
                     ("uavcan.equipment.actuator.ArrayCommand", "command_value", None, "commands", None),
                     ("uavcan.equipment.esc.Status", "rpm", None, None, None)]
