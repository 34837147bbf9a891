"""``servoid sim canbus``: the socketcand-protocol CAN hub (wire format, relaying, hostile input, signals).

Every socket is on 127.0.0.1; hubs run as subprocesses (``--port 0 --port-file``) that each test
stops itself. No assertion depends on timing: synchronisation is by observable effects (a frame
arriving, a connection closed by the hub), timeouts are only there to fail instead of hanging.
"""

from __future__ import annotations

import asyncio
import gc
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest
from can.interfaces.socketcand.socketcand import (convert_ascii_message_to_can_message,
                                                  convert_can_message_to_ascii_message)

from servoid.edge.dronecan import CanBusConfig, open_node
from servoid.sim import plant
from servoid.sim.emulators.can_hub import (MALFORMED_KINDS, CanFrame, HubConfig, MessageSplitter, format_frame, main,
                                 parse_send, serve)
from servoid.sim.emulators.can_servo import LoopRecorder, expected_signals

START_TIMEOUT_S = 30.0
RUN_TIMEOUT_S = 120.0
RECV_TIMEOUT_S = 10.0


# --- helpers ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Hub:
    process: subprocess.Popen
    port: int


def _wait_for_port(process: subprocess.Popen, port_file: Path) -> int:
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if port_file.exists():
            return int(port_file.read_text())
        if process.poll() is not None:
            raise AssertionError(f"hub exited early ({process.returncode}): {process.communicate()}")
        time.sleep(0.02)
    raise AssertionError("hub did not report its port")


