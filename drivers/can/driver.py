"""``servoid drive can``: a CAN servo bus (DroneCAN) → uniform sample streams on zenoh.

::

    servoid drive can --interface socketcand --channel vcan0 --port 29536 --mapping servo.toml
    servoid drive can --interface socketcan --channel can0 --mapping servo.toml --zenoh-connect tcp/127.0.0.1:7447

Any python-can interface (``socketcan``, ``socketcand``, ``slcan``, ``virtual``, …; never
``udp_multicast``) through :mod:`servoid.edge.dronecan`. The driver is a passive DroneCAN node
(no node id: it never transmits); decoding, sampling and clocks are described in
:mod:`servoid.drivers.can.decode`. It publishes sample batches on ``servoid/<vehicle>/<actuator>/samples``,
``servoid/<vehicle>/link/status`` every second (frames, transfers, bad packets by kind, error
frames, bus errors, gaps, resampled samples, per-actuator counters) and a liveliness token
``servoid/@live/driver/<id>``. SIGINT/SIGTERM: publish what is left, exit 0. Unusable arguments,
mapping, bus or zenoh: one line on stderr, exit 2.

A bus that fails during the run (e.g. the socketcand hub closed the connection) is closed, every
actuator starts a new segment (no sample pairs values from both sides of the outage), the link
status says ``link_up: false`` and the driver tries to reopen the bus every
:data:`REOPEN_PERIOD_S` until it succeeds (``bus_reconnects`` counts it) or the driver is stopped.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import re
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can
import zenoh
from dronecan.driver.common import DriverError
from servoid.core.errors import DataShapeError, UsageError
from servoid.core.wire import bundle_key, check_name, link_status_key, liveliness_key, samples_key

from servoid.edge.bus import add_bus_arguments
from servoid.edge.cli import CommandParser, stop_on_signals, usage_failure
from servoid.edge.bus import config_from_args as zenoh_config_from_args
from servoid.edge.bus import endpoints, open_session
from servoid.edge.dronecan import SOCKETCAND_DEFAULT_PORT, CanBusConfig, open_node
from servoid.edge.net import loopback_host

from servoid.drivers.can.decode import CanLinkDecoder, build_streams
from servoid.drivers.can.node import NodeTap
from servoid.drivers.mapping import Mapping, load_mapping
from servoid.drivers.publish import BusPublisher, add_publish_arguments

PROG = "servoid drive can"
STATUS_PERIOD_S = 1.0
#: How long one receive slice lasts before batches are published [s].
SPIN_SLICE_S = 0.02
#: How often a failed bus is tried again [s].
REOPEN_PERIOD_S = 1.0
#: How long the reachability check of a socketcand server may take [s].
PROBE_TIMEOUT_S = 1.0


@dataclass(frozen=True, slots=True)
class DriveConfig:
    """One ``servoid drive can`` run: the bus, the liveliness id and an optional run time [s]."""

    bus: CanBusConfig
    driver_id: str
    duration_s: float | None = None
    bundle: bool = False


@dataclass(frozen=True, slots=True)
class DriveSummary:
    """What a run did: the publisher's totals and each vehicle's final link status."""

    batches: int
    samples: int
    statuses: dict[str, dict]

    def describe(self) -> str:
        first = next(iter(self.statuses.values()), {})
        keys = ("messages", "transfers", "bad_packets_total", "error_frames", "bus_errors", "gaps",
                "bus_reconnects")
        counts = " ".join(f"{k}={first.get(k, 0)}" for k in keys)
        return f"batches={self.batches} samples={self.samples} {counts}"


def default_driver_id(channel: str) -> str:
    return "can-" + (re.sub(r"[^A-Za-z0-9_-]", "_", channel)[:60] or "bus")


def _describe_mapping(mapping: Mapping) -> list[str]:
    lines = []
    for a in mapping.actuators:
        roles = "; ".join(f"{role}: {', '.join(s.text for s in getattr(a, role))}" for role in ("r", "u", "y"))
        lines.append(f"{a.vehicle}/{a.name} at {a.rate_hz:g} Hz ({roles})")
    return lines


def _announce(config: DriveConfig, mapping: Mapping, zconfig: zenoh.Config, out) -> None:
    print(f"{PROG}: listening on {config.bus.describe()} as a passive DroneCAN node; mapping {mapping.source}",
          file=out, flush=True)
    for line in _describe_mapping(mapping):
        print(f"{PROG}:   {line}", file=out, flush=True)
    connected = endpoints(zconfig, "connect")
    keys = ([bundle_key(v) for v in sorted({a.vehicle for a in mapping.actuators})] if config.bundle
            else [samples_key(a.vehicle, a.name) for a in mapping.actuators])
    keys += [link_status_key(v) for v in sorted({a.vehicle for a in mapping.actuators})]
    print(f"{PROG}: publishing {', '.join(keys)} and liveliness {liveliness_key('driver', config.driver_id)} "
          f"on zenoh {', '.join(connected)}", file=out, flush=True)


class _Link:
    """The bus of one run: the open node, or the attempts at reopening it after a failure.

    Reopening runs on a daemon thread, so the loop keeps publishing link status and a stop is
    never held up by python-can's blocking connect. For ``socketcand``, each attempt first checks
    with a bounded TCP connect that something listens (python-can's own client retries a refused
    connect in a tight loop for 10 s).
    """

    def __init__(self, bus: CanBusConfig, node, err):
        self.bus = bus
        self.node = node
        self.err = err
        self.disconnects = 0
        self.reconnects = 0
        self.last_error: str | None = None
        self._next_try = 0.0
        self._attempt: threading.Thread | None = None
        self._result: list = []
        self._closed = threading.Event()
        self._lock = threading.Lock()

    @property
    def up(self) -> bool:
        return self.node is not None

    def lost(self, exc: BaseException) -> None:
        self.disconnects += 1
        self.last_error = _one_line(exc)
        self._close_node()
        self._next_try = time.monotonic()
        print(f"{PROG}: bus lost: {self.last_error}; reopening {self.bus.describe()} every "
              f"{REOPEN_PERIOD_S:g} s", file=self.err, flush=True)

    def poll(self):
        """While down: start an attempt when one is due; returns the new node once one succeeded."""
        if self._attempt is not None:
            if self._attempt.is_alive():
                return None
            self._attempt = None
            outcome = self._result.pop()
            if isinstance(outcome, BaseException):
                self.last_error = _one_line(outcome)
                return None
            self.node = outcome
            self.reconnects += 1
            return outcome
        now = time.monotonic()
        if now >= self._next_try:
            self._next_try = now + REOPEN_PERIOD_S
            self._attempt = threading.Thread(target=self._open, name="can-reopen", daemon=True)
            self._attempt.start()
        return None

    def _open(self) -> None:
        try:
            if self.bus.interface == "socketcand":
                socket.create_connection((self.bus.host, int(self.bus.port)), timeout=PROBE_TIMEOUT_S).close()
            node = open_node(self.bus, None, catch_handler_exceptions=False)
        except Exception as exc:  # any failure to open: try again later
            self._result.append(exc)
            return
        with self._lock:
            if not self._closed.is_set():
                self._result.append(node)
                return
        node.close()  # the run ended meanwhile

    def wait(self, stop: threading.Event, timeout: float) -> None:
        """Sleep while down (returns early on stop or when an attempt ends)."""
        if self._attempt is not None:
            self._attempt.join(timeout)
        else:
            stop.wait(timeout)

    def _close_node(self) -> None:
        node, self.node = self.node, None
        if node is not None:
            try:
                node.close()
            except Exception:  # the connection is gone already
                pass

    def close(self) -> None:
        with self._lock:
            self._closed.set()
            leftover = [n for n in self._result if not isinstance(n, BaseException)]
            self._result.clear()
        for node in leftover:  # an attempt that succeeded after the last poll
            node.close()
        self._close_node()

    def status(self) -> dict:
        return {"link_up": self.up, "bus_disconnects": self.disconnects, "bus_reconnects": self.reconnects,
                "bus_last_error": self.last_error}


def _loop(tap: NodeTap, link: _Link, publisher: BusPublisher, stop: threading.Event,
          duration_s: float | None, out) -> None:
    deadline = None if duration_s is None else time.monotonic() + duration_s
    status_due = time.monotonic() + STATUS_PERIOD_S
    while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
        if link.up:
            try:
                tap.spin(SPIN_SLICE_S)
            except DriverError as exc:
                publisher.publish_all(tap.take() + tap.decoder.gap())
                link.lost(exc)
                _publish_status(tap, link, publisher)
        else:
            node = link.poll()
            if node is not None:
                tap.attach(node)
                print(f"{PROG}: bus reopened on {link.bus.describe()} (reconnect {link.reconnects})",
                      file=out, flush=True)
            else:
                link.wait(stop, SPIN_SLICE_S * 5)
        publisher.publish_all(tap.take())
        now = time.monotonic()
        if now >= status_due:
            _publish_status(tap, link, publisher)
            status_due = max(status_due + STATUS_PERIOD_S, now)


def _publish_status(tap: NodeTap, link: _Link, publisher: BusPublisher) -> dict[str, dict]:
    """Each vehicle's link status, with the live bus's connection counters, published; returned as JSON objects."""
    out = {}
    for vehicle in tap.decoder.vehicles:
        status = tap.status(vehicle)
        status = dataclasses.replace(status, counters={**status.counters, **link.status()})
        publisher.publish_link_status(status)
        out[vehicle] = status.to_dict()
    return out


def run(config: DriveConfig, mapping: Mapping, zconfig: zenoh.Config, stop: threading.Event | None = None, *,
        out=None, err=None) -> DriveSummary:
    """Drive until ``stop`` is set or ``config.duration_s`` has passed; flushes before returning.

    A bus failure during the run is not fatal: the bus is reopened (see the module docstring);
    ``err`` (default stderr) gets one line per failure, ``out`` one per reopening.

    Raises
    ------
    MappingError — a selector that is not a DroneCAN message field.
    ValueError, OSError, can.CanError — the bus cannot be opened.
    zenoh.ZError — the zenoh session cannot be opened (e.g. nothing listens at the endpoint).
    """
    stop = stop or threading.Event()
    out = out or sys.stdout
    err = err or sys.stderr
    decoder = CanLinkDecoder(build_streams(mapping))
    link = _Link(config.bus, open_node(config.bus, None, catch_handler_exceptions=False), err)
    try:
        tap = NodeTap(link.node, decoder)
        with open_session(zconfig) as session:
            publisher = BusPublisher(session, config.driver_id, bundle=config.bundle)
            try:
                _announce(config, mapping, zconfig, out)
                try:
                    _loop(tap, link, publisher, stop, config.duration_s, out)
                finally:
                    publisher.publish_all(tap.finish())
                    statuses = _publish_status(tap, link, publisher)
            finally:
                publisher.close()
    finally:
        link.close()
    return DriveSummary(publisher.batches, publisher.samples, statuses)


# --- command line ----------------------------------------------------------------------------

def _parser() -> argparse.ArgumentParser:
    p = CommandParser(prog=PROG, description="Passive DroneCAN listener on a python-can bus: actuator "
                                "ArrayCommand/Status, esc RawCommand/Status and debug KeyValue by mapping → "
                                "uniform sample batches on zenoh.")
    p.add_argument("--interface", required=True,
                   help="python-can interface: socketcan, socketcand, slcan, virtual, …")
    p.add_argument("--channel", required=True, help="CAN channel, e.g. vcan0, can0, /dev/ttyACM0")
    p.add_argument("--mapping", required=True, type=Path, help="mapping TOML with DroneCAN selectors")
    p.add_argument("--host", default="127.0.0.1", help="socketcand server, loopback only (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=SOCKETCAND_DEFAULT_PORT,
                   help=f"socketcand port (default {SOCKETCAND_DEFAULT_PORT})")
    p.add_argument("--driver-id", help="liveliness id (default can-<channel>)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: run until stopped)")
    add_publish_arguments(p)
    add_bus_arguments(p)
    return p


def config_from_args(args: argparse.Namespace) -> DriveConfig:
    """Validated run configuration (:class:`UsageError` naming the flag)."""
    if args.interface == "socketcand":
        host = loopback_host(args.host, "--host")
        if not 1 <= args.port <= 65535:
            raise UsageError(f"--port must be in 1..65535, got {args.port}")
    else:
        host = args.host
    if args.duration is not None and not args.duration >= 0:
        raise UsageError(f"--duration must be >= 0 seconds, got {args.duration}")
    try:
        driver_id = check_name(args.driver_id or default_driver_id(args.channel), "--driver-id")
    except DataShapeError as exc:
        raise UsageError(str(exc)) from None
    return DriveConfig(CanBusConfig(args.interface, args.channel, host, args.port), driver_id, args.duration,
                       args.bundle)


def _quiet_libraries() -> None:
    # python-can and dronecan log every malformed frame; the driver counts them instead.
    for name in ("can", "dronecan"):
        logging.getLogger(name).setLevel(logging.CRITICAL)


def _one_line(exc: BaseException) -> str:
    # python-can puts whole tracebacks into some messages.
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]


def main(argv: list[str] | None = None) -> int:
    _quiet_libraries()
    stop = threading.Event()
    try:
        args = _parser().parse_args(argv)
        config = config_from_args(args)
        mapping = load_mapping(args.mapping)
        zconfig = zenoh_config_from_args(args)
        with stop_on_signals(stop):
            summary = run(config, mapping, zconfig, stop)
    except (DataShapeError, UsageError, OSError, can.CanError, zenoh.ZError) as exc:
        return usage_failure(PROG, _one_line(exc))
    except DriverError as exc:
        return usage_failure(PROG, f"bus failure: {_one_line(exc)}")
    print(f"{PROG}: stopped; {summary.describe()}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
