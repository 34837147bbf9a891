"""CAN log replay (``servoid.drivers.files.canlog``) and the sampling it shares with the live driver.

The logs come from the DroneCAN servo emulator run in-process on a private python-can ``virtual``
channel; the emulator runs in lock step, so replayed samples are compared bit for bit with
:func:`~servoid.sim.emulators.can_servo.expected_signals`. The sample-clock tests feed hand-made transfers
with chosen receive times. Nothing here depends on how fast this machine is.
"""

from __future__ import annotations

import json

import math
import struct
import threading
import time
import uuid
from pathlib import Path
from types import SimpleNamespace

import can
import dronecan
import numpy as np

from servoid.core import identify
import pytest
from dronecan import transport

from servoid.drivers.can.decode import CanLinkDecoder, build_streams
from servoid.drivers.files.canlog import CanLogError, CollectingPublisher, read_can_log, replay_can_log
from servoid.drivers.mapping import parse_mapping
from servoid.edge.dronecan import CanBusConfig
from servoid.sim import plant
from servoid.sim.emulators.can_servo import ServoConfig, expected_signals, run

ACTUATOR = dronecan.uavcan.equipment.actuator
KEY_VALUE = dronecan.uavcan.protocol.debug.KeyValue
TICKS, SEED, PERIOD_US = 2000, 0, 5000
FC_NODE, SERVO_NODE = 10, 20


def mapping_toml(*, max_gap_s: float = 0.5, hold: str = "") -> str:
    return f"""
[[actuator]]
vehicle = "bench"
name = "servo3"
rate_hz = 200
max_gap_s = {max_gap_s}
{hold}
r = ["uavcan.protocol.debug.KeyValue:SID_R"]
u = ["uavcan.equipment.actuator.ArrayCommand[actuator_id=3].command_value"]
y = ["uavcan.equipment.actuator.Status[actuator_id=3].position"]
"""


MAPPING = parse_mapping(mapping_toml(), "servo3.toml")


def stream_arrays(batches) -> dict[str, np.ndarray]:
    """One actuator's batches in sequence order, concatenated."""
    batches = sorted(batches, key=lambda b: b.seq)
    assert [b.seq for b in batches] == list(range(len(batches)))
    return {"t_us": np.concatenate([b.t_us for b in batches]).astype(np.int64),
            "r": np.vstack([b.r for b in batches]), "u": np.vstack([b.u for b in batches]),
            "y": np.vstack([b.y for b in batches]),
            "segment": np.concatenate([np.full(len(b), b.segment_id) for b in batches])}


def assert_loop_samples(arrays: dict, n: int, *, seed: int = SEED) -> None:
    """The first ``n`` ticks of the emulator's loop, every one, on consecutive grid points per segment."""
    expected = expected_signals(plant("servo"), n, seed)
    for name in ("r", "u", "y"):
        np.testing.assert_array_equal(arrays[name][:n], getattr(expected, name), err_msg=name)
    steps = np.diff(arrays["t_us"])
    same_segment = np.diff(arrays["segment"]) == 0
    assert np.all(steps[same_segment] == PERIOD_US) and np.all(steps > 0)
    assert np.all(arrays["t_us"] % PERIOD_US == 0)


@pytest.fixture(scope="module")
def servo_log(tmp_path_factory) -> Path:
    """A candump log of TICKS emulator ticks (servo's view: received and sent frames)."""
    path = tmp_path_factory.mktemp("canlog") / "servo.log"
    config = ServoConfig(CanBusConfig("virtual", f"servoid-replay-{uuid.uuid4().hex[:8]}"), actuator_id=3,
                         seed=SEED, fast=True, duration_s=TICKS * PERIOD_US / 1e6, log_path=path)
    with open("/dev/null", "w") as quiet:
        stats = run(config, out=quiet)
    assert stats.ticks == stats.statuses_received == TICKS and stats.missed_feedback == 0
    return path


def convert_log(source: Path, target: Path) -> Path:
    """The same frames in the log format of ``target``'s suffix (BLF wants numbered channels)."""
    with can.LogReader(source) as reader, can.Logger(target) as writer:
        for message in reader:
            message.channel = "vcan0"
            writer.on_message_received(message)
    return target


# --- replay of the emulator's logs -------------------------------------------------------------

