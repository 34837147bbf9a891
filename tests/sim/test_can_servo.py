"""``servoid sim canservo`` and the DroneCAN driver it runs on (``servoid.edge.dronecan``).

In-process runs use python-can's ``virtual`` interface on a channel private to the test; the
socketcand path through the hub is covered in ``test_can_hub.py``. The emulator runs in lock step,
so recorded data are compared bit for bit with :func:`expected_signals`; no assertion depends on
how fast this machine is.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import uuid
from pathlib import Path

import can
import dronecan
import numpy as np
import pytest

from servoid.core import Model, frequency_response_error, identify
from servoid.edge.dronecan import CanBusConfig, PythonCanDriver, open_node
from servoid.sim import plant
from servoid.sim.emulators.can_servo import (ACTUATOR, KEY_VALUE, ConfigError, LoopRecorder, ServoConfig, expected_signals,
                                   main, resolve_plant, run)

RUN_TIMEOUT_S = 120.0

#: Identification from a 12 000-sample (60 s) recording, seed 0. Measured on this code: 0.105.
#: Seeds 0..11 at this length: median 0.105, max 0.29; the core benchmark (batch simulator,
#: tests/core/test_core_servo_benchmark.py) has median 0.204 at N = 5e3 and 0.132 at N = 2e4.
IDENT_SAMPLES = 12_000
IDENT_TOLERANCE = 0.2


def virtual_bus() -> CanBusConfig:
    return CanBusConfig("virtual", f"servoid-test-{uuid.uuid4().hex[:8]}")


def replay(log_path: Path, actuator_id: int, servo_node_id: int) -> LoopRecorder:
    """Feed a candump log through a private virtual bus into a passive dronecan node."""
    bus = virtual_bus()
    node = open_node(bus, None)
    recorder = LoopRecorder(node, actuator_id, servo_node_id)
    try:
        with can.Bus(interface="virtual", channel=bus.channel) as feed, can.LogReader(log_path) as log:
            for message in log:
                feed.send(message)
        node.spin(0)
    finally:
        node.close()
    return recorder


class Listener:
    """A passive node spinning in a thread; malformed transfers from hostile senders are skipped."""

    def __init__(self, bus: CanBusConfig):
        self.node = open_node(bus, None)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin)

    def _spin(self) -> None:
        while not self._stop.is_set():
            try:
                self.node.spin(0.05)
            except dronecan.UAVCANException:
                pass

    def __enter__(self) -> "Listener":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(RUN_TIMEOUT_S)
        self.node.close()


def assert_same_samples(got, expected) -> None:
    assert got.n_samples == expected.n_samples
    for name in ("r", "u", "y"):
        np.testing.assert_array_equal(getattr(got, name), getattr(expected, name), err_msg=name)


# --- the driver --------------------------------------------------------------------------------

def test_driver_carries_dronecan_between_nodes_and_calls_hooks():
    bus = virtual_bus()
    sender, receiver = open_node(bus, 11), open_node(bus, None)
    seen, hooked = [], []
    try:
        receiver.add_handler(ACTUATOR.ArrayCommand, lambda e: seen.append(
            (e.transfer.source_node_id, e.message.commands[0].command_value)))
        receiver.add_handler(KEY_VALUE, lambda e: seen.append((bytes(e.message.key), e.message.value)))
        sender.can_driver.add_io_hook(lambda direction, frame: hooked.append((direction, frame.id)))
        receiver.can_driver.add_io_hook(lambda direction, frame: hooked.append((direction, frame.id)))
        with can.Bus(interface="virtual", channel=bus.channel) as raw:
            raw.send(can.Message(is_error_frame=True, arbitration_id=0, data=b""))
        sender.broadcast(ACTUATOR.ArrayCommand(commands=[ACTUATOR.Command(actuator_id=1, command_value=0.1)]))
        sender.broadcast(KEY_VALUE(key="SID_R", value=0.25))
        receiver.spin(0)
        assert seen == [(11, 0.0999755859375), (b"SID_R", 0.25)]    # float16 on the wire
        tx = [i for d, i in hooked if d == "tx"]
        assert tx == [i for d, i in hooked if d == "rx"] and len(tx) == 3   # ArrayCommand + 2-frame KeyValue
        assert receiver.can_driver.stats().frames_ignored == 1          # the error frame
        assert sender.can_driver.stats().frames_sent == 3
    finally:
        sender.close()
        receiver.close()


def test_driver_filter_list_skips_decoding_but_not_hooks():
    bus = virtual_bus()
    sender, receiver = open_node(bus, 12), open_node(bus, None)
    seen, hooked = [], []
    try:
        receiver.can_driver.set_filter_list([ACTUATOR.Status.default_dtid])
        receiver.add_handler(ACTUATOR.ArrayCommand, lambda e: seen.append("command"))
        receiver.add_handler(ACTUATOR.Status, lambda e: seen.append("status"))
        receiver.can_driver.add_io_hook(lambda direction, frame: hooked.append(direction))
        sender.broadcast(ACTUATOR.ArrayCommand(commands=[ACTUATOR.Command(actuator_id=1, command_value=1.0)]))
        sender.broadcast(ACTUATOR.Status(actuator_id=1, position=0.5))
        receiver.spin(0)
        assert seen == ["status"] and hooked == ["rx"] * 3
        assert receiver.can_driver.get_filter_list() == [ACTUATOR.Status.default_dtid]
    finally:
        sender.close()
        receiver.close()


def test_driver_close_shuts_the_bus_down():
    bus = can.Bus(interface="virtual", channel=virtual_bus().channel)
    driver = PythonCanDriver(bus)
    driver.close()
    with pytest.raises(can.CanError):
        bus.send(can.Message(arbitration_id=1, data=b""))


def test_multicast_interfaces_are_refused():
    with pytest.raises(ValueError, match="multicast"):
        open_node(CanBusConfig("udp_multicast", "239.0.0.1"), 5)


# --- the emulator: data, identification, files -------------------------------------------------

def test_recorded_loop_identifies_to_the_truth(tmp_path):
    """60 s of the servo loop, recorded to a candump log, replayed and identified.

    The replayed samples equal the emulator's loop bit for bit (float16 commands and positions
    included), and identify within the core benchmark's accuracy.
    """
    spec, seed = plant("servo"), 0
    log, truth = tmp_path / "servo.log", tmp_path / "truth.json"
    config = ServoConfig(virtual_bus(), actuator_id=3, plant="servo", seed=seed, fast=True,
                         duration_s=IDENT_SAMPLES * spec.ts, log_path=log, truth_path=truth)
    with open("/dev/null", "w") as quiet:
        stats = run(config, out=quiet)
    assert (stats.ticks, stats.commands_applied, stats.statuses_received) == (IDENT_SAMPLES,) * 3
    assert stats.missed_feedback == 0 and stats.bad_transfers == 0
    recorded = replay(log, actuator_id=3, servo_node_id=20).signals(spec.ts)
    assert_same_samples(recorded, expected_signals(spec, IDENT_SAMPLES, seed))
    model = identify(recorded, order=2)
    error = frequency_response_error(model, spec.truth)
    print(f"canservo identification: N={IDENT_SAMPLES} seed={seed} frequency-response error {error:.3f}")
    assert model.ok and error < IDENT_TOLERANCE, error
    written = Model.from_json(truth.read_text())
    for name in "abcd":
        np.testing.assert_allclose(getattr(written, name), getattr(spec.truth, name), rtol=0, atol=1e-15)
    assert written.ts == spec.ts


def test_cli_on_virtual_bus_writes_candump_log_and_truth(tmp_path, capsys):
    """``main`` with UNITLESS commands and custom node ids; a passive listener sees both kinds of node."""
    bus = virtual_bus()
    log, truth = tmp_path / "run.log", tmp_path / "truth.json"
    with Listener(bus) as listener:
        types = []
        listener.node.add_handler(ACTUATOR.ArrayCommand, lambda e: types.extend(
            c.command_type for c in e.message.commands))
        recorder = LoopRecorder(listener.node, actuator_id=7, servo_node_id=30)
        code = main(["--interface", "virtual", "--channel", bus.channel, "--actuator-id", "7", "--node-id", "30",
                     "--fc-node-id", "31", "--duration", "0.5", "--fast", "--seed", "4",
                     "--command-type", "unitless", "--truth", str(truth), "--log", str(log)])
    out = capsys.readouterr().out
    assert code == 0
    assert f"writing truth to {truth}" in out and f"writing bus log to {log}" in out
    assert "stopped; ticks=100 commands_applied=100 statuses_received=100 missed_feedback=0" in out
    assert set(types) == {ACTUATOR.Command().COMMAND_TYPE_UNITLESS} and len(types) == 100
    assert_same_samples(recorder.signals(0.005), expected_signals(plant("servo"), 100, 4))
    lines = log.read_text().splitlines()
    assert len(lines) == 5 * 100
    assert all(re.fullmatch(rf"\(\d+\.\d{{6}}\) {bus.channel} [0-9A-F]{{8}}#[0-9A-F]* [RT]", line)
               for line in lines), lines[:3]
    assert Model.from_json(truth.read_text()).order == 2


def test_real_time_pacing():
    """Without ``--fast`` the loop takes at least its simulated duration (lower bound only)."""
    with open("/dev/null", "w") as quiet:
        stats = run(ServoConfig(virtual_bus(), actuator_id=1, duration_s=0.6), out=quiet)
    assert stats.ticks == 120 and stats.missed_feedback == 0
    assert stats.seconds >= 0.55


def _hostile_frames() -> list[can.Message]:
    """Malformed DroneCAN traffic from node 99 on the data types the two nodes decode."""
    def frame_id(dtid: int) -> int:
        return (16 << 24) | (dtid << 8) | 99
    command, status = frame_id(ACTUATOR.ArrayCommand.default_dtid), frame_id(ACTUATOR.Status.default_dtid)
    ext = dict(is_extended_id=True)
    return [
        can.Message(arbitration_id=command, data=bytes([1, 2, 3, 4, 5, 6, 7, 0x80]), **ext),   # start …
        can.Message(arbitration_id=command, data=bytes([1, 2, 3, 0x40]), **ext),               # … bad toggle
        can.Message(arbitration_id=status, data=bytes([0xDE, 0xAD, 7, 0, 0, 0, 0, 0x81]), **ext),  # start …
        can.Message(arbitration_id=status, data=bytes([0, 0, 0, 0x61]), **ext),                # … bad CRC
        can.Message(arbitration_id=command, data=b"", **ext),
        can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False),
        can.Message(arbitration_id=0, is_error_frame=True, data=b""),
    ]


def test_malformed_bus_traffic_is_counted_and_ignored():
    """Hostile frames arrive throughout a run: both nodes count and skip them, the loop is untouched."""
    bus, ticks, seed = virtual_bus(), 1000, 5
    stop = threading.Event()

    def spray() -> None:
        with can.Bus(interface="virtual", channel=bus.channel) as hostile:
            while not stop.is_set():
                for message in _hostile_frames():
                    hostile.send(message)
                stop.wait(0.002)

    sprayer = threading.Thread(target=spray)
    with Listener(bus) as listener:
        recorder = LoopRecorder(listener.node, actuator_id=2, servo_node_id=20)
        sprayer.start()
        try:
            with open("/dev/null", "w") as quiet:
                stats = run(ServoConfig(bus, actuator_id=2, seed=seed, fast=True, duration_s=ticks * 0.005),
                            out=quiet)
        finally:
            stop.set()
            sprayer.join(RUN_TIMEOUT_S)
    assert (stats.ticks, stats.commands_applied, stats.statuses_received, stats.missed_feedback) == (
        ticks, ticks, ticks, 0)
    assert stats.bad_transfers > 0
    assert_same_samples(recorder.signals(0.005), expected_signals(plant("servo"), ticks, seed))


def test_sigint_stops_a_running_servo_with_status_0():
    process = subprocess.Popen([sys.executable, "-m", "servoid.cli", "sim", "canservo", "--interface", "virtual",
                                "--channel", "vcan0", "--actuator-id", "1"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "servoid sim canservo: servo node 20" in process.stdout.readline()
        process.send_signal(signal.SIGINT)
        out, err = process.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate(timeout=RUN_TIMEOUT_S)
    assert process.returncode == 0, err
    assert "stopped; ticks=" in out and "missed_feedback=0" in out


@pytest.mark.parametrize("args, message", [
    (["--plant", "mimo2x2"], "SISO"),
    (["--plant", "no-such-plant"], "unknown plant"),
    (["--node-id", "10"], "must differ"),
    (["--actuator-id", "300"], "0..255"),
    (["--rate", "-5"], "positive"),
    (["--interface", "udp_multicast"], "multicast"),
])
def test_bad_configurations_exit_2(args, message, capsys):
    argv = ["--interface", "virtual", "--channel", virtual_bus().channel, "--actuator-id", "1", "--duration", "0"]
    assert main(argv + args) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


def test_rate_rebuilds_the_plant_at_that_sample_period():
    spec = resolve_plant("servo", 400.0)
    assert spec.ts == pytest.approx(0.0025)
    assert not np.allclose(spec.truth.a, plant("servo").truth.a)
    with pytest.raises(ConfigError):
        resolve_plant("servo", 20.0)     # PI gains tuned for 200 Hz: unstable with a tick of delay
