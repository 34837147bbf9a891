"""Hostile CAN traffic through the DroneCAN decoding path (``read_can_log``: candump log → dronecan
node → ``NodeTap`` → ``CanLinkDecoder`` → aligner): random frames (standard/extended ids, 0–8 data
bytes), random frames on the mapped message ids, and structured mutations of valid transfers (bad
CRC, wrong toggle bit, truncated multi-frame transfers, NaN/±inf float16 values).

Accepted outcomes: ``CanLogError`` for a file that is not a CAN log, else a result whose counters
account for the damage and whose samples are all finite. Frames are built the way
``tests/drivers/test_can_replay.py`` builds them.
"""

from __future__ import annotations

import gc
import math
import struct
import tempfile
from pathlib import Path

import can
import dronecan
import numpy as np
import pytest
from dronecan import transport
from hypothesis import given, settings
from hypothesis import strategies as st

from hostile_bound import time_bound
from servoid.drivers.files.canlog import CanLogError, read_can_log
from servoid.drivers.mapping import parse_mapping

ACTUATOR = dronecan.uavcan.equipment.actuator
KEY_VALUE = dronecan.uavcan.protocol.debug.KeyValue
FC_NODE, SERVO_NODE = 10, 20
T0, PERIOD_S = 1_700_000_000.0, 0.005
FUZZ = settings(derandomize=True, database=None, deadline=None, max_examples=60)
STREAM = ("bench", "servo3")
MAPPING = parse_mapping("""
[[actuator]]
vehicle = "bench"
name = "servo3"
rate_hz = 200
max_gap_s = 0.5
r = ["uavcan.protocol.debug.KeyValue:SID_R"]
u = ["uavcan.equipment.actuator.ArrayCommand[actuator_id=3].command_value"]
y = ["uavcan.equipment.actuator.Status[actuator_id=3].position"]
""", "servo3.toml")


def frames_of(payload, source: int, transfer_id: int, t: float, patch: dict[int, bytes] | None = None):
    tr = transport.Transfer(payload=payload, source_node_id=source, transfer_id=transfer_id % 32,
                            transfer_priority=20)
    if patch:
        raw = bytearray(tr.payload)
        for offset, value in patch.items():
            raw[offset:offset + len(value)] = value
        tr.payload = bytes(raw)
    return [can.Message(timestamp=t, arbitration_id=f.message_id, is_extended_id=True, data=bytes(f.bytes))
            for f in tr.to_frames()]


def tick(k: int, *, u_patch: bytes | None = None, y_patch: bytes | None = None):
    """One loop tick: KeyValue r (2 frames), ArrayCommand u (1 frame), Status y (2 frames)."""
    t = T0 + k * PERIOD_S
    command = ACTUATOR.ArrayCommand(commands=[ACTUATOR.Command(actuator_id=3, command_type=1, command_value=0.5)])
    status = ACTUATOR.Status(actuator_id=3, position=0.25, force=0.0, speed=0.0, power_rating_pct=127)
    return [frames_of(KEY_VALUE(key="SID_R", value=0.01 * k), FC_NODE, k, t),
            frames_of(command, FC_NODE, k, t + 1e-4, {2: u_patch} if u_patch else None),
            frames_of(status, SERVO_NODE, k, t + 1e-3, {1: y_patch} if y_patch else None)]


def flip(message: can.Message, index: int, mask: int) -> None:
    data = bytearray(message.data)
    data[index] ^= mask
    message.data = bytes(data)


def replay(messages) -> tuple[dict, dict]:
    with tempfile.TemporaryDirectory() as d, time_bound(20):
        path = Path(d) / "hostile.log"
        with can.Logger(path) as log:
            for m in messages:
                log.on_message_received(m)
        batches, counters = read_can_log(path, MAPPING)
    return batches, counters


def assert_finite_output(batches, counters) -> None:
    for b in batches[STREAM]:
        assert len(b.t_us) == len(b.r) == len(b.u) == len(b.y)
        assert np.all(np.isfinite(b.r)) and np.all(np.isfinite(b.u)) and np.all(np.isfinite(b.y))
        assert np.all(np.diff(b.t_us) > 0)
    assert counters["samples"] == sum(len(b) for b in batches[STREAM])
    numbers = [counters[k] for k in ("messages", "transfers", "bad_packets_total", "error_frames",
                                     "standard_frames", "log_errors", "gaps", "resampled_samples", "samples")]
    assert all(isinstance(n, int) and n >= 0 for n in numbers)
    assert counters["bad_packets_total"] == sum(counters["bad_packets"].values())


# --- random frames --------------------------------------------------------------------------

FRAME = st.one_of(
    st.tuples(st.just(False), st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8)),
    st.tuples(st.just(True), st.integers(0, 0x1FFFFFFF), st.binary(min_size=0, max_size=8)))