def test_replay_reproduces_every_tick_of_the_loop(servo_log):
    batches, counters = read_can_log(servo_log, MAPPING)
    arrays = stream_arrays(batches[("bench", "servo3")])
    assert len(arrays["t_us"]) == TICKS
    assert_loop_samples(arrays, TICKS)
    lines = len(servo_log.read_text().splitlines())
    assert counters["messages"] == lines and counters["transfers"] == 3 * TICKS
    assert counters["bad_packets_total"] == counters["log_errors"] == 0
    assert counters["samples"] == counters["resampled_samples"] == TICKS
    status = counters["vehicles"]["bench"]
    actuator = status["actuators"]["servo3"]
    assert actuator["completed"] == TICKS and actuator["lost"] == actuator["non_finite"] == 0
    # Every segment change is accounted for (the emulator can pause longer than the clock can count).
    assert len(np.unique(arrays["segment"])) - 1 == status["gaps"] == actuator["relocks"]


def test_replay_publishes_batches_and_link_status(servo_log):
    publisher = CollectingPublisher()
    counters = replay_can_log(servo_log, MAPPING, publisher, speed=None)
    assert counters["batches"] == len(publisher.batches[("bench", "servo3")]) > 1
    final = publisher.link_status["bench"][-1]
    assert final["schema"] == "servoid.link_status/1" and final["resampled_samples"] == TICKS
    assert final == counters["vehicles"]["bench"]


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_other_log_formats_give_the_same_samples(servo_log, tmp_path, suffix):
    """ASC keeps times relative to its start, BLF absolute: same samples, BLF on the same grid points."""
    converted = convert_log(servo_log, tmp_path / f"servo{suffix}")
    candump = stream_arrays(read_can_log(servo_log, MAPPING)[0][("bench", "servo3")])
    batches, counters = read_can_log(converted, MAPPING)
    other = stream_arrays(batches[("bench", "servo3")])
    assert counters["log_errors"] == 0
    assert_loop_samples(other, TICKS)
    if suffix == ".blf":
        np.testing.assert_array_equal(other["t_us"], candump["t_us"])


