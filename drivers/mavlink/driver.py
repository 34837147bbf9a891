"""``servoid drive mavlink``: MAVLink 2 telemetry → uniform per-actuator sample streams on zenoh.

::

    servoid drive mavlink --connect CONN --mapping FILE.toml [--signing-key HEX] [--require-signing]
                          [--zenoh-connect EP | --zenoh-config FILE] [--driver-id ID] [--duration S]

``CONN`` is a mavutil connection string: ``udpin:``/``udp:``/``udpout:``/``tcp:``/``tcpin:`` on
127.0.0.1 or localhost (any other host is refused, as are broadcast and multicast), ``uds:PATH``, a
serial device (``--baud``), or a ``.tlog`` file, read as fast as possible like
``servoid replay --as-fast-as-possible`` (the same decoder; the run ends at the end of the file).

Every message goes through one :class:`~servoid.drivers.mavlink.link.LinkDecoder` (the mapping's actuator
streams, per-vehicle heartbeat watchdogs, counters). UDP datagrams are parsed one by one, so a
damaged datagram costs only itself. The decoder is ticked every 100 ms (link checks, then the
batches the aligners decided are published) and each vehicle's ``servoid/<vehicle>/link/status``
goes out every second; the driver sends a GCS ``HEARTBEAT`` at 1 Hz (so ``udpout`` and TCP peers
learn where to send).

Signing (``--signing-key``, 64 hex digits): wrongly signed frames are rejected; with
``--require-signing`` unsigned and replayed frames too. Every rejection is counted in
``rejected_signatures``, never fatal. :class:`SigningPolicy` closes two gaps of pymavlink's
checks (wrongly signed frames let in with the unsigned ones; a forged frame moving a genuine
stream's replay window).

Exit status: 0 on SIGINT/SIGTERM, at ``--duration`` or at the end of a file, after flushing every
decidable sample (``pull(final=True)``) and publishing it; 2 for bad arguments or a mapping error
(one line on stderr, naming the selector); 1 when the connection or the zenoh session cannot be
opened.
"""

from __future__ import annotations

import json
import math
import os
import select
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import zenoh

from servoid.core.errors import DataShapeError, UsageError
from servoid.core.wire import SampleBatch, check_name
from servoid.edge.bus import add_bus_arguments, config_from_args, open_session
from servoid.edge.cli import CommandParser, configure, stop_on_signals, usage_failure
from servoid.edge.mavlink import connect, mavlink, mavutil, parse_signing_key
from servoid.edge.mavlink_frames import DatagramParse, bad_data_kind, parse_datagram
from servoid.edge.net import loopback_host_port, loopback_udp

from servoid.drivers.mapping import load_mapping
from servoid.drivers.mavlink.decode import build_streams
from servoid.drivers.mavlink.link import HEARTBEAT_TIMEOUT_S, LinkDecoder
from servoid.drivers.publish import BusPublisher, add_publish_arguments, describe_publishing
from servoid.drivers.files.playback import ReplayReport, publish_records, publish_status
from servoid.drivers.files.tlog import TlogError, TlogScan, new_parser, read_records

PROG = "servoid drive mavlink"
TICK_S = 0.1
STATUS_EVERY_S = 1.0
HEARTBEAT_EVERY_S = 1.0
#: Link id this driver puts in the signatures of its own frames.
SIGNING_LINK_ID = 1
#: Datagrams read per loop turn at most, so that ticks keep their cadence under a flood.
MAX_READS_PER_TURN = 2000
#: Receive buffer asked for on UDP sockets: bursts (a paced-up emulator, a radio catching up) must
#: not overflow the kernel's default ~200 kB (the kernel caps it at net.core.rmem_max).
UDP_RCVBUF_BYTES = 4 << 20
RECONNECT_EVERY_S = 1.0
SOURCE_SYSTEM, SOURCE_COMPONENT = 255, mavlink.MAV_COMP_ID_MISSIONPLANNER
_FILE_SUFFIXES = (".tlog", ".mavlink")
_REFUSED_PREFIXES = {"udpbcast": "broadcast", "mcast": "multicast", "ws": "websocket", "wss": "websocket",
                     "wsserver": "websocket", "csv": "CSV log"}
_NOT_TELEMETRY_SUFFIXES = (".bin", ".px4log", ".log", ".asc", ".blf", ".csv")


