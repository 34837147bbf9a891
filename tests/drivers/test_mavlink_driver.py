"""``servoid drive mavlink`` against the flight-stack emulator, with a zenoh hub on 127.0.0.1.

The driver runs as a subprocess (``python -m servoid.cli drive mavlink``) connecting in client mode
to a peer-mode hub of the test; a subscriber there decodes what it published. The emulator runs
in-process (a thread, paced 10x real time) and writes a tlog of everything it sent, so one run is
seen three ways — live over UDP, ``servoid replay`` of its tlog, and the offline tlog reader behind
``servoid identify`` — which must agree sample for sample. No assertion depends on host timing:
waits are generous and end on counters, not clocks.
"""

from __future__ import annotations

import contextlib
import io
import math
import signal
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mavlink_bus_harness import TIMEOUT_S, Cli, Hub, arrays, assert_same_windows, free_port, wait_until

from servoid.core import Model, frequency_response_error, identify
from servoid.core.signals import Signals
from servoid.drivers.mavlink import driver as mavlink_driver
from servoid.drivers.mapping import load_mapping, parse_mapping
from servoid.drivers.mavlink.decode import build_streams
from servoid.drivers.stream import batches_to_arrays
from servoid.drivers.mavlink.link import LinkDecoder
from servoid.drivers.files.tlog import load_tlog_signals, read_tlog
from servoid.edge.mavlink import mavlink
from servoid.edge.mavlink_frames import DatagramParse, parse_datagram
from servoid.sim.emulators.mavlink import EmulatorConfig, run_emulator

pytestmark = pytest.mark.bus

KEY_HEX = "0f1e2d3c4b5a69788796a5b4c3d2e1f0" * 2
KEY = bytes.fromhex(KEY_HEX)
MAPPING = """
[[actuator]]
vehicle = "uav1"
name = "roll"
rate_hz = 250
system_id = 1
component_id = 1
r = ["ATTITUDE_TARGET.body_roll_rate"]
u = ["ACTUATOR_CONTROL_TARGET.controls[0]"]
y = ["ATTITUDE.rollspeed"]
"""
#: Vehicle seconds of the shared live run (10x real time: 3 s of wall time).
LIVE_DURATION_S = 30.0
#: Relative frequency-response error allowed for order 2, horizon 20, from LIVE_DURATION_S of the
#: published samples. Measured 0.011-0.056 over emulator seeds 0-7 (0.012 for seed 3, used here);
#: the bound leaves 1.8x margin on the worst seed.
FRE_TOLERANCE = 0.1
ROOT = Path(__file__).resolve().parents[2]
FLIGHT = ROOT / "tests" / "data" / "flight" / "px4-auav-x21-flight.tlog"
FLIGHT_MAPPING = ROOT / "examples" / "px4-roll.toml"


# --- helpers ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def hub():
    h = Hub()
    yield h
    h.close()


@contextlib.contextmanager
def driver(args: list[str]):
    """The driver as a subprocess, started and ready; always killed at the end."""
    cli = Cli(["drive", "mavlink", *args])
    try:
        cli.wait_line("ready")
        yield cli
    finally:
        cli.kill()


def emulate(port: int, *args: str) -> dict:
    """Run the emulator in-process (a thread) into ``udpout:127.0.0.1:PORT``; returns its report and log."""
    config = EmulatorConfig.from_args(["--out", f"udpout:127.0.0.1:{port}", *args])
    log = io.StringIO()
    result = {}

    def target():
        result["report"] = run_emulator(config, log=log)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(TIMEOUT_S)
    assert not thread.is_alive(), "emulator did not finish"
    assert "report" in result, log.getvalue()
    return {"report": result["report"], "sent": sum(result["report"].sent.values()), "log": log.getvalue()}