@FUZZ
@given(st.lists(FRAME, max_size=200), st.lists(st.floats(0, 10, allow_nan=False), max_size=200))
def test_random_frames_are_counted_never_fatal(frames, jitter):
    messages = [can.Message(timestamp=T0 + (jitter[i] if i < len(jitter) else i * 1e-3), arbitration_id=ident,
                            is_extended_id=extended, data=data)
                for i, (extended, ident, data) in enumerate(frames)]
    batches, counters = replay(messages)
    assert counters["messages"] == len(messages) and counters["log_errors"] == 0
    assert counters["standard_frames"] == sum(1 for extended, _, _ in frames if not extended)
    assert_finite_output(batches, counters)


#: The arbitration ids the mapping decodes (KeyValue, ArrayCommand, Status from their nodes).
MAPPED_IDS = sorted({f.arbitration_id for transfer in tick(0) for f in transfer})


@FUZZ
@given(st.lists(st.tuples(st.integers(0, 199), st.sampled_from(MAPPED_IDS), st.binary(min_size=0, max_size=8)),
                max_size=60))
def test_random_payloads_on_mapped_ids_between_valid_ticks(injected):
    """Random data on the ids the decoder listens to, inserted between 200 valid ticks."""
    n = 200
    extra: dict[int, list[can.Message]] = {}
    for k, ident, data in injected:
        extra.setdefault(k, []).append(can.Message(timestamp=T0 + k * PERIOD_S + 5e-4, arbitration_id=ident,
                                                   is_extended_id=True, data=data))
    messages = []
    for k in range(n):
        first, *rest = tick(k)
        messages += first + extra.get(k, []) + [m for transfer in rest for m in transfer]
    batches, counters = replay(messages)
    assert counters["messages"] == len(messages)
    actuator = counters["vehicles"]["bench"]["actuators"]["servo3"]
    assert actuator["completed"] <= n + len(injected)
    if not injected:
        assert actuator["completed"] == n and counters["bad_packets_total"] == 0
    assert_finite_output(batches, counters)


# --- structured mutations of valid transfers -------------------------------------------------

KINDS = ("crc", "toggle", "truncate", "nan_y", "inf_y", "inf_u")
MULTI_FRAME = (0, 2)          # KeyValue and Status span two frames; ArrayCommand fits one


@FUZZ
@given(st.dictionaries(st.integers(1, 118), st.tuples(st.sampled_from(KINDS), st.sampled_from(MULTI_FRAME)),
                       max_size=30))
def test_mutated_transfers_are_counted_and_never_fatal(damage):
    """Each damaged transfer is refused (counted by kind where dronecan notices) or its non-finite value
    is counted; a lost Status is a lost sample on the transfer-id clock; the rest decodes exactly."""
    n = 120
    messages = []
    expected = {"bad_crc": 0, "bad_framing": 0}
    refused = status_refused = non_finite = 0
    values = {"nan_y": dict(y_patch=struct.pack("<e", math.nan)), "inf_y": dict(y_patch=struct.pack("<e", math.inf)),
              "inf_u": dict(u_patch=struct.pack("<e", -math.inf))}
    for k in range(n):
        kind, which = damage.get(k, (None, None))
        transfers = tick(k, **values.get(kind, {}))
        if kind in values:
            non_finite += 1
        elif kind is not None:
            target = transfers[which]
            if kind == "crc":
                flip(target[0], 0, 0xFF)          # the transfer CRC leads the first frame
                expected["bad_crc"] += 1
            elif kind == "toggle":
                flip(target[-1], -1, 0x20)        # the toggle bit of the tail byte
                expected["bad_framing"] += 1
            else:
                del target[-1]                    # the end of the transfer never arrives
            refused += 1
            status_refused += which == 2
        messages += [m for transfer in transfers for m in transfer]
    batches, counters = replay(messages)
    assert counters["messages"] == len(messages) and counters["log_errors"] == 0
    assert counters["transfers"] == 3 * n - refused
    assert {k: counters["bad_packets"].get(k, 0) for k in expected} == expected
    actuator = counters["vehicles"]["bench"]["actuators"]["servo3"]
    assert actuator["non_finite"] == non_finite
    assert actuator["completed"] == n - status_refused
    assert actuator["completed"] + actuator["lost"] == n
    assert_finite_output(batches, counters)
    if not damage:
        assert counters["samples"] == n


# --- files that are not CAN logs -------------------------------------------------------------

# python-can 4.6.1's BLFReader leaves its file open when the header is not a BLF header (it raises
# from __init__ after opening); the ResourceWarning is python-can's, not a servoid leak.
@pytest.mark.filterwarnings("ignore::ResourceWarning", "ignore::pytest.PytestUnraisableExceptionWarning")
@settings(derandomize=True, database=None, deadline=None, max_examples=40)
@given(st.binary(max_size=2000), st.sampled_from([".log", ".asc", ".blf", ".trc", ".csv"]))
def test_random_bytes_as_a_can_log(data, suffix):
    with tempfile.TemporaryDirectory() as d, time_bound(20):
        path = Path(d) / f"junk{suffix}"
        path.write_bytes(data)
        try:
            batches, counters = read_can_log(path, MAPPING)
        except CanLogError as exc:
            assert str(path) in str(exc) and "\n" not in str(exc)
            gc.collect()                     # collect python-can's leaked BLF file inside this test
            return
    assert_finite_output(batches, counters)