# --- connection strings ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Connection:
    """A checked connection string: the mavutil ``device`` and how it is read.

    kind : ``datagram`` (UDP, parsed per datagram), ``stream`` (TCP, Unix socket, serial) or
        ``file`` (a tlog, read record by record).
    """

    device: str
    kind: Literal["datagram", "stream", "file"]


def parse_connection(text: str) -> Connection:
    """Check ``--connect``: loopback hosts only, no broadcast/multicast, tlogs as files.

    Raises
    ------
    UsageError — the string and the reason.
    """
    text = text.strip()
    prefix, sep, rest = text.partition(":")
    prefix = prefix.lower() if sep else ""
    if prefix in _REFUSED_PREFIXES:
        raise UsageError(f"--connect {text!r}: {_REFUSED_PREFIXES[prefix]} connections are not supported")
    if prefix in ("udpin", "udpout", "udp"):
        try:
            return Connection(loopback_udp(text).device, "datagram")
        except ValueError as exc:
            raise UsageError(f"--connect {exc}") from None
    if prefix in ("tcp", "tcpin"):
        host, port = loopback_host_port(rest, f"--connect {text!r}:")
        return Connection(f"{prefix}:{host}:{port}", "stream")
    if prefix in ("uds", "unix"):
        return Connection(text, "stream")
    suffix = Path(text).suffix.lower()
    if suffix in _FILE_SUFFIXES or (Path(text).is_file() and suffix not in _NOT_TELEMETRY_SUFFIXES):
        if not Path(text).is_file():
            raise UsageError(f"--connect {text!r}: no such file")
        return Connection(text, "file")
    if suffix in _NOT_TELEMETRY_SUFFIXES:
        raise UsageError(f"--connect {text!r}: not a MAVLink telemetry log (.tlog); CAN logs go to servoid replay")
    if sep:  # mavutil reads a bare HOST:PORT as UDP
        _, port = loopback_host_port(text, "--connect")
        return Connection(f"udpin:127.0.0.1:{port}", "datagram")
    return Connection(text, "stream")  # a serial device


# --- configuration --------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class DriverConfig:
    """Everything ``servoid drive mavlink`` needs; build it with :meth:`from_args`."""

    connection: Connection
    mapping: Path
    zenoh_config: zenoh.Config = field(compare=False, repr=False)
    signing_key: bytes | None = field(default=None, repr=False)
    require_signing: bool = False
    driver_id: str | None = None
    duration_s: float | None = None
    baud: int = 115200
    heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S
    bundle: bool = False

    @classmethod
    def from_args(cls, argv: list[str] | None) -> "DriverConfig":
        """Parse and validate the command line; :class:`UsageError` names the bad argument."""
        p = CommandParser(prog=PROG, description="MAVLink 2 telemetry → per-actuator sample streams on zenoh")
        p.add_argument("--connect", required=True, metavar="CONN",
                       help="mavutil connection string (udpin:127.0.0.1:14550, tcp:127.0.0.1:5760, "
                            "/dev/ttyACM0, flight.tlog)")
        p.add_argument("--mapping", type=Path, required=True, help="mapping TOML (docs/contracts.md)")
        p.add_argument("--signing-key", metavar="HEX", help="MAVLink 2 signing key, 64 hex digits (32 bytes)")
        p.add_argument("--require-signing", action="store_true",
                       help="reject unsigned and replayed frames (needs --signing-key)")
        p.add_argument("--driver-id", help="liveliness id servoid/@live/driver/ID [mavlink-<vehicles>]")
        p.add_argument("--duration", type=float, help="stop after this many seconds (default: SIGINT/SIGTERM)")
        p.add_argument("--baud", type=int, default=115200, help="serial baud rate [115200]")
        p.add_argument("--heartbeat-timeout", type=float, default=HEARTBEAT_TIMEOUT_S,
                       help=f"link loss after this long without a vehicle HEARTBEAT [{HEARTBEAT_TIMEOUT_S:g} s]")
        add_publish_arguments(p)
        add_bus_arguments(p)
        args = p.parse_args(argv)
        key = parse_signing_key(args.signing_key)
        if args.require_signing and key is None:
            raise UsageError("--require-signing needs --signing-key")
        for flag, value in (("--duration", args.duration), ("--heartbeat-timeout", args.heartbeat_timeout)):
            if value is not None and not (math.isfinite(value) and value > 0):
                raise UsageError(f"{flag} must be a positive number of seconds, got {value:g}")
        if args.baud <= 0:
            raise UsageError(f"--baud must be positive, got {args.baud}")
        try:
            if args.driver_id is not None:
                check_name(args.driver_id, "--driver-id")
            zconf = config_from_args(args)
        except DataShapeError as exc:
            raise UsageError(str(exc)) from None
        return cls(parse_connection(args.connect), args.mapping, zconf, key, args.require_signing,
                   args.driver_id, args.duration, args.baud, args.heartbeat_timeout, args.bundle)