# --- the shared live run --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def live_run(hub, tmp_path_factory):
    """One emulator run streamed live through the driver, its tlog, truth and what the hub received."""
    tmp = tmp_path_factory.mktemp("live")
    mapping, tlog, truth = tmp / "roll.toml", tmp / "run.tlog", tmp / "truth.json"
    mapping.write_text(MAPPING)
    port = free_port(socket.SOCK_DGRAM)
    hub.clear()
    # A generous heartbeat timeout: a loaded host stalling the emulator thread must not cut the live
    # run into segments its tlog (stamped on the vehicle clock) does not have.
    with driver(["--connect", f"udpin:127.0.0.1:{port}", "--mapping", str(mapping), "--heartbeat-timeout", "30",
                 "--zenoh-connect", hub.endpoint]) as cli:
        emulator = emulate(port, "--plant", "quad-roll-rate", "--speed", "10", "--duration", str(LIVE_DURATION_S),
                           "--seed", "3", "--tlog", str(tlog), "--truth", str(truth))
        wait_until(lambda: (hub.last_status() or {}).get("messages", 0) >= emulator["sent"],
                   "the driver to receive every message the emulator sent")
        returncode = cli.interrupt()
        final, batches = hub.final_run()
    return {"mapping": mapping, "tlog": tlog, "truth": truth, "emulator": emulator, "returncode": returncode,
            "final": final, "batches": batches, "stdout": cli.out, "stderr": cli.err}


def test_driver_prints_where_it_reads_and_publishes_and_exits_0_on_sigint(live_run):
    out = "\n".join(live_run["stdout"])
    assert live_run["returncode"] == 0, live_run["stderr"]
    assert "reading udpin:127.0.0.1:" in out
    assert "publishing servoid/uav1/roll/samples at 250 Hz" in out
    assert "publishing servoid/uav1/link/status" in out
    assert "liveliness servoid/@live/driver/mavlink-uav1" in out
    assert not [line for line in live_run["stderr"] if "Traceback" in line]


def test_live_driver_receives_everything_and_counts_it(live_run):
    final, emulator = live_run["final"], live_run["emulator"]
    assert final["messages"] == emulator["sent"]
    assert final["bad_packets_total"] == 0 and final["rejected_signatures"] == 0
    assert final["heartbeats"] == emulator["report"].sent["HEARTBEAT"]
    roll = final["actuators"]["roll"]
    n_ticks = emulator["report"].ticks
    assert roll["messages"] == 3 * n_ticks
    assert roll["late"] == roll["duplicates"] == roll["non_finite"] == roll["clock_resets"] == 0
    # Every tick but the first and last is a grid point of the 250 Hz grid; the published batches hold them all.
    assert roll["samples"] == final["resampled_samples"] == sum(len(b) for b in live_run["batches"])
    assert n_ticks - 2 <= roll["samples"] <= n_ticks
    assert len(live_run["batches"]) == roll["seq"] > 1


def test_live_replay_and_offline_tlog_give_the_same_windows(live_run, hub):
    live = arrays(live_run["batches"])
    hub.clear()
    cli = Cli(["replay", str(live_run["tlog"]), "--mapping", str(live_run["mapping"]), "--as-fast-as-possible",
               "--zenoh-connect", hub.endpoint])
    try:
        assert cli.wait() == 0, cli.err
        final, batches = hub.final_run()
    finally:
        cli.kill()
    replayed = arrays(batches)
    assert_same_windows(live, replayed, "live vs replay")
    assert final["messages"] == live_run["final"]["messages"]

    offline, _ = read_tlog(live_run["tlog"], build_streams(load_mapping(live_run["mapping"])))
    assert_same_windows(live, batches_to_arrays(offline[("uav1", "roll")]), "live vs offline tlog")
    signals = load_tlog_signals(live_run["tlog"], live_run["mapping"])
    np.testing.assert_array_equal(signals.segments, live["segment"])
    for role in ("r", "u", "y"):
        np.testing.assert_allclose(getattr(signals, role), live[role], rtol=0, atol=1e-12)


def test_identification_from_published_samples_matches_the_truth(live_run):
    data = arrays(live_run["batches"])
    signals = Signals(r=data["r"], u=data["u"], y=data["y"], ts=1 / 250, segments=data["segment"])
    model = identify(signals, order=2, horizon=20)
    truth = Model.from_json(live_run["truth"].read_text())
    assert model.status == "ok"
    assert frequency_response_error(model, truth) <= FRE_TOLERANCE
    assert np.all(np.abs(model.poles()) < 1.001)


# --- signing --------------------------------------------------------------------------------------