@contextmanager
def hub_process(tmp_path: Path, *extra: str):
    """A ``servoid sim canbus`` subprocess on a free port; always reaped."""
    port_file = tmp_path / f"hub-{time.monotonic_ns()}.port"
    process = subprocess.Popen([sys.executable, "-m", "servoid.cli", "sim", "canbus", "--port", "0",
                                "--port-file", str(port_file), *extra],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        yield Hub(process, _wait_for_port(process, port_file))
    finally:
        if process.poll() is None:
            process.kill()
        process.communicate(timeout=RUN_TIMEOUT_S)


def stop_hub(hub: Hub, sig: int = signal.SIGINT) -> tuple[int, str, dict[str, int]]:
    """Signal the hub; returns (exit status, stdout, the counters it printed)."""
    hub.process.send_signal(sig)
    out, err = hub.process.communicate(timeout=RUN_TIMEOUT_S)
    lines = [line for line in out.splitlines() if "stopped;" in line]
    assert lines, (out, err)
    counters = dict(pair.split("=") for pair in lines[-1].split("stopped;")[1].split())
    return hub.process.returncode, out, {k: int(v) for k, v in counters.items()}


def socketcand_bus(port: int, channel: str = "vcan0") -> can.BusABC:
    return can.Bus(interface="socketcand", channel=channel, host="127.0.0.1", port=port, tcp_tune=True)


def raw_client(port: int, *, handshake: bool = True, channel: str = "vcan0") -> socket.socket:
    """A plain TCP client; with ``handshake`` it opens ``channel`` in raw mode like python-can does."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=RECV_TIMEOUT_S)
    assert sock.recv(64) == b"< hi >"
    if handshake:
        for command in (f"< open {channel} >", "< rawmode >"):
            sock.sendall(command.encode())
            assert sock.recv(64) == b"< ok >"
    return sock


def closed_by_peer(sock: socket.socket) -> bool:
    """Read until the hub closes the connection (True) or the timeout passes (False)."""
    deadline = time.monotonic() + RECV_TIMEOUT_S
    try:
        while time.monotonic() < deadline:
            if not sock.recv(65536):
                return True
    except (ConnectionResetError, BrokenPipeError):
        return True
    except socket.timeout:
        return False
    return False


def exchange(a: can.BusABC, b: can.BusABC, can_id: int) -> None:
    """``a`` → ``b`` and back, one extended frame each way, content checked."""
    for src, dst, payload in ((a, b, b"\x01\x02"), (b, a, b"\x03")):
        src.send(can.Message(arbitration_id=can_id, is_extended_id=True, data=payload))
        got = dst.recv(RECV_TIMEOUT_S)
        assert got is not None and (got.arbitration_id, bytes(got.data)) == (can_id, payload)


def spin_until(node, stop: threading.Event) -> None:
    while not stop.is_set():
        node.spin(0.05)


def expect_frame(bus: can.BusABC, can_id: int, data: bytes, extended: bool) -> None:
    got = bus.recv(RECV_TIMEOUT_S)
    assert got is not None
    assert (got.arbitration_id, bytes(got.data), got.is_extended_id) == (can_id, data, extended)


# --- wire format (pure) ------------------------------------------------------------------------

STREAM = (b"  junk< send 123 2 1 ff >\n< send 1FFFFFFF 0 >< send 12 1 5< rawmode >"
          b"\xff\xfe<" + b"a" * 40 + b"> tail")


def _split(chunks) -> list:
    splitter = MessageSplitter(max_message=32)
    items = [item for chunk in chunks for item in splitter.feed(chunk)]
    return items + splitter.close()


def test_splitter_is_independent_of_segmentation():
    """Every two-way cut of the stream (and byte-by-byte feeding) gives the same items."""
    whole = _split([STREAM])
    assert whole == [("garbage", 4), ("message", b" send 123 2 1 ff "), ("message", b" send 1FFFFFFF 0 "),
                     ("truncated", b""), ("message", b" rawmode "), ("garbage", 2), ("overlong", b""),
                     ("garbage", 4)]
    for cut in range(1, len(STREAM)):
        assert _split([STREAM[:cut], STREAM[cut:]]) == whole, cut
    assert _split([bytes([c]) for c in STREAM]) == whole


@pytest.mark.parametrize("text, expected", [
    ("send 123 2 1 ff", CanFrame(0x123, False, b"\x01\xff")),
    ("send 1FFFFFFF 0", CanFrame(0x1FFFFFFF, True, b"")),
    ("send 7ff 8 0 1 2 3 4 5 6 7", CanFrame(0x7FF, False, bytes(range(8)))),
    ("send 12G 1 0", "bad_hex"),
    ("send 123 1 100", "bad_hex"),
    ("send 123 1 0x1", "bad_hex"),
    ("send 1234 1 1", "bad_id"),
    ("send 800 1 1", "bad_id"),
    ("send 20000000 1 1", "bad_id"),
    ("send 123 9 1 2 3 4 5 6 7 8 9", "oversize_dlc"),
    ("send 123 3 1 2", "truncated"),
    ("send 123", "truncated"),
    ("send 123 1 1 2", "bad_length"),
])
def test_parse_send(text, expected):
    assert parse_send(text.split()) == expected


def test_wire_format_round_trips_with_python_can_client():
    """python-can's own encoder feeds parse_send; its own decoder reads format_frame."""
    for message in (can.Message(arbitration_id=0x1ABCDE0F, is_extended_id=True, data=b"\x00\x10\xff"),
                    can.Message(arbitration_id=0x05, is_extended_id=False, data=b""),
                    can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(range(8)))):
        ascii_send = convert_can_message_to_ascii_message(message)
        frame = parse_send(ascii_send[1:-1].split())
        assert frame == CanFrame(message.arbitration_id, message.is_extended_id, bytes(message.data))
        back = convert_ascii_message_to_can_message(format_frame(frame, 1234.5678905).decode())
        assert (back.arbitration_id, back.is_extended_id, bytes(back.data)) == (
            message.arbitration_id, message.is_extended_id, bytes(message.data))
        assert back.timestamp == pytest.approx(1234.567891, abs=1e-6)


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.10", "::1", "example.com"])
def test_refuses_non_loopback_hosts(host, capsys):
    assert main(["--host", host, "--port", "0"]) == 2
    assert "loopback" in capsys.readouterr().err


# --- two processes exchanging DroneCAN through the hub ------------------------------------------

