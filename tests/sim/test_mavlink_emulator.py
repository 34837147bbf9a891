"""``servoid sim mavlink`` against a pymavlink ground station on 127.0.0.1.

Emulators run in-process (a thread, paced faster than real time) except for the SIGINT/SIGTERM test,
which runs the real command in a subprocess. Every assertion on time uses the *vehicle* clock carried
in the messages, never the host's, so a loaded machine cannot break them.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from collections import Counter, defaultdict

import numpy as np
import pytest

from servoid.core import Model, Signals, identify
from servoid.core.lti import frequency_response_error
from servoid.edge.mavlink import connect, mavlink
from servoid.edge.tlog import tlog_record
from servoid.sim import flight_plant
from servoid.sim.emulators.mavlink import EmulatorConfig, main, run_emulator

KEY_HEX = "00112233445566778899aabbccddeeff" * 2
KEY = bytes.fromhex(KEY_HEX)
RATE_MESSAGES = {"ATTITUDE_TARGET", "ACTUATOR_CONTROL_TARGET", "ACTUATOR_OUTPUT_STATUS", "ATTITUDE"}
TIMEOUT_S = 60.0


class Ground:
    """A pymavlink ground station: ``udpin`` on a free port of 127.0.0.1."""

    def __init__(self, key: bytes | None = None) -> None:
        self.conn = connect("udpin:127.0.0.1:0", source_system=255, source_component=190)
        # Room for a few thousand datagrams: the emulator is paced faster than real time.
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True, link_id=1)  # no callback: unsigned rejected
        self.port = self.conn.port.getsockname()[1]
        self.messages: list = []
        self.bad: list = []

    @property
    def out(self) -> str:
        return f"udpout:127.0.0.1:{self.port}"

    def receive(self, until, timeout: float = TIMEOUT_S, quiet_s: float = 0.3) -> None:
        """Collect messages until ``until()`` holds and the link has been quiet for ``quiet_s``."""
        deadline = time.monotonic() + timeout
        last = time.monotonic()
        while time.monotonic() < deadline:
            m = self.conn.recv_msg()
            if m is None:
                if until() and time.monotonic() - last > quiet_s:
                    return
                select.select([self.conn.port], [], [], 0.02)
                continue
            last = time.monotonic()
            (self.bad if m.get_type() == "BAD_DATA" else self.messages).append(m)
        raise AssertionError("ground station timed out")

    def wait_for(self, type_: str, timeout: float = TIMEOUT_S):
        m = self.conn.recv_match(type=type_, blocking=True, timeout=timeout)
        assert m is not None, f"no {type_} within {timeout} s"
        return m

    def emulator_address(self) -> tuple[str, int]:
        (address,) = self.conn.clients
        return address

    def close(self) -> None:
        self.conn.close()


@contextlib.contextmanager
def emulator(args: list[str]):
    """Run ``servoid sim mavlink ARGS`` in a thread; yields ``(result, stop, thread)``."""
    config = EmulatorConfig.from_args(args)
    stop, result, log = threading.Event(), {}, io.StringIO()

    def target():
        try:
            result["report"] = run_emulator(config, stop=stop, log=log)
        except BaseException as exc:  # surfaced by the test below
            result["error"] = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    try:
        yield result, stop, thread
    finally:
        stop.set()
        thread.join(TIMEOUT_S)
        result["log"] = log.getvalue()
    assert "error" not in result, result.get("error")


@pytest.fixture
def ground():
    g = Ground()
    yield g
    g.close()


def by_type(messages) -> dict[str, list]:
    out = defaultdict(list)
    for m in messages:
        out[m.get_type()].append(m)
    return out


def vehicle_us(m) -> int:
    return m.time_usec if hasattr(m, "time_usec") else m.time_boot_ms * 1000


# --- what a ground station sees ---------------------------------------------------------------------


def test_ground_receives_every_message_type_at_its_rate_on_the_vehicle_clock(ground):
    duration = 12.0
    with emulator(["--out", ground.out, "--duration", str(duration), "--speed", "25"]) as (res, _, thread):
        ground.receive(until=lambda: not thread.is_alive())
    report = res["report"]
    got = by_type(ground.messages)
    assert set(got) == RATE_MESSAGES | {"HEARTBEAT", "SYSTEM_TIME"}
    assert not ground.bad
    assert sum(map(len, got.values())) >= 0.95 * sum(report.sent.values())
    for m in ground.messages:
        assert m.get_msgbuf()[0] == mavlink.PROTOCOL_MARKER_V2 and not m.get_signed()
        assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)
    for name in RATE_MESSAGES | {"SYSTEM_TIME"}:
        stamps = np.array([vehicle_us(m) for m in got[name]])
        steps = np.diff(stamps)
        assert np.all(steps > 0), f"{name}: vehicle time not increasing"
        period_us = 4000 if name in RATE_MESSAGES else 1_000_000
        assert np.median(steps) == period_us, name
        assert len(stamps) == pytest.approx(duration * 1e6 / period_us, rel=0.05), name
    assert len(got["HEARTBEAT"]) == pytest.approx(duration, abs=1.5)
    # One loop tick, one time stamp: setpoint, command and measurement are matched by it.
    assert {m.time_boot_ms for m in got["ATTITUDE_TARGET"]} == {m.time_usec // 1000 for m in got["ACTUATOR_CONTROL_TARGET"]}
    unix_minus_boot = [m.time_unix_usec - 1000 * m.time_boot_ms for m in got["SYSTEM_TIME"]]
    assert max(unix_minus_boot) - min(unix_minus_boot) < 1000
    assert abs(unix_minus_boot[0] / 1e6 - time.time()) < 3600
    # Quad-X mix: roll command = (left − right motors) / 2 with PX4's motor order.
    aos, act = got["ACTUATOR_OUTPUT_STATUS"][100], got["ACTUATOR_CONTROL_TARGET"][100]
    assert aos.active == 0b1111
    assert (aos.actuator[1] + aos.actuator[2] - aos.actuator[0] - aos.actuator[3]) / 2 == pytest.approx(
        act.controls[0], abs=1e-6)
    assert "summary" in res["log"]


@pytest.mark.parametrize("plant, message, period_us", [("servo-ratelimited", "NAMED_VALUE_FLOAT", 5000),
                                                       ("induction-motor", "DEBUG_FLOAT_ARRAY", 100)])
def test_servo_profiles_carry_sid_signals(ground, plant, message, period_us):
    with emulator(["--out", ground.out, "--plant", plant, "--duration", "0.5", "--speed", "2"]) as (_, _, thread):
        ground.receive(until=lambda: not thread.is_alive())
    got = by_type(ground.messages)
    assert {"HEARTBEAT", "SYSTEM_TIME", "ACTUATOR_OUTPUT_STATUS", message} <= set(got)
    if message == "NAMED_VALUE_FLOAT":
        names = Counter(m.name for m in got[message])
        assert set(names) == {"SID_R", "SID_U", "SID_Y"} and len(set(names.values())) == 1
        stamps = np.array([m.time_boot_ms for m in got[message] if m.name == "SID_Y"]) * 1000
    else:
        assert {m.name for m in got[message]} == {"SID"}
        stamps = np.array([m.time_usec for m in got[message]])
        assert np.any(np.array([m.data[:6] for m in got[message]]) != 0, axis=0).all()  # r1 r2 u1 u2 y1 y2
    assert np.median(np.diff(stamps)) == period_us


def test_signed_stream_is_accepted_with_the_key_and_rejected_without_it():
    keyed = Ground(key=KEY)
    try:
        with emulator(["--out", keyed.out, "--duration", "2", "--speed", "25", "--signing-key", KEY_HEX]) as (_, _, th):
            keyed.receive(until=lambda: not th.is_alive())
        assert len(keyed.messages) > 1000 and not keyed.bad
        assert all(m.get_signed() for m in keyed.messages)
        assert keyed.conn.mav.signing.goodsig_count == len(keyed.messages)
    finally:
        keyed.close()

    keyed = Ground(key=KEY)  # an unsigned flight stack talking to a ground that requires signing
    try:
        with emulator(["--out", keyed.out, "--duration", "2", "--speed", "25"]) as (res, _, th):
            keyed.receive(until=lambda: not th.is_alive())
        assert not keyed.messages
        assert len(keyed.bad) == sum(res["report"].sent.values())
        assert {m.reason for m in keyed.bad} == {"Invalid signature"}
    finally:
        keyed.close()

    wrong = Ground(key=bytes(32))
    try:
        with emulator(["--out", wrong.out, "--duration", "1", "--speed", "25", "--signing-key", KEY_HEX]) as (_, _, th):
            wrong.receive(until=lambda: not th.is_alive())
        assert not wrong.messages and wrong.bad
    finally:
        wrong.close()


def test_signed_emulator_rejects_unsigned_commands():
    keyed = Ground(key=KEY)
    try:
        with emulator(["--out", keyed.out, "--signing-key", KEY_HEX, "--speed", "5"]) as (res, stop, _):
            keyed.wait_for("HEARTBEAT")
            fc = keyed.emulator_address()
            plain = mavlink.MAVLink(None, 255, 190)
            unsigned = plain.command_long_encode(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                 mavlink.MAVLINK_MSG_ID_ATTITUDE, 20000, 0, 0, 0, 0, 0).pack(plain)
            keyed.conn.port.sendto(unsigned, fc)
            keyed.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                             mavlink.MAVLINK_MSG_ID_HEARTBEAT, 500000, 0, 0, 0, 0, 0)
            ack = keyed.wait_for("COMMAND_ACK")
            stop.set()
        assert ack.get_signed() and ack.result == mavlink.MAV_RESULT_ACCEPTED
        report = res["report"]
        assert report.bad.get("bad_signature") == 1
        assert report.received.get("COMMAND_LONG") == 1
    finally:
        keyed.close()


def test_hostile_traffic_is_counted_and_ignored_and_the_stream_goes_on(ground):
    with emulator(["--out", ground.out, "--speed", "5"]) as (res, stop, _):
        ground.wait_for("ATTITUDE")
        fc = ground.emulator_address()
        mav = ground.conn.mav
        frame = mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav)
        bad_crc = bytearray(frame)
        bad_crc[-1] ^= 0xFF
        rng = np.random.default_rng(0)
        hostile = [b"\x00\x01garbage\xff" * 3, frame[:7], bytes(bad_crc), rng.bytes(300),
                   bytes([0xFD, 0xFF]) + rng.bytes(40), rng.bytes(60000)]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
            attacker.bind(("127.0.0.1", 0))
            for datagram in hostile:
                attacker.sendto(datagram, fc)
            attacker.sendto(frame, fc)  # a good frame after the bad ones still gets through
        # Then ask for ATTITUDE at 50 Hz: the ACK proves everything before it has been read.
        ground.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                          mavlink.MAVLINK_MSG_ID_ATTITUDE, 20000, 0, 0, 0, 0, 0)
        ack = ground.wait_for("COMMAND_ACK")
        after = [ground.wait_for("ATTITUDE") for _ in range(20)]
        stop.set()
    assert ack.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert np.median(np.diff([m.time_boot_ms for m in after])) == 20
    report = res["report"]
    assert report.received["HEARTBEAT"] == 1 and report.received["COMMAND_LONG"] == 1
    for kind in ("bad_prefix", "bad_crc", "truncated"):
        assert report.bad.get(kind, 0) >= 1, (kind, report.bad)
    assert sum(report.bad.values()) >= len(hostile)
    assert json.loads(res["log"].rsplit("summary ", 1)[1])["bad"] == report.bad


# --- the shared MAVLink edge module ----------------------------------------------------------------


def test_edge_module_speaks_mavlink2_ardupilotmega():
    from servoid.edge.mavlink import mavutil

    assert mavutil.mavlink is mavlink and mavlink.__name__.endswith("v20.ardupilotmega")
    assert mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS == 375
    assert os.environ["MAVLINK20"] == "1"


def test_parse_datagram_counts_each_kind_and_leaves_the_parser_clean():
    from servoid.edge.mavlink import parse_signing_key
    from servoid.edge.mavlink_frames import parse_datagram

    mav = mavlink.MAVLink(None, 255, 190)
    mav.robust_parsing = True
    frame = mav.attitude_encode(1, 0, 0, 0, 0.1, 0.2, 0.3).pack(mav)
    bad_crc = frame[:-1] + bytes([frame[-1] ^ 0xFF])
    assert parse_datagram(mav, b"junk" + frame).bad == ("bad_prefix",)
    assert parse_datagram(mav, bad_crc).bad == ("bad_crc",)
    assert parse_datagram(mav, frame[:9]).bad == ("truncated",)
    good = parse_datagram(mav, frame + frame)  # the truncated frame before did not eat these
    assert [m.get_type() for m in good.messages] == ["ATTITUDE", "ATTITUDE"] and not good.bad
    assert parse_signing_key("0x" + KEY_HEX.upper()) == KEY


# --- files ------------------------------------------------------------------------------------------


def test_tlog_replays_with_mavutil(tmp_path, ground):
    tlog = tmp_path / "sent.tlog"
    config = EmulatorConfig.from_args(["--out", ground.out, "--duration", "4", "--fast", "--tlog", str(tlog),
                                       "--signing-key", KEY_HEX])
    before = time.time()
    report = run_emulator(config, log=io.StringIO())
    log = connect(str(tlog))
    replayed, stamps, boot_ms = Counter(), [], []
    while (m := log.recv_match()) is not None:
        assert m.get_type() != "BAD_DATA"
        replayed[m.get_type()] += 1
        stamps.append(m._timestamp)
        if m.get_type() == "ATTITUDE":
            boot_ms.append((m._timestamp, m.time_boot_ms))
    log.close()
    assert dict(replayed) == report.sent
    assert np.all(np.diff(stamps) >= 0)
    assert before - 1 < stamps[0] < time.time() + 1
    # tlog time = start + vehicle time (µs, low two bits cleared).
    offsets = [wall - ms / 1000 for wall, ms in boot_ms]
    assert max(offsets) - min(offsets) < 1e-5


def test_time_boot_ms_wraps_like_a_long_running_vehicle(tmp_path, ground):
    tlog = tmp_path / "wrap.tlog"
    wrap_s = 2**32 / 1000
    run_emulator(EmulatorConfig.from_args(["--out", ground.out, "--duration", "2", "--fast", "--tlog", str(tlog),
                                           "--boot-time", str(wrap_s - 1.0)]), log=io.StringIO())
    log = connect(str(tlog))
    pairs = []
    while (m := log.recv_match(type=["ATTITUDE", "ACTUATOR_CONTROL_TARGET"])) is not None:
        pairs.append(m)
    log.close()
    boot_ms = np.array([m.time_boot_ms for m in pairs if m.get_type() == "ATTITUDE"], dtype=np.int64)
    usec = np.array([m.time_usec for m in pairs if m.get_type() == "ACTUATOR_CONTROL_TARGET"], dtype=np.int64)
    assert np.all(np.diff(usec) == 4000)  # uint64: never wraps
    assert np.count_nonzero(np.diff(boot_ms) < 0) == 1  # uint32 ms: wraps once, 1 s in
    np.testing.assert_array_equal((usec // 1000) % 2**32, boot_ms)


def test_tlog_record_format():
    assert tlog_record(0x0102030405060708, b"\xfd") == bytes([1, 2, 3, 4, 5, 6, 7, 8 & ~3, 0xFD])


def test_truth_and_mapping_files(tmp_path, ground):
    truth, mapping = tmp_path / "truth.json", tmp_path / "map.toml"
    config = EmulatorConfig.from_args(["--out", ground.out, "--duration", "0.1", "--fast", "--truth", str(truth),
                                       "--mapping", str(mapping), "--vehicle", "uav7"])
    out = io.StringIO()
    run_emulator(config, log=out)
    assert str(truth) in out.getvalue() and "udpout:127.0.0.1" in out.getvalue()
    obj = json.loads(truth.read_text())
    assert (obj["schema"], obj["vehicle"], obj["actuator"], obj["method"]) == ("servoid.model/1", "uav7", "roll", "truth")
    np.testing.assert_array_equal(Model.from_dict(obj).a, flight_plant("quad-roll-rate").spec.truth.a)
    (act,) = tomllib.loads(mapping.read_text())["actuator"]
    assert act == {"vehicle": "uav7", "name": "roll", "rate_hz": 250, "system_id": 1, "component_id": 1,
                   "r": ["ATTITUDE_TARGET.body_roll_rate"], "u": ["ACTUATOR_CONTROL_TARGET.controls[0]"],
                   "y": ["ATTITUDE.rollspeed"]}


# --- identification from what was received ----------------------------------------------------------


def test_data_received_from_the_emulator_identifies_to_its_true_model(tmp_path, ground):
    truth_file = tmp_path / "truth.json"
    with emulator(["--out", ground.out, "--duration", "60", "--speed", "30", "--seed", "0",
                   "--truth", str(truth_file)]) as (_, _, thread):
        ground.receive(until=lambda: not thread.is_alive())
    r, u, y = {}, {}, {}
    for m in ground.messages:
        kind = m.get_type()
        if kind == "ATTITUDE_TARGET":
            r[m.time_boot_ms] = m.body_roll_rate
        elif kind == "ACTUATOR_CONTROL_TARGET":
            u[m.time_usec // 1000] = m.controls[0]
        elif kind == "ATTITUDE":
            y[m.time_boot_ms] = m.rollspeed
    stamps = np.array(sorted(set(r) & set(u) & set(y)))
    assert len(stamps) >= 0.95 * 15000
    segments = np.cumsum(np.r_[0, np.diff(stamps) != 4])  # a lost datagram starts a new segment
    signals = Signals(r=[r[k] for k in stamps], u=[u[k] for k in stamps], y=[y[k] for k in stamps], ts=0.004,
                      segments=segments)
    truth = Model.from_json(truth_file.read_text())
    model = identify(signals, order=2)
    assert model.ok
    # Core benchmark orientation (docs/method.md §9): ≈ 0.13 at 20 000 samples; this loop gives ≈ 0.02.
    assert frequency_response_error(model, truth) < 0.1


# --- the command itself -----------------------------------------------------------------------------


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_command_stops_cleanly_on_signal(ground, signum):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "servoid.cli", "sim", "mavlink", "--out", ground.out],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        ground.wait_for("ATTITUDE", timeout=TIMEOUT_S)
        proc.send_signal(signum)
        stdout, stderr = proc.communicate(timeout=TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr
    assert "Traceback" not in stderr
    assert f"sending MAVLink 2 (unsigned) to {ground.out}" in stdout
    summary = json.loads(stdout.rsplit("summary ", 1)[1])
    assert summary["sent"]["ATTITUDE"] >= 1


@pytest.mark.parametrize("argv, words", [
    (["--out", "udpout:192.168.1.10:14550"], "only 127.0.0.1"),
    (["--out", "udpbcast:127.0.0.1:14550"], "udpout:127.0.0.1:PORT"),
    (["--out", "udpout:127.0.0.1:99999"], "port"),
    (["--signing-key", "abcd"], "64 hex digits"),
    (["--signing-key", "zz" * 32], "hexadecimal"),
    (["--plant", "no-such-plant"], "unknown plant"),
    (["--duration", "-1"], "--duration"),
    (["--rate", "1000"], "exceeds the loop rate"),
    (["--stream", "ATTITUDE"], "NAME=HZ"),
    (["--stream", "GPS_RAW_INT=5"], "GPS_RAW_INT"),
    (["--profile", "rate", "--plant", "induction-motor", "--excitation", "sine"], "invalid choice"),
    (["--fast", "--realtime"], "not allowed"),
    (["--seed", "-3"], "--seed"),
    (["--vehicle", 'a"b'], "--vehicle"),
    (["--tlog", "/nonexistent-dir/x.tlog", "--duration", "0.01"], "x.tlog"),
])
def test_bad_arguments_exit_2_with_one_line(capsys, argv, words):
    assert main(["--out", "udpout:127.0.0.1:9", *argv] if "--out" not in argv else argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert words in err


def test_udpin_mode_answers_whoever_calls(ground):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with emulator(["--out", f"udpin:127.0.0.1:{port}", "--speed", "5"]) as (res, stop, _):
        gcs = connect(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
        try:
            deadline = time.monotonic() + TIMEOUT_S
            while (m := gcs.recv_match(type="ATTITUDE", blocking=True, timeout=0.2)) is None:
                assert time.monotonic() < deadline
                gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        finally:
            gcs.close()
        stop.set()
    assert m.get_srcSystem() == 1
    assert res["report"].received["HEARTBEAT"] >= 1