def packer(system: int = 1, component: int = 1, key: bytes | None = None, link_id: int = 0,
           timestamp: int | None = None) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = timestamp if timestamp is not None else int((time.time() - 1420070400) * 1e5)
    return mav


def heartbeat(mav: mavlink.MAVLink) -> bytes:
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                             mavlink.MAV_STATE_ACTIVE, 3).pack(mav)


def test_require_signing_accepts_the_signed_stream_and_counts_every_rejection(hub, tmp_path):
    mapping = tmp_path / "roll.toml"
    mapping.write_text(MAPPING)
    port = free_port(socket.SOCK_DGRAM)
    hub.clear()
    with driver(["--connect", f"udpin:127.0.0.1:{port}", "--mapping", str(mapping), "--zenoh-connect",
                 hub.endpoint, "--signing-key", KEY_HEX, "--require-signing"]) as cli, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
        target = ("127.0.0.1", port)
        # A forged frame (wrong key) on the emulator's own stream, stamped far in the future: it must
        # not push the replay window past the genuine frames that follow.
        attacker.sendto(heartbeat(packer(key=bytes(32), timestamp=2**47)), target)
        signed = emulate(port, "--speed", "10", "--duration", "3", "--signing-key", KEY_HEX)
        unsigned = emulate(port, "--speed", "10", "--duration", "1")
        frame = heartbeat(packer(system=42, key=KEY))
        attacker.sendto(frame, target)  # accepted once ...
        attacker.sendto(frame, target)  # ... and rejected as a replay
        expected_rejected = 1 + unsigned["sent"] + 1
        wait_until(lambda: (hub.last_status() or {}).get("rejected_signatures", 0) >= expected_rejected
                   and hub.last_status()["messages"] >= signed["sent"] + 1, "every frame to be counted")
        assert cli.interrupt(signal.SIGTERM) == 0
        final, batches = hub.final_run()
    assert final["messages"] == signed["sent"] + 1
    assert final["rejected_signatures"] == expected_rejected
    assert final["bad_packets_total"] == 0
    assert final["actuators"]["roll"]["samples"] >= 0.9 * signed["report"].ticks
    assert sum(len(b) for b in batches) == final["actuators"]["roll"]["samples"]
    assert not signed["report"].bad  # whatever the driver sent the signed vehicle passed its check


def test_the_drivers_own_heartbeat_is_signed_with_the_key():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as vehicle:
        vehicle.bind(("127.0.0.1", 0))
        vehicle.settimeout(TIMEOUT_S)
        conn = mavlink_driver.connect(f"udpout:127.0.0.1:{vehicle.getsockname()[1]}")
        try:
            mavlink_driver.sign_connection(conn, KEY, require=True)
            mavlink_driver.LiveLink(conn, "datagram").send_heartbeat()
            frame, _ = vehicle.recvfrom(1024)
        finally:
            conn.close()
    checker = packer(key=KEY)
    checker.robust_parsing = True
    checker.signing.allow_unsigned_callback = lambda mav, msg_id: False
    (msg,) = parse_datagram(checker, frame).messages
    assert msg.get_type() == "HEARTBEAT" and msg.get_signed() and msg.type == mavlink.MAV_TYPE_GCS


def test_without_require_signing_unsigned_frames_are_accepted_and_wrong_keys_rejected():
    decoder = LinkDecoder(build_streams(parse_mapping(MAPPING)))
    conn_mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    conn_mav.robust_parsing = True
    mavlink_driver.sign_parser(conn_mav, KEY, require=False)
    for frame, good in ((heartbeat(packer()), True), (heartbeat(packer(key=KEY, system=2)), True),
                        (heartbeat(packer(key=bytes(32), system=3)), False)):
        parsed = parse_datagram(conn_mav, frame)
        decoder.on_parsed(parsed, 0)
        assert bool(parsed.messages) == good
    assert decoder.counters.messages == 2 and decoder.counters.rejected_signatures == 1


# --- bad input over the wire ----------------------------------------------------------------------