def test_truncated_candump_log_is_read_up_to_the_cut(servo_log, tmp_path):
    data = servo_log.read_bytes()
    cut = data.index(b"\n", len(data) * 3 // 5) + 20          # in the middle of a line
    truncated = tmp_path / "truncated.log"
    truncated.write_bytes(data[:cut])
    batches, counters = read_can_log(truncated, MAPPING)
    arrays = stream_arrays(batches[("bench", "servo3")])
    status = ACTUATOR.Status.default_dtid  # the servo also sends a NodeStatus each second of wall time: not a tick
    sent = [line.split()[2].split(b"#")[0] for line in data[:cut].split(b"\n")[:-1] if line.endswith(b" T")]
    complete_ticks = sum((int(frame, 16) >> 8) & 0xFFFF == status for frame in sent) // 2  # a Status is two frames
    assert counters["log_errors"] == 1
    assert len(arrays["t_us"]) == complete_ticks
    assert_loop_samples(arrays, complete_ticks)


def test_garbage_lines_in_a_candump_log_are_counted_and_skipped(servo_log, tmp_path):
    lines = servo_log.read_text().splitlines()
    garbage = ["garbage", "(1.0) vcan0 1403F314#0102030", "(x) vcan0 1#00", "(1.5) vcan0 123456789#00",
               "(2.0) vcan0 1403F314#GG", "\x00\x01\x02", "(3.0)", "(4.0) vcan0 12#" + "00" * 70 + " Z"]
    step = len(lines) // (len(garbage) + 1)
    for i, junk in enumerate(garbage, start=1):
        lines.insert(i * step + i - 1, junk)
    dirty = tmp_path / "dirty.log"
    dirty.write_text("\n".join(lines) + "\n")
    batches, counters = read_can_log(dirty, MAPPING)
    assert counters["log_errors"] == len(garbage)
    assert_loop_samples(stream_arrays(batches[("bench", "servo3")]), TICKS)


def test_truncated_blf_is_counted_and_read_up_to_the_cut(servo_log, tmp_path):
    data = convert_log(servo_log, tmp_path / "servo.blf").read_bytes()
    truncated = tmp_path / "truncated.blf"
    truncated.write_bytes(data[:len(data) // 2])
    batches, counters = read_can_log(truncated, MAPPING)
    arrays = stream_arrays(batches[("bench", "servo3")])
    assert counters["log_errors"] == 1
    assert 0 < len(arrays["t_us"]) < TICKS
    assert_loop_samples(arrays, len(arrays["t_us"]))


def test_unreadable_logs_raise_a_clear_error(tmp_path):
    with pytest.raises(CanLogError, match="no such file"):
        read_can_log(tmp_path / "missing.log", MAPPING)
    odd = tmp_path / "bus.xyz"
    odd.write_text("nothing\n")
    with pytest.raises(CanLogError, match="bus.xyz"):
        read_can_log(odd, MAPPING)


def test_stop_ends_a_paced_replay_and_publishes_what_was_decoded(servo_log):
    stop = threading.Event()
    timer = threading.Timer(0.3, stop.set)
    timer.start()
    publisher = CollectingPublisher()
    try:
        counters = replay_can_log(servo_log, MAPPING, publisher, speed=0.5, stop=stop)
    finally:
        timer.cancel()
    assert counters["stopped"] and 0 < counters["samples"] < TICKS
    assert counters["samples"] == sum(len(b) for b in publisher.batches[("bench", "servo3")])
    assert publisher.link_status["bench"][-1]["resampled_samples"] == counters["samples"]


def test_speed_paces_the_replay(servo_log, tmp_path):
    """``speed=X`` takes at least the recorded span / X (lower bound only)."""
    short = tmp_path / "short.log"
    short.write_text("\n".join(servo_log.read_text().splitlines()[:500]) + "\n")
    messages = list(can.LogReader(short))
    span = messages[-1].timestamp - messages[0].timestamp
    speed = span / 0.4
    started = time.monotonic()
    paced = replay_can_log(short, MAPPING, CollectingPublisher(), speed=speed)
    assert time.monotonic() - started >= 0.35
    assert paced["samples"] == replay_can_log(short, MAPPING, CollectingPublisher(), speed=None)["samples"] > 0


# --- hand-made traffic: values and the sample clock -------------------------------------------

def f16_bits(value: float) -> bytes:
    return struct.pack("<e", value)


def transfer_frames(payload, source: int, transfer_id: int, t: float, patch: dict[int, bytes] | None = None):
    """The CAN frames of one broadcast, optionally with payload bytes overwritten (CRC recomputed)."""
    tr = transport.Transfer(payload=payload, source_node_id=source, transfer_id=transfer_id % 32,
                            transfer_priority=20)
    if patch:
        raw = bytearray(tr.payload)
        for offset, value in patch.items():
            raw[offset:offset + len(value)] = value
        tr.payload = bytes(raw)
    return [can.Message(timestamp=t, arbitration_id=f.message_id, is_extended_id=True, data=bytes(f.bytes))
            for f in tr.to_frames()]


def tick_frames(k: int, t: float, *, r: float, u: float, y: float, u_patch: bytes | None = None,
                y_patch: bytes | None = None):
    out = transfer_frames(KEY_VALUE(key="SID_R", value=r), FC_NODE, k, t)
    command = ACTUATOR.ArrayCommand(commands=[ACTUATOR.Command(actuator_id=3, command_type=1, command_value=u)])
    out += transfer_frames(command, FC_NODE, k, t + 1e-4, {2: u_patch} if u_patch else None)
    status = ACTUATOR.Status(actuator_id=3, position=y, force=0.0, speed=0.0, power_rating_pct=127)
    out += transfer_frames(status, SERVO_NODE, k, t + 1e-3, {1: y_patch} if y_patch else None)
    return out


def write_candump(path: Path, messages) -> Path:
    with can.Logger(path) as log:
        for message in messages:
            log.on_message_received(message)
    return path


def test_nan_and_float16_infinities_are_counted_never_fatal(tmp_path):
    """float16 NaN/±inf decode as such; the aligner drops them (counted) and fills the grid point."""
    t0, n = 1_700_000_000.0, 200
    bad = {50: dict(y_patch=f16_bits(math.nan)), 60: dict(y_patch=f16_bits(math.inf)),
           70: dict(u_patch=f16_bits(-math.inf))}
    messages = []
    for k in range(n):
        messages += tick_frames(k, t0 + k * 0.005, r=0.01 * k, u=0.5, y=0.25, **bad.get(k, {}))
    batches, counters = read_can_log(write_candump(tmp_path / "nan.log", messages), MAPPING)
    arrays = stream_arrays(batches[("bench", "servo3")])
    actuator = counters["vehicles"]["bench"]["actuators"]["servo3"]
    assert actuator["non_finite"] == 3 and actuator["completed"] == n
    assert len(arrays["t_us"]) == n and np.all(np.isfinite(arrays["y"])) and np.all(np.isfinite(arrays["u"]))
    np.testing.assert_array_equal(arrays["y"][:, 0], 0.25)        # interpolated between equal neighbours
    assert counters["bad_packets_total"] == 0


class Feed:
    """Transfers straight into a decoder with chosen receive times, transfer ids and sources."""

    def __init__(self, toml: str):
        self.decoder = CanLinkDecoder(build_streams(parse_mapping(toml, "test.toml")))
        self.batches = []

    def send(self, payload, t_us: int, transfer_id: int, source: int) -> None:
        transfer = SimpleNamespace(service_not_message=False, payload=payload, transfer_id=transfer_id % 32,
                                   source_node_id=source,
                                   data_type_id=dronecan.get_dronecan_data_type(payload).default_dtid)
        self.batches += self.decoder.on_transfer(transfer, t_us)

    def tick(self, k: int, t_us: int, *, y: float | None = None, transfer_id: int | None = None,
             source: int = SERVO_NODE) -> None:
        self.send(KEY_VALUE(key="SID_R", value=float(k)), t_us - 900, k, FC_NODE)
        self.send(ACTUATOR.ArrayCommand(commands=[ACTUATOR.Command(actuator_id=3, command_value=k / 1000)]),
                  t_us - 800, k, FC_NODE)
        self.send(ACTUATOR.Status(actuator_id=3, position=float(k) if y is None else y), t_us,
                  k if transfer_id is None else transfer_id, source)

    def arrays(self) -> dict[str, np.ndarray]:
        self.batches += self.decoder.finish()
        return stream_arrays(self.batches)

    def actuator(self) -> dict:
        return self.decoder.streams[0].status().to_dict()


T0_US = 1_700_000_000_000_000 + 1234


def test_jittered_receive_times_give_one_sample_per_tick():
    """±2 ms of receive jitter on a 5 ms loop: every Status is one grid point, in order, none shifted."""
    feed, rng = Feed(mapping_toml()), np.random.default_rng(7)
    received = T0_US + np.arange(400) * PERIOD_US + rng.integers(-2000, 2000, 400)
    for k, t_us in enumerate(received):
        feed.tick(k, int(t_us))
    arrays = feed.arrays()
    np.testing.assert_array_equal(arrays["y"][:, 0], np.arange(400.0))
    np.testing.assert_array_equal(arrays["r"][:, 0], np.arange(400.0))    # r(k) and u(k) stay with y(k)
    assert np.all(np.diff(arrays["t_us"]) == PERIOD_US) and feed.actuator()["relocks"] == 0
    # The segment starts on the first grid point at or after its first sample's receive time.
    assert received[0] <= arrays["t_us"][0] < received[0] + PERIOD_US


def test_lost_status_transfers_are_counted_and_filled():
    feed = Feed(mapping_toml())
    for k in range(100):
        if k not in (40, 41):
            feed.tick(k, T0_US + k * PERIOD_US)
    arrays, actuator = feed.arrays(), feed.actuator()
    assert actuator["lost"] == 2 and len(arrays["t_us"]) == 100 and len(np.unique(arrays["segment"])) == 1
    np.testing.assert_allclose(arrays["y"][39:43, 0], [39, 40, 41, 42])   # linear across the hole


def test_silence_longer_than_max_gap_starts_a_new_segment_on_receive_time():
    feed = Feed(mapping_toml(max_gap_s=0.1))
    for k in range(50):
        feed.tick(k, T0_US + k * PERIOD_US)
    resume = T0_US + 50 * PERIOD_US + 300_000
    for k in range(50, 100):
        feed.tick(k, resume + (k - 50) * PERIOD_US)
    arrays = feed.arrays()
    first_of_second = np.flatnonzero(np.diff(arrays["segment"]))[0] + 1
    assert first_of_second == 50 and feed.actuator()["relocks"] == 1
    assert resume <= arrays["t_us"][50] < resume + PERIOD_US


def test_a_loop_faster_than_rate_hz_keeps_one_sample_per_tick():
    """An emulator in --fast mode or a fast replay: the sample clock runs ahead of receive time."""
    feed = Feed(mapping_toml())
    for k in range(500):
        feed.tick(k, T0_US + k * 1000)
    arrays = feed.arrays()
    np.testing.assert_array_equal(arrays["y"][:, 0], np.arange(500.0))
    assert np.all(np.diff(arrays["t_us"]) == PERIOD_US) and feed.actuator()["relocks"] == 0


def test_a_loop_slower_than_rate_hz_is_broken_into_segments():
    """Receive time running ahead of the sample clock by more than max_gap_s re-anchors it."""
    feed = Feed(mapping_toml(max_gap_s=0.1))
    for k in range(100):
        feed.tick(k, T0_US + k * 2 * PERIOD_US)                  # 100 Hz on a 200 Hz mapping
    actuator = feed.actuator()
    assert actuator["relocks"] >= 4 and actuator["gaps"] == actuator["relocks"]


def test_repeated_transfers_and_other_sources_are_dropped_and_counted():
    feed = Feed(mapping_toml())
    for k in range(60):
        feed.tick(k, T0_US + k * PERIOD_US)
        if k == 20:
            feed.tick(k, T0_US + k * PERIOD_US + 100)             # the same transfer id again
        if k == 30:
            feed.tick(k, T0_US + k * PERIOD_US + 200, y=-1.0, source=21)
    arrays, actuator = feed.arrays(), feed.actuator()
    assert actuator["repeated"] == 1 and actuator["other_source"] == 1
    np.testing.assert_array_equal(arrays["y"][:, 0], np.arange(60.0))


def test_samples_wait_until_every_channel_has_been_seen():
    feed = Feed(mapping_toml())
    feed.send(ACTUATOR.Status(actuator_id=3, position=1.0), T0_US, 0, SERVO_NODE)
    for k in range(1, 20):
        feed.tick(k, T0_US + k * PERIOD_US)
    assert feed.actuator()["incomplete"] == 1 and len(feed.arrays()["t_us"]) == 19


def test_a_channel_that_stops_updating_is_not_held_past_max_gap():
    """Status keeps coming, the commands stop: samples stop after max_gap_s instead of repeating u."""
    feed = Feed(mapping_toml(max_gap_s=0.1))
    for k in range(40):
        feed.tick(k, T0_US + k * PERIOD_US)
    for k in range(40, 100):
        feed.send(ACTUATOR.Status(actuator_id=3, position=float(k)), T0_US + k * PERIOD_US, k, SERVO_NODE)
    arrays, actuator = feed.arrays(), feed.actuator()
    # The last command (0.8 ms before tick 39's Status) is younger than 0.1 s for 19 more Status.
    assert len(arrays["t_us"]) == 40 + 19 and actuator["stale"] == 60 - 19


def test_esc_selectors_pick_their_entries():
    esc = dronecan.uavcan.equipment.esc
    feed = Feed("""
[[actuator]]
vehicle = "quad"
name = "motor0"
rate_hz = 200
max_gap_s = 0.5
r = ["uavcan.protocol.debug.KeyValue:SID_R"]
u = ["uavcan.equipment.esc.RawCommand.cmd[1]"]
y = ["uavcan.equipment.esc.Status[esc_index=0].rpm",
     { sel = "uavcan.equipment.esc.Status[esc_index=0].voltage", scale = 10 }]
""")
    feed.send(KEY_VALUE(key="OTHER", value=9.0), T0_US - 2000, 0, FC_NODE)
    feed.send(KEY_VALUE(key="SID_R", value=0.5), T0_US - 1000, 1, FC_NODE)
    for k in range(20):
        t = T0_US + k * PERIOD_US
        feed.send(esc.RawCommand(cmd=[100 + k, 200 + k]), t - 500, k, FC_NODE)
        feed.send(esc.Status(esc_index=1, rpm=-5, voltage=1.0), t - 100, k, SERVO_NODE + 1)
        feed.send(esc.Status(esc_index=0, rpm=1000 + k, voltage=12.5), t, k, SERVO_NODE)
    arrays = feed.arrays()
    np.testing.assert_array_equal(arrays["u"][:, 0], 200 + np.arange(20.0))
    np.testing.assert_array_equal(arrays["y"], np.column_stack([1000 + np.arange(20.0), np.full(20, 125.0)]))
    np.testing.assert_array_equal(arrays["r"][:, 0], 0.5)


def test_identify_cli_reads_a_candump_log(servo_log, tmp_path, capsys):
    """``servoid identify FILE.log --mapping`` gives the emulator's exact loop samples to the identifier."""
    from servoid.drivers.files.offline import load_log_signals
    from servoid.identify_cmd import main as identify_main

    mapping = tmp_path / "servo3.toml"
    mapping.write_text(mapping_toml())
    signals = load_log_signals(servo_log, mapping)
    expected = expected_signals(plant("servo"), TICKS, SEED)
    np.testing.assert_array_equal(signals.y[:TICKS], expected.y)
    assert signals.ts == pytest.approx(0.005)
    identify_main([str(servo_log), "--mapping", str(mapping), "--order", "2", "--json"])
    got = json.loads(capsys.readouterr().out)
    # The same verdict and model as the library on the loop's own samples (2 000 ticks of the servo
    # benchmark are too few for a usable model: the point is that the log gives the identifier the loop).
    want = identify(signals, order=2)
    assert (got["status"], got["order"]) == (want.status, want.order)
    np.testing.assert_allclose(np.array(got["a"]).reshape(want.a.shape), want.a, atol=1e-12)