def default_driver_id(decoder: LinkDecoder) -> str:
    name = "mavlink-" + "-".join(decoder.vehicles)
    return name[:64]


# --- signing --------------------------------------------------------------------------------------


class SigningPolicy:
    """Which incoming frames a keyed parser accepts: genuine signed ones, and unsigned ones unless required.

    Installed on one ``MAVLink`` parser, it corrects two pymavlink behaviours:

    * ``allow_unsigned_callback`` is also asked about frames whose signature *failed*, so a callback
      that lets unsigned frames in would let wrongly signed ones in too; here a failed signature is
      always rejected;
    * the signing timestamp of a frame is stored *before* its signature is compared, so one forged
      frame stamped far in the future would get every later genuine frame of that (link, system,
      component) rejected as a replay; here a failed check leaves the replay window as it was.
    """

    def __init__(self, mav: mavlink.MAVLink, *, require: bool):
        self.require = require
        self._mav = mav
        self._check = mav.check_signature
        self._failed = False
        mav.check_signature = self.check_signature

    def check_signature(self, msgbuf, src_system: int, src_component: int) -> bool:
        stamps = self._mav.signing.stream_timestamps
        key = (msgbuf[-13], src_system, src_component)
        before = stamps.get(key)
        ok = self._check(msgbuf, src_system, src_component)
        if not ok:
            if before is None:
                stamps.pop(key, None)
            else:
                stamps[key] = before
        self._failed = not ok
        return ok

    def allow_unsigned(self, mav, msg_id: int) -> bool:
        """pymavlink's callback; consulted for unsigned frames and for frames that failed the check."""
        failed, self._failed = self._failed, False
        return not failed and not self.require


def sign_connection(conn: mavutil.mavfile, key: bytes, require: bool) -> SigningPolicy:
    """Signing on a live connection: our frames signed (link id :data:`SIGNING_LINK_ID`), incoming checked."""
    policy = SigningPolicy(conn.mav, require=require)
    conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=policy.allow_unsigned,
                       link_id=SIGNING_LINK_ID)
    return policy


def sign_parser(mav: mavlink.MAVLink, key: bytes, require: bool) -> SigningPolicy:
    """Signing on a log parser: nothing goes out, and a log's old stamps are acceptable (timestamp 0)."""
    policy = SigningPolicy(mav, require=require)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = False
    mav.signing.allow_unsigned_callback = policy.allow_unsigned
    mav.signing.link_id = SIGNING_LINK_ID
    mav.signing.timestamp = 0
    return policy


# --- the live link --------------------------------------------------------------------------------


def _now_us() -> int:
    return time.time_ns() // 1000