def frames_with_bad_values(mav: mavlink.MAVLink, boot_ms: int, n: int) -> list[bytes]:
    """A 250 Hz roll loop with NaN measurements, a stale duplicate and a clock that jumps back (reboot)."""
    out = []
    for k in range(n):
        ms = boot_ms + 4 * k if k < n // 2 else 10 + 4 * (k - n // 2)  # halfway: the vehicle rebooted
        y = math.nan if k % 50 == 7 else float(np.sin(k / 20))
        if k % 250 == 0:
            out.append(heartbeat(mav))
        out.append(mavlink.MAVLink_attitude_target_message(ms, 0, [1, 0, 0, 0], float(np.cos(k / 30)), 0, 0,
                                                           0.5).pack(mav))
        out.append(mavlink.MAVLink_actuator_control_target_message(ms * 1000, 0, [float(np.sin(k / 25))] + [0] * 7)
                   .pack(mav))
        out.append(mavlink.MAVLink_attitude_message(ms, 0, 0, 0, y, 0, 0).pack(mav))
        if k == 400:  # an old stamp again, with another value: a duplicate, or late once decided
            out.append(mavlink.MAVLink_attitude_message(ms - 20, 0, 0, 0, 99.0, 0, 0).pack(mav))
    return out


def garbage(rng: np.random.Generator, frames: list[bytes]) -> list[bytes]:
    """Random bytes, truncated frames, flipped bits (bad CRC), overlong lengths and empty datagrams."""
    junk = [rng.integers(0, 256, rng.integers(1, 300), dtype=np.uint8).tobytes() for _ in range(200)]
    junk += [f[: rng.integers(1, len(f))] for f in frames[:100]]
    for f in frames[100:200]:
        b = bytearray(f)
        b[rng.integers(10, len(b))] ^= 0x5A
        junk.append(bytes(b))
    junk += [b"\xfd\xff" + bytes(20), b"\xfe", bytes(1000), b"\xfd" * 280]
    return junk


def test_fuzzed_and_bad_traffic_is_counted_and_the_driver_keeps_running(hub, tmp_path, rng):
    mapping = tmp_path / "roll.toml"
    mapping.write_text(MAPPING)
    port = free_port(socket.SOCK_DGRAM)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    good = frames_with_bad_values(mav, 5_000_000, 1000)
    junk = garbage(rng, good)
    hub.clear()
    with driver(["--connect", f"udpin:127.0.0.1:{port}", "--mapping", str(mapping),
                 "--zenoh-connect", hub.endpoint]) as cli, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        order = rng.permutation(len(junk))
        stream = list(good)
        for i, j in enumerate(order):  # garbage interleaved with the good stream
            stream.insert(int(i * len(good) / len(junk)) + i, junk[j])
        for k, datagram in enumerate(stream):
            tx.sendto(datagram, ("127.0.0.1", port))
            if k % 200 == 0:
                time.sleep(0.01)  # stay well inside the receive buffer
        wait_until(lambda: (hub.last_status() or {}).get("messages", 0) >= len(good)
                   and hub.last_status()["bad_packets_total"] > 0, "the good frames to be counted")
        assert cli.proc.poll() is None, "driver died on bad input"
        assert cli.interrupt() == 0
        final, batches = hub.final_run()
    bad = final["bad_packets"]
    assert final["messages"] == len(good)
    assert bad.get("bad_crc", 0) >= 50 and bad.get("truncated", 0) >= 50 and bad.get("bad_prefix", 0) >= 1
    roll = final["actuators"]["roll"]
    assert roll["non_finite"] == 20  # ATTITUDE.rollspeed NaN every 50th tick
    assert roll["clock_resets"] >= 1
    assert roll["late"] + roll["duplicates"] >= 1
    segments = arrays(batches)["segment"]
    assert len(np.unique(segments)) >= 2  # the reboot starts a new segment
    assert roll["samples"] > 800
    assert not [line for line in cli.err if "Traceback" in line]


# --- TCP ---------------------------------------------------------------------------------------