def test_servo_process_and_client_exchange_dronecan_through_the_hub(tmp_path):
    """A canservo subprocess (servo + flight controller, two connections) and an in-test python-can
    socketcand client decoding with dronecan: every tick's KeyValue SID_R, ArrayCommand and Status
    arrive, and the recorded samples equal the emulator's loop bit for bit."""
    ticks, seed = 2000, 3
    with hub_process(tmp_path) as hub:
        listener = open_node(CanBusConfig("socketcand", "vcan0", port=hub.port), None)
        recorder = LoopRecorder(listener, actuator_id=3, servo_node_id=20)
        stop = threading.Event()
        spinner = threading.Thread(target=spin_until, args=(listener, stop))
        spinner.start()
        try:
            servo = subprocess.run(
                [sys.executable, "-m", "servoid.cli", "sim", "canservo", "--interface", "socketcand",
                 "--channel", "vcan0", "--host", "127.0.0.1", "--port", str(hub.port), "--actuator-id", "3",
                 "--plant", "servo", "--fast", "--duration", str(ticks * 0.005), "--seed", str(seed)],
                capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
            assert servo.returncode == 0, servo.stderr
            assert f"ticks={ticks} commands_applied={ticks} statuses_received={ticks} missed_feedback=0" \
                in servo.stdout
            deadline = time.monotonic() + RECV_TIMEOUT_S
            while len(recorder.rows) < ticks and time.monotonic() < deadline:
                time.sleep(0.01)
        finally:
            stop.set()
            spinner.join(timeout=RUN_TIMEOUT_S)
            listener.close()
        code, out, counters = stop_hub(hub)
    expected = expected_signals(plant("servo"), ticks, seed)
    got = recorder.signals(0.005)
    assert got.n_samples == ticks
    np.testing.assert_array_equal(got.r, expected.r)
    np.testing.assert_array_equal(got.u, expected.u)
    np.testing.assert_array_equal(got.y, expected.y)
    assert {10, 20} <= recorder.node_status_sources
    assert code == 0 and "listening on 127.0.0.1:" in out
    # Three clients: every frame from the servo process went to its other connection and to us — but the
    # servo nodes' last NodeStatus frames can still be in the hub's relay while our listener disconnects
    # (seen once in CI: 20005 of 2 x 10003), so allow those two.
    assert counters["frames_in"] >= 5 * ticks
    assert 2 * counters["frames_in"] - 2 <= counters["frames_out"] <= 2 * counters["frames_in"]
    assert counters["clients_total"] == 3 and all(counters[k] == 0 for k in MALFORMED_KINDS)


# --- hostile traffic ---------------------------------------------------------------------------

HOSTILE = [
    (b"garbage!!", "garbage"),
    (b"< send 123 2 1 ", "truncated"),                  # cut by the next message
    (b"< send 12G 1 0 >", "bad_hex"),
    (b"< send 1FFFFFFF 1 zz >", "bad_hex"),
    (b"< send 123 9 1 2 3 4 5 6 7 8 9 >", "oversize_dlc"),
    (b"< send 123 3 1 2 >", "truncated"),
    (b"< send 123 1 1 2 >", "bad_length"),
    (b"< send 1234 1 1 >", "bad_id"),
    (b"< send 800 1 1 >", "bad_id"),
    (b"< launch missiles >", "bad_command"),
    (b"< open vcan0 >", "bad_command"),                 # already open
    (b"\xff\xfe\x00\x80", "garbage"),
    (b"<" + b"A" * 600 + b">", "overlong"),
]


def test_hostile_traffic_is_counted_and_ignored(tmp_path):
    with hub_process(tmp_path) as hub:
        a, b = socketcand_bus(hub.port), socketcand_bus(hub.port)
        try:
            exchange(a, b, 0x1000)
            # One client sends every kind of malformed input, then a valid frame: it stays connected.
            hostile = raw_client(hub.port)
            hostile.sendall(b"".join(chunk for chunk, _ in HOSTILE))
            hostile.sendall(b"< send 321 2 de ad >")
            expect_frame(a, 0x321, b"\xde\xad", False)
            expect_frame(b, 0x321, b"\xde\xad", False)
            exchange(a, b, 0x1001)
            # Before the handshake: an unserved channel is refused with an error reply.
            stranger = raw_client(hub.port, handshake=False)
            stranger.sendall(b"< open can7 >")
            assert stranger.recv(64) == b"< error could not open bus >"
            stranger.close()
            # A connection that ends in the middle of a message.
            cut = raw_client(hub.port)
            cut.sendall(b"< send 123 1")
            cut.shutdown(socket.SHUT_WR)
            assert closed_by_peer(cut)
            cut.close()
            # Abusive clients are disconnected: endless bad commands, a garbage flood.
            flood = raw_client(hub.port)
            flood.sendall(b"< nonsense >" * 200)
            assert closed_by_peer(flood)
            spray = raw_client(hub.port)
            try:
                spray.sendall(b"x" * 100_000)
            except (ConnectionResetError, BrokenPipeError):
                pass
            assert closed_by_peer(spray)
            for s in (flood, spray):
                s.close()
            exchange(a, b, 0x1002)
            hostile.sendall(b"< send 1FFFFFFF 0 >")
            expect_frame(a, 0x1FFFFFFF, b"", True)
            hostile.close()
        finally:
            a.shutdown()
            b.shutdown()
        code, _, counters = stop_hub(hub)
    assert code == 0
    expected = {kind: sum(k == kind for _, k in HOSTILE) for kind in MALFORMED_KINDS}
    expected["truncated"] += 1                       # the connection cut mid-message
    expected["garbage"] += 1                         # the spray, counted when it is cut off
    expected["bad_channel"] = 1                      # the stranger
    expected["bad_command"] += HubConfig().max_errors + 1   # the flood, cut off at its limit
    assert {k: counters[k] for k in MALFORMED_KINDS} == expected
    assert counters["abusive_disconnects"] == 2
    assert counters["garbage_bytes"] > HubConfig().max_garbage_bytes
    assert counters["frames_in"] == 3 * 2 + 2 and counters["clients_now"] == 0


# python-can's socketcand client leaks its socket when the handshake fails.
@pytest.mark.filterwarnings("ignore::ResourceWarning", "ignore::pytest.PytestUnraisableExceptionWarning")
def test_python_can_client_opening_an_unserved_channel_fails_cleanly(tmp_path):
    with hub_process(tmp_path, "--channel", "vcan0", "--channel", "vcan1") as hub:
        with pytest.raises(can.CanError, match="could not open bus"):
            socketcand_bus(hub.port, channel="can9")
        gc.collect()
        a, b = socketcand_bus(hub.port), socketcand_bus(hub.port)
        c, d = socketcand_bus(hub.port, "vcan1"), socketcand_bus(hub.port, "vcan1")
        try:
            exchange(a, b, 0x77)
            # Channels are separate buses: once d has c's frame, the hub has handled it, so a
            # frame leaked to vcan0 would reach a before b's.
            c.send(can.Message(arbitration_id=0x78, is_extended_id=True, data=b"\x09"))
            expect_frame(d, 0x78, b"\x09", True)
            b.send(can.Message(arbitration_id=0x79, is_extended_id=True, data=b""))
            expect_frame(a, 0x79, b"", True)
        finally:
            for bus in (a, b, c, d):
                bus.shutdown()
        code, _, counters = stop_hub(hub)
    assert code == 0 and counters["bad_channel"] == 1


class _InProcessHub:
    """``serve()`` on its own event loop thread, for limits too costly to reach with the defaults."""

    def __init__(self, config: HubConfig, tmp_path: Path):
        self.port_file = tmp_path / "inproc.port"
        self.stats = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=asyncio.run, args=(self._main(config),))

    async def _main(self, config: HubConfig) -> None:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        self._ready.set()
        with open("/dev/null", "w") as quiet:
            self.stats = await serve(config, port_file=self.port_file, stop=self._stop, out=quiet)

    def __enter__(self) -> int:
        self._thread.start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self.port_file.exists():
            assert time.monotonic() < deadline and self._thread.is_alive()
            time.sleep(0.01)
        return int(self.port_file.read_text())

    def __exit__(self, *exc) -> None:
        self._ready.wait(START_TIMEOUT_S)
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(RUN_TIMEOUT_S)