class LiveLink:
    """A network or serial connection: wait for, read and parse traffic; send our heartbeat.

    A TCP peer that closes the connection is re-dialled every :data:`RECONNECT_EVERY_S` (one
    attempt each, the loop keeps its cadence meanwhile).
    """

    def __init__(self, conn: mavutil.mavfile, kind: str):
        self.conn = conn
        self.kind = kind
        self._readable = False
        self._closed_at: float | None = None
        if kind == "datagram":
            conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF_BYTES)

    def wait(self, timeout_s: float) -> None:
        """Until traffic is waiting or ``timeout_s`` has passed."""
        fd = getattr(self.conn, "fd", None)
        self._readable = False
        if self._closed_at is not None or fd is None:
            time.sleep(timeout_s)
            self._redial()
            return
        try:
            self._readable = bool(select.select([fd], [], [], timeout_s)[0])
        except (OSError, ValueError):
            time.sleep(timeout_s)

    def read(self, decoder: LinkDecoder) -> list[SampleBatch]:
        """Everything waiting (bounded), fed to ``decoder``; batches a clock reset completed."""
        if self._closed_at is not None:
            return []
        out: list[SampleBatch] = []
        for _ in range(MAX_READS_PER_TURN):
            try:
                data = self.conn.recv() if self.kind == "datagram" else self.conn.recv(65536)
            except OSError:
                decoder.on_bad("socket_error")
                break
            if not data:
                if self.kind == "stream" and self._readable and isinstance(self.conn, mavutil.mavtcp):
                    self._closed_at = time.monotonic()  # readable yet empty: the peer closed
                break
            rx_us = _now_us()
            parsed = parse_datagram(self.conn.mav, data) if self.kind == "datagram" else self._parse_stream(data)
            out += decoder.on_parsed(parsed, rx_us)
            if self.kind != "datagram":
                break
        return out

    def _redial(self) -> None:
        if self._closed_at is None or time.monotonic() - self._closed_at < RECONNECT_EVERY_S:
            return
        try:
            if self.conn.port is not None:
                self.conn.port.close()
            self.conn.retries = 0
            self.conn.do_connect()
            self.conn.fd = self.conn.port.fileno()
            self._closed_at = None
        except OSError:
            self._closed_at = time.monotonic()

    def _parse_stream(self, data: bytes) -> DatagramParse:
        """A chunk of a byte stream: frames may span reads, so the parser keeps its state."""
        try:
            parsed = self.conn.mav.parse_buffer(data) or []
        except Exception:  # hostile bytes must never stop the driver
            return DatagramParse((), ("other",))
        good = tuple(m for m in parsed if m.get_type() != "BAD_DATA")
        bad = tuple(bad_data_kind(getattr(m, "reason", "")) for m in parsed if m.get_type() == "BAD_DATA")
        return DatagramParse(good, bad)

    def send_heartbeat(self) -> None:
        if self._closed_at is not None:
            return
        try:
            self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                         mavlink.MAV_STATE_ACTIVE)
        except OSError:
            pass  # a peer not there yet (udpout, TCP reconnecting) is not an error

    def close(self) -> None:
        self.conn.close()


@dataclass(frozen=True, slots=True)
class LiveReport:
    """What a live run did (``end_us``: UNIX µs at the end)."""

    wall_s: float
    batches: int
    samples: int
    end_us: int


def run_live(link: LiveLink, decoder: LinkDecoder, publisher: BusPublisher, stop: threading.Event, *,
             duration_s: float | None) -> LiveReport:
    """Read, tick every :data:`TICK_S`, publish status every :data:`STATUS_EVERY_S` until stopped; flush."""
    start = time.monotonic()
    now = time.time()
    next_tick, next_status, next_heartbeat = now + TICK_S, now + STATUS_EVERY_S, now
    while not stop.is_set() and (duration_s is None or time.monotonic() - start < duration_s):
        link.wait(max(0.0, min(next_tick, next_status, next_heartbeat) - time.time()))
        publisher.publish_all(link.read(decoder))
        now = time.time()
        if now >= next_tick:
            publisher.publish_all(decoder.tick(int(now * 1e6)))
            next_tick = now + TICK_S
        if now >= next_status:
            publish_status(publisher, decoder, int(now * 1e6), source="live")
            next_status = max(next_status + STATUS_EVERY_S, now)
        if now >= next_heartbeat:
            link.send_heartbeat()
            next_heartbeat = now + HEARTBEAT_EVERY_S
    publisher.publish_all(link.read(decoder) + decoder.finish())
    end_us = _now_us()
    publish_status(publisher, decoder, end_us, source="live", final=True)
    return LiveReport(time.monotonic() - start, publisher.batches, publisher.samples, end_us)


# --- entry point ----------------------------------------------------------------------------------


def _error(message: str, status: int) -> int:
    usage_failure(PROG, message)
    return status


def _open_link(config: DriverConfig) -> LiveLink:
    c = config.connection
    kwargs = {"baud": config.baud} if c.kind == "stream" and ":" not in c.device else {}
    if c.device.startswith("tcp:"):
        kwargs["retries"] = 0  # one attempt: a vehicle that is not there is reported, not waited for
    conn = connect(c.device, source_system=SOURCE_SYSTEM, source_component=SOURCE_COMPONENT, **kwargs)
    if config.signing_key is not None:
        sign_connection(conn, config.signing_key, config.require_signing)
    return LiveLink(conn, c.kind)