def test_tcp_stream_split_anywhere_is_decoded_and_a_dropped_connection_redialled(hub, tmp_path):
    """A flight stack serving TCP: frames cut at odd boundaries, then the peer drops and comes back."""
    mapping = tmp_path / "roll.toml"
    mapping.write_text(MAPPING)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [frames_with_bad_values(mav, boot, 400) for boot in (1_000, 900_000)]
    sessions, counts = [b"".join(f) for f in frames], [len(f) for f in frames]
    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(TIMEOUT_S)

    def serve():
        for data in sessions:
            conn, _ = server.accept()
            with conn:
                for start in range(0, len(data), 97):  # 97-byte writes: frames span reads
                    conn.sendall(data[start:start + 97])
                    time.sleep(0.0005)
                time.sleep(0.2)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    hub.clear()
    try:
        with driver(["--connect", f"tcp:127.0.0.1:{server.getsockname()[1]}", "--mapping", str(mapping),
                     "--zenoh-connect", hub.endpoint]) as cli:
            wait_until(lambda: (hub.last_status() or {}).get("messages", 0) >= sum(counts), "both TCP sessions")
            assert cli.interrupt() == 0
            final, batches = hub.final_run()
    finally:
        thread.join(TIMEOUT_S)
        server.close()
    assert final["messages"] == sum(counts)
    assert final["actuators"]["roll"]["samples"] > 600 and len(batches) == final["actuators"]["roll"]["seq"]


# --- link loss (the decoder alone: time is ours) --------------------------------------------------


def test_heartbeat_silence_is_a_link_loss_and_the_return_a_new_segment():
    decoder = LinkDecoder(build_streams(parse_mapping(MAPPING)))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    parse = mavlink.MAVLink(None)
    parse.robust_parsing = True
    batches = []

    def send(frame: bytes, rx_us: int):
        batches.extend(decoder.on_parsed(parse_datagram(parse, frame), rx_us))

    def loop(t0_s: float, seconds: float, boot_ms: int):
        for k in range(int(seconds * 250)):
            rx = int((t0_s + k / 250) * 1e6)
            ms = boot_ms + 4 * k
            if k % 250 == 0:
                send(heartbeat(mav), rx)
            send(mavlink.MAVLink_attitude_target_message(ms, 0, [1, 0, 0, 0], 0.1 * k, 0, 0, 0.5).pack(mav), rx)
            send(mavlink.MAVLink_actuator_control_target_message(ms * 1000, 0, [0.01 * k] + [0] * 7).pack(mav), rx)
            send(mavlink.MAVLink_attitude_message(ms, 0, 0, 0, 0.2 * k, 0, 0).pack(mav), rx)
            if k % 25 == 0:
                batches.extend(decoder.tick(rx))

    loop(1000.0, 2.0, 10_000)
    assert decoder.status("uav1", int(1002e6)).to_dict()["link_up"] is True
    batches.extend(decoder.tick(int(1003.5e6)))  # 2.5 s after the last heartbeat (t = 1001 s): still up
    assert decoder.status("uav1", int(1003.5e6)).to_dict()["link_up"] is True
    batches.extend(decoder.tick(int(1006e6)))  # 5 s: lost
    status = decoder.status("uav1", int(1006e6)).to_dict()
    assert status["link_up"] is False and status["link_losses"] == 1
    assert status["last_heartbeat_age_s"] == pytest.approx(5.0, abs=0.01)
    loop(1010.0, 2.0, 20_000)  # the vehicle clock carried on meanwhile
    batches.extend(decoder.finish())
    assert decoder.status("uav1", int(1012e6)).to_dict()["link_up"] is True
    data = batches_to_arrays(batches)
    before, after = data["t_us"] < 15_000_000, data["t_us"] >= 15_000_000
    assert before.sum() > 400 and after.sum() > 400
    assert len(set(data["segment"][before])) == 1 and len(set(data["segment"][after])) == 1
    assert data["segment"][after][0] > data["segment"][before][-1]


def test_a_gcs_heartbeat_does_not_keep_a_vehicle_without_system_id_alive():
    decoder = LinkDecoder(build_streams(parse_mapping(MAPPING.replace("system_id = 1\n", ""))))
    gcs = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    gcs.pack(mavlink.MAVLink(None, srcSystem=255, srcComponent=190))
    decoder.on_parsed(DatagramParse((gcs,), ()), 0)
    assert decoder.status("uav1", 0).to_dict()["heartbeats"] == 0


# --- arguments and mappings (in-process: these fail before any socket opens) -----------------------