_TCP_CLOSE = 7  # tcpi_state in Linux's struct tcp_info


def _reset_by_hub(sock: socket.socket) -> bool:
    """True once the hub has aborted the connection, read from the kernel without consuming data."""
    return sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, 1)[0] == _TCP_CLOSE


def test_client_that_does_not_read_is_disconnected(tmp_path):
    """A raw-mode client that never reads is dropped once its queue passes the limit; the bus lives on."""
    hub = _InProcessHub(HubConfig(max_write_buffer=32 * 1024), tmp_path)
    with hub as port:
        idle = socket.socket()
        idle.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        idle.connect(("127.0.0.1", port))
        idle.settimeout(RECV_TIMEOUT_S)
        assert idle.recv(64) == b"< hi >"
        for command in (b"< open vcan0 >", b"< rawmode >"):
            idle.sendall(command)
            assert idle.recv(64) == b"< ok >"
        sender = raw_client(port)
        batch = b"< send 1FFFFFFF 8 ff ff ff ff ff ff ff ff >" * 1000
        try:
            for _ in range(400):
                sender.sendall(batch)
                sender.sendall(b"< echo >")
                assert sender.recv(64) == b"< echo >"     # the hub has handled the batch
                if _reset_by_hub(idle):
                    break
            else:
                pytest.fail("the idle client was never disconnected")
        finally:
            sender.close()
            idle.close()
        a, b = socketcand_bus(port), socketcand_bus(port)
        try:
            exchange(a, b, 0x42)
        finally:
            a.shutdown()
            b.shutdown()
    assert hub.stats.abusive_disconnects == 1 and hub.stats.clients_now == 0


def test_sigterm_stops_the_hub_with_status_0(tmp_path):
    with hub_process(tmp_path) as hub:
        bus = socketcand_bus(hub.port)
        bus.shutdown()
        code, out, counters = stop_hub(hub, signal.SIGTERM)
    assert code == 0 and counters["clients_total"] == 1