def _describe_input(config: DriverConfig, decoder: LinkDecoder) -> str:
    c = config.connection
    signing = ("signing required" if config.require_signing else "signed frames checked, unsigned accepted"
               if config.signing_key else "no signing")
    what = f"reading tlog {c.device} as fast as possible" if c.kind == "file" else f"reading {c.device}"
    return (f"{PROG}: {what} (MAVLink 2, {signing}, link loss after "
            f"{config.heartbeat_timeout_s:g} s without HEARTBEAT) for {', '.join(decoder.vehicles)}")


def main(argv: list[str] | None = None) -> int:
    """``servoid drive mavlink`` — see the module docstring for the exit statuses."""
    config = configure(PROG, DriverConfig.from_args, argv)
    if isinstance(config, int):
        return config
    try:
        decoder = LinkDecoder(build_streams(load_mapping(config.mapping)),
                              heartbeat_timeout_s=config.heartbeat_timeout_s)
    except DataShapeError as exc:
        return _error(str(exc), 2)
    driver_id = config.driver_id or default_driver_id(decoder)
    stop = threading.Event()
    with stop_on_signals(stop):
        return _run(config, decoder, driver_id, stop)


def _run(config: DriverConfig, decoder: LinkDecoder, driver_id: str, stop: threading.Event) -> int:
    link = None
    if config.connection.kind != "file":
        try:
            link = _open_link(config)
        except ModuleNotFoundError as exc:
            return _error(f"cannot open {config.connection.device}: serial ports need {exc.name} (pyserial), "
                          "which is not installed", 1)
        except Exception as exc:  # mavutil raises OSError, ValueError, serial errors
            return _error(f"cannot open {config.connection.device} ({type(exc).__name__}: {exc})", 1)
    try:
        print(_describe_input(config, decoder), flush=True)
        try:
            session = open_session(config.zenoh_config)
        except zenoh.ZError as exc:
            return _error(f"cannot open the zenoh session ({exc})", 1)
        with session:
            publisher = BusPublisher(session, driver_id, bundle=config.bundle)
            try:
                for line in describe_publishing(PROG, (s.mapping for s in decoder.streams), config.zenoh_config,
                                                driver_id, bundle=config.bundle):
                    print(line, flush=True)
                print(f"{PROG}: ready (pid {os.getpid()})", flush=True)
                report = _drive(config, decoder, link, publisher, stop)
            except TlogError as exc:
                return _error(str(exc), 2)
            finally:
                publisher.close()
    finally:
        if link is not None:
            link.close()
    _print_report(decoder, report)
    return 0


def _drive(config: DriverConfig, decoder: LinkDecoder, link: LiveLink | None, publisher: BusPublisher,
           stop: threading.Event):
    if link is not None:
        return run_live(link, decoder, publisher, stop, duration_s=config.duration_s)
    mav = new_parser(source_system=SOURCE_SYSTEM, source_component=SOURCE_COMPONENT)
    if config.signing_key is not None:
        sign_parser(mav, config.signing_key, config.require_signing)
    timer = threading.Timer(config.duration_s, stop.set) if config.duration_s is not None else None
    if timer is not None:
        timer.daemon = True
        timer.start()
    try:
        return publish_records(read_records(config.connection.device, TlogScan()), decoder, publisher,
                               speed=None, stop=stop, mav=mav, source="tlog")
    finally:
        if timer is not None:
            timer.cancel()


def _print_report(decoder: LinkDecoder, report: LiveReport | ReplayReport) -> None:
    c = decoder.counters
    print(f"{PROG}: stopped after {report.wall_s:.2f} s: {c.messages} messages, "
          f"{sum(c.bad_packets.values())} bad packets, {c.rejected_signatures} rejected signatures; "
          f"published {report.batches} batches ({report.samples} samples)", flush=True)
    summary = {v: decoder.status(v, report.end_us).to_dict() for v in decoder.vehicles}
    print(f"{PROG}: summary {json.dumps(summary, sort_keys=True)}", flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