@pytest.mark.parametrize("connect, needle", [
    ("udpin:192.168.1.5:14550", "only 127.0.0.1 or localhost"),
    ("udpout:10.0.0.1:14550", "only 127.0.0.1 or localhost"),
    ("tcp:example.com:5760", "only 127.0.0.1 or localhost"),
    ("192.168.1.5:14550", "only 127.0.0.1 or localhost"),
    ("udpbcast:255.255.255.255:14550", "broadcast"),
    ("mcast:", "multicast"),
    ("udpin:127.0.0.1:notaport", "port"),
    ("missing-flight.tlog", "no such file"),
])
def test_non_loopback_or_unusable_connections_exit_2_with_one_line(tmp_path, capsys, connect, needle):
    mapping = tmp_path / "roll.toml"
    mapping.write_text(MAPPING)
    assert mavlink_driver.main(["--connect", connect, "--mapping", str(mapping)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and "Traceback" not in err[0]


@pytest.mark.parametrize("selector, needle", [
    ("ATTITUDE.rollspeed_typo", "ATTITUDE.rollspeed_typo"),
    ("NO_SUCH_MESSAGE.x", "NO_SUCH_MESSAGE"),
    ("ACTUATOR_CONTROL_TARGET.controls[8]", "controls[8]"),
    ("ACTUATOR_CONTROL_TARGET.controls", "add [i]"),
])
def test_mapping_errors_exit_2_naming_the_selector(tmp_path, capsys, selector, needle):
    mapping = tmp_path / "bad.toml"
    mapping.write_text(MAPPING.replace("ATTITUDE.rollspeed", selector))
    assert mavlink_driver.main(["--connect", "udpin:127.0.0.1:14550", "--mapping", str(mapping)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and "bad.toml" in err[0]


@pytest.mark.parametrize("extra, needle", [
    (["--signing-key", "abc"], "64 hex digits"),
    (["--require-signing"], "needs --signing-key"),
    (["--duration", "-1"], "--duration"),
    (["--zenoh-connect", "tcp/10.1.1.1:7447"], "refused"),
    (["--driver-id", "has space"], "--driver-id"),
])
def test_bad_arguments_exit_2(tmp_path, capsys, extra, needle):
    mapping = tmp_path / "roll.toml"
    mapping.write_text(MAPPING)
    assert mavlink_driver.main(["--connect", "udpin:127.0.0.1:14550", "--mapping", str(mapping), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


@pytest.mark.parametrize("text, device, kind", [
    ("udpin:127.0.0.1:14550", "udpin:127.0.0.1:14550", "datagram"),
    ("udp:localhost:14550", "udpin:127.0.0.1:14550", "datagram"),
    ("udpout:127.0.0.1:14550", "udpout:127.0.0.1:14550", "datagram"),
    ("127.0.0.1:14550", "udpin:127.0.0.1:14550", "datagram"),
    ("tcp:localhost:5760", "tcp:127.0.0.1:5760", "stream"),
    ("tcpin:127.0.0.1:5760", "tcpin:127.0.0.1:5760", "stream"),
    ("/dev/ttyACM0", "/dev/ttyACM0", "stream"),
])
def test_connection_strings(text, device, kind):
    assert mavlink_driver.parse_connection(text) == mavlink_driver.Connection(device, kind)


def test_a_tlog_as_connection_is_read_to_the_end_and_published(hub, tmp_path):
    """``--connect FILE.tlog``: the same decoder as replay, as fast as possible, exit 0 at the end."""
    flight, mapping = FLIGHT, FLIGHT_MAPPING
    hub.clear()
    cli = Cli(["drive", "mavlink", "--connect", str(flight), "--mapping", str(mapping),
               "--zenoh-connect", hub.endpoint])
    try:
        assert cli.wait() == 0, cli.err
        final, batches = hub.final_run(vehicle="auav1")
    finally:
        cli.kill()
    offline, _ = read_tlog(flight, build_streams(load_mapping(mapping)))
    assert_same_windows(arrays(batches), batches_to_arrays(offline[("auav1", "roll")]), "driver on a tlog")
    assert final["source"] == "tlog" and final["bad_packets_total"] == 0
