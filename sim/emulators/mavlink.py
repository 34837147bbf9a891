"""``servoid sim mavlink``: a flight stack on 127.0.0.1 streaming a simulated loop over MAVLink 2.

The emulated vehicle runs one :class:`~servoid.sim.plants.flight.FlightPlant` loop sample by sample
(:mod:`.stepping`) and publishes, like a flight stack:

- ``HEARTBEAT`` (1 Hz) and ``SYSTEM_TIME`` (1 Hz) always;
- the loop signals at ``--rate`` (default: every loop sample), by profile:

  ========  ===================================================================================
  rate      ``ATTITUDE_TARGET`` body rates (r), ``ACTUATOR_CONTROL_TARGET.controls[0..2]`` (u, PX4
            group 0), ``ACTUATOR_OUTPUT_STATUS`` (quad-X motor outputs), ``ATTITUDE`` rates (y)
            and angles (integrated rates); channels 1–3 → roll, pitch, yaw
  named     ``NAMED_VALUE_FLOAT`` ``SID_R``, ``SID_U``, ``SID_Y`` (MIMO: ``SID_R1``, ``SID_R2``, …)
            and ``ACTUATOR_OUTPUT_STATUS`` (u)
  array     ``DEBUG_FLOAT_ARRAY`` ``SID`` with ``data = [r…, u…, y…]`` (µs timestamps, for fast or
            MIMO loops) and ``ACTUATOR_OUTPUT_STATUS`` (u)
  ========  ===================================================================================

Every timestamp (``time_boot_ms``, ``time_usec``) is the simulated vehicle clock; samples of one
loop tick share it. ``SYSTEM_TIME.time_unix_usec`` and tlog stamps are the host's UNIX time at start
plus vehicle time. Message rates: ``--rate`` for the loop signals, ``--stream NAME=HZ`` per
message (0 disables), and ``MAV_CMD_SET_MESSAGE_INTERVAL`` from the ground at run time.

``--dataflash FILE.bin`` also writes the flight as ArduPilot logs it onboard (:mod:`.dataflash`): FMT
records, a ``MSG``, ``PARM`` ``SCHED_LOOP_RATE``, then ``RATE`` at the loop-signal rate, stamped
``TimeUS`` on the same vehicle clock — ``RDes`` / ``R`` the reference and the measured rate, ``ROut``
the control, axes R, P, Y for channels 1–3 (in deg/s as ArduPilot logs rates, for the rate profile;
other profiles in the plant's own units). ``--dataflash-mapping`` writes the mapping that reads it.

Incoming traffic is read, never trusted: each datagram is parsed on its own; garbage, truncated
frames, bad CRCs and (with ``--signing-key``) unsigned or wrongly signed frames are counted and
dropped, and the counts are printed at exit.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import select
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TextIO

import numpy as np

from servoid.core.errors import DataShapeError, UsageError
from servoid.core.wire import check_name
from servoid.edge.cli import CommandParser, configure, stop_on_signals, usage_failure
from servoid.edge.mavlink import connect, mavlink, parse_signing_key
from servoid.edge.mavlink_frames import parse_datagram
from servoid.edge.net import UdpEndpoint, loopback_udp
from servoid.edge.tlog import tlog_record

from servoid.sim.emulators.dataflash import MSG, PARM, RATE, DataflashWriter
from servoid.sim.plants.flight import (EXCITATION_KINDS, ExcitationSpec, FlightPlant, Profile, flight_plant,
                            plant_names)
from servoid.sim.plants.stepping import LoopBlock

PROG = "servoid sim mavlink"
DEFAULT_PLANT = "quad-roll-rate"
PROFILES: tuple[str, ...] = ("rate", "named", "array")
#: Messages every profile sends, with their default rates [Hz].
HOUSEKEEPING_HZ = {"HEARTBEAT": 1.0, "SYSTEM_TIME": 1.0}
#: Loop-signal messages of each profile (sent at ``--rate``).
PROFILE_MESSAGES: dict[str, tuple[str, ...]] = {
    "rate": ("ATTITUDE_TARGET", "ACTUATOR_CONTROL_TARGET", "ACTUATOR_OUTPUT_STATUS", "ATTITUDE"),
    "named": ("NAMED_VALUE_FLOAT", "ACTUATOR_OUTPUT_STATUS"),
    "array": ("DEBUG_FLOAT_ARRAY", "ACTUATOR_OUTPUT_STATUS"),
}
_AXES = ("roll", "pitch", "yaw")
#: RATE columns of each axis (ArduPilot's rate-controller log): target, measured, output.
_RATE_COLUMNS = (("RDes", "R", "ROut"), ("PDes", "P", "POut"), ("YDes", "Y", "YOut"))
# PX4 quad-X motor order (front-right, rear-left, front-left, rear-right): roll/pitch/yaw signs.
_QUAD_X_MIX = np.array([[-1.0, 1.0, 1.0], [1.0, -1.0, 1.0], [1.0, 1.0, -1.0], [-1.0, -1.0, -1.0]]) * 0.5
_HOVER_THRUST = 0.5
#: Wall-clock granularity of pacing: a tick this close to its due time is sent without waiting.
_EARLY_S = 0.0005


# --- configuration ----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class EmulatorConfig:
    """Everything ``servoid sim mavlink`` needs; build it with :meth:`from_args`.

    speed : multiple of real time (1.0 = ``--realtime``); ``None`` = ``--fast``, no pacing at all.
    rate_hz : loop-signal message rate [Hz]; ``None`` = every loop sample.
    loop_rate_hz : re-discretise the plant and its controller at this rate; ``None`` = the plant's own.
    streams : per-message rate overrides ``(NAME, Hz)``; 0 disables a message.
    boot_time_s : vehicle uptime when the emulator starts (e.g. near 2³² ms to exercise wrapping).
    """

    out: UdpEndpoint
    plant: str = DEFAULT_PLANT
    duration_s: float | None = None
    rate_hz: float | None = None
    loop_rate_hz: float | None = None
    seed: int = 0
    signing_key: bytes | None = None
    tlog: Path | None = None
    truth: Path | None = None
    mapping: Path | None = None
    speed: float | None = 1.0
    profile: Profile | None = None
    excitation: ExcitationSpec | None = None
    streams: tuple[tuple[str, float], ...] = ()
    system_id: int = 1
    component_id: int = 1
    vehicle: str = "uav1"
    boot_time_s: float = 0.0
    dataflash: Path | None = None
    dataflash_mapping: Path | None = None

    @classmethod
    def from_args(cls, argv: list[str] | None) -> "EmulatorConfig":
        """Parse and validate the command line.

        Raises
        ------
        UsageError — one human-readable line naming the bad argument.
        """
        args = _parser().parse_args(argv)
        try:
            out = loopback_udp(args.out)
        except ValueError as exc:
            raise UsageError(f"--out {exc}") from None
        key = parse_signing_key(args.signing_key)
        for flag, value in (("--duration", args.duration), ("--rate", args.rate), ("--loop-rate", args.loop_rate),
                            ("--speed", args.speed), ("--amplitude", args.amplitude), ("--period", args.period)):
            if value is not None and not (math.isfinite(value) and value > 0):
                raise UsageError(f"{flag} must be a positive number, got {value:g}")
        if not (math.isfinite(args.boot_time) and 0 <= args.boot_time < 1e9):
            raise UsageError(f"--boot-time must be a non-negative number of seconds, got {args.boot_time:g}")
        for flag, value in (("--system-id", args.system_id), ("--component-id", args.component_id)):
            if not 1 <= value <= 255:
                raise UsageError(f"{flag} must be in 1..255, got {value}")
        if args.seed < 0:
            raise UsageError(f"--seed must be a non-negative integer, got {args.seed}")
        try:
            check_name(args.vehicle, "--vehicle")
        except DataShapeError as exc:
            raise UsageError(str(exc)) from None
        return cls(out=out, plant=args.plant, duration_s=args.duration, rate_hz=args.rate,
                   loop_rate_hz=args.loop_rate, seed=args.seed, signing_key=key, tlog=args.tlog,
                   truth=args.truth, mapping=args.mapping, speed=None if args.fast else args.speed or 1.0,
                   profile=args.profile, excitation=_excitation_from_args(args),
                   streams=tuple(_stream_rate(text) for text in args.stream), system_id=args.system_id,
                   component_id=args.component_id, vehicle=args.vehicle, boot_time_s=args.boot_time,
                   dataflash=args.dataflash, dataflash_mapping=args.dataflash_mapping)


def _parser() -> argparse.ArgumentParser:
    p = CommandParser(prog=PROG, description="MAVLink 2 flight-stack emulator over UDP on 127.0.0.1")
    p.add_argument("--out", default="udpout:127.0.0.1:14550",
                   help="mavutil connection string, udpout:127.0.0.1:PORT or udpin:127.0.0.1:PORT "
                        "(default %(default)s)")
    p.add_argument("--plant", default=DEFAULT_PLANT, help=f"one of {', '.join(plant_names())} (default %(default)s)")
    p.add_argument("--duration", type=float, help="vehicle seconds to run (default: until SIGINT/SIGTERM)")
    p.add_argument("--rate", type=float, help="loop-signal message rate [Hz] (default: the loop rate)")
    p.add_argument("--loop-rate", type=float, help="re-discretise plant and controller at this rate [Hz]")
    p.add_argument("--seed", type=int, default=0, help="noise and excitation seed (default 0)")
    p.add_argument("--signing-key", metavar="HEX", help="MAVLink 2 signing key, 64 hex digits (32 bytes)")
    p.add_argument("--tlog", type=Path, help="write a tlog of every message sent")
    p.add_argument("--truth", type=Path, help="write the true model (servoid.model/1 JSON)")
    p.add_argument("--mapping", type=Path, help="write a servoid mapping TOML for the loop signals")
    p.add_argument("--dataflash", type=Path, metavar="FILE.bin",
                   help="write an ArduPilot DataFlash log of the flight (RATE messages of the loop signals)")
    p.add_argument("--dataflash-mapping", type=Path, metavar="FILE.toml",
                   help="write a servoid mapping TOML reading the --dataflash log")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--realtime", dest="speed", action="store_const", const=1.0,
                      help="pace the vehicle clock at real time (default)")
    pace.add_argument("--fast", action="store_true", help="run as fast as possible (receivers may drop packets)")
    pace.add_argument("--speed", type=float, help="pace at this multiple of real time")
    p.add_argument("--profile", choices=PROFILES, help="message set for the loop signals (default: the plant's)")
    p.add_argument("--excitation", choices=EXCITATION_KINDS, help="excitation kind (default: the plant's)")
    p.add_argument("--amplitude", type=float, help="excitation amplitude (peak, or std for noise)")
    p.add_argument("--period", type=float, help="chirp sweep / square-wave / prbs period [s]")
    p.add_argument("--stream", action="append", default=[], metavar="NAME=HZ",
                   help="rate of one message, e.g. ATTITUDE=50 or SYSTEM_TIME=0 (repeatable)")
    p.add_argument("--system-id", type=int, default=1, help="MAVLink system id (default 1)")
    p.add_argument("--component-id", type=int, default=1, help="MAVLink component id (default 1)")
    p.add_argument("--vehicle", default="uav1", help="vehicle name in truth and mapping files (default uav1)")
    p.add_argument("--boot-time", type=float, default=0.0, help="vehicle uptime at start [s] (default 0)")
    return p


def _excitation_from_args(args) -> ExcitationSpec | None:
    if args.excitation is None and args.amplitude is None and args.period is None:
        return None
    try:
        base = flight_plant(args.plant).excitation
    except KeyError as exc:
        raise UsageError(f"--plant: {exc.args[0]}") from None
    kind = args.excitation or base.kind
    # Another kind keeps the plant's amplitude (its unit is the plant's) but not its timing.
    period = base.period_s if kind == base.kind else _DEFAULT_PERIOD_S[kind]
    try:
        return dataclasses.replace(base, kind=kind, amplitude=args.amplitude or base.amplitude,
                                   period_s=args.period or period)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


_DEFAULT_PERIOD_S = {"chirp": 20.0, "square": 1.0, "noise": 20.0, "prbs": 20.0}


def _stream_rate(text: str) -> tuple[str, float]:
    name, sep, hz = text.partition("=")
    try:
        rate = float(hz)
    except ValueError:
        rate = -1.0
    if not sep or not name or not (math.isfinite(rate) and rate >= 0):
        raise UsageError(f"--stream expects NAME=HZ with HZ >= 0, got {text!r}")
    return name.upper(), rate


# --- report -----------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class EmulatorReport:
    """What an emulator run did: ticks simulated, messages sent by type, traffic received.

    ``bad`` counts dropped incoming data by kind (``bad_prefix``, ``bad_crc``, ``bad_signature``,
    ``bad_length``, ``truncated``, ``socket_error``, ``other``); ``received`` counts good messages.
    """

    ticks: int
    vehicle_s: float
    wall_s: float
    sent: dict[str, int]
    received: dict[str, int]
    bad: dict[str, int]

    def to_json(self) -> str:
        return json.dumps({"ticks": self.ticks, "vehicle_s": round(self.vehicle_s, 6),
                           "wall_s": round(self.wall_s, 3), "sent": self.sent, "received": self.received,
                           "bad": self.bad}, sort_keys=True)


# --- streams ----------------------------------------------------------------------------------------


@dataclass(slots=True)
class _Stream:
    """One message's schedule on the vehicle clock; ``interval_us`` None = disabled."""

    interval_us: int | None
    default_us: int | None
    next_due_us: int = 0

    def due(self, t_us: int) -> bool:
        if self.interval_us is None or t_us < self.next_due_us:
            return False
        self.next_due_us += self.interval_us
        if self.next_due_us <= t_us:  # rate above the loop rate, or re-enabled late
            self.next_due_us = t_us + self.interval_us
        return True


def _interval_us(rate_hz: float) -> int | None:
    return None if rate_hz <= 0 else max(1, int(round(1e6 / rate_hz)))


# --- the emulator -----------------------------------------------------------------------------------


class FlightStackEmulator:
    """A simulated vehicle publishing its loop over one MAVLink connection.

    Use as a context manager; :meth:`run` until ``should_stop()`` or the configured duration.
    """

    def __init__(self, config: EmulatorConfig, *, log: TextIO | None = None) -> None:
        self.config = config
        self._log = log if log is not None else sys.stdout
        try:
            self.plant: FlightPlant = flight_plant(config.plant, None if config.loop_rate_hz is None
                                                   else 1.0 / config.loop_rate_hz)
        except KeyError as exc:
            raise UsageError(f"--plant: {exc.args[0]}") from None
        self.profile: str = config.profile or self.plant.profile
        truth = self.plant.spec.truth
        if self.profile == "rate" and (truth.n_y > 3 or truth.n_u > 3):
            raise UsageError(f"--profile rate carries at most 3 axes; plant {config.plant!r} has "
                             f"{truth.n_u} inputs and {truth.n_y} outputs")
        self.ts = self.plant.ts
        self.ts_us = self.ts * 1e6
        self.streams = self._streams()
        self.boot_us = int(round(config.boot_time_s * 1e6))
        self._loop = self.plant.loop(np.random.default_rng(config.seed), config.excitation)
        self._r_offset = {"r1": self.plant.y_offset, "r2": self.plant.u_offset}.get(
            self.plant.spec.excite, np.concatenate([self.plant.y_offset, self.plant.u_offset]))
        self._angles = np.zeros(3)
        self.sent: dict[str, int] = {}
        self.received: dict[str, int] = {}
        self.bad: dict[str, int] = {}
        self.unix0_us = time.time_ns() // 1000
        self._t_us = self.boot_us
        self._rate_stream = _Stream(self.streams[PROFILE_MESSAGES[self.profile][0]].default_us,
                                    self.streams[PROFILE_MESSAGES[self.profile][0]].default_us)
        self._rate_unit = 180.0 / math.pi if self.profile == "rate" else 1.0  # ArduPilot logs rates in deg/s
        self._check_dataflash_axes()
        self._tlog = self._dataflash = None
        try:
            self._tlog = None if config.tlog is None else open(config.tlog, "wb")
            self._dataflash = None if config.dataflash is None else self._open_dataflash(config.dataflash)
            self.conn = connect(config.out.device, source_system=config.system_id,
                                source_component=config.component_id)
        except OSError:
            self.close()
            raise
        if config.signing_key is not None:
            # No allow-unsigned callback: unsigned incoming frames are rejected, as a signed FC does.
            self.conn.setup_signing(config.signing_key, sign_outgoing=True, link_id=0)
        self.conn.mav.set_send_callback(self._on_sent)

    # lifecycle
    def __enter__(self) -> "FlightStackEmulator":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
        if self._dataflash is not None:
            self._dataflash.close()
            self._dataflash = None
        conn, self.conn = getattr(self, "conn", None), None
        if conn is not None:
            conn.close()

    # configuration-derived
    def _streams(self) -> dict[str, _Stream]:
        loop_rate = 1.0 / self.ts
        signal_rate = self.config.rate_hz or loop_rate
        if signal_rate > loop_rate * (1 + 1e-9):
            raise UsageError(f"--rate {signal_rate:g} Hz exceeds the loop rate {loop_rate:g} Hz")
        rates = dict(HOUSEKEEPING_HZ)
        rates.update({name: signal_rate for name in PROFILE_MESSAGES[self.profile]})
        streams = {name: _Stream(_interval_us(hz), _interval_us(hz)) for name, hz in rates.items()}
        for name, hz in self.config.streams:
            if name not in streams:
                raise UsageError(f"--stream {name}: profile {self.profile!r} sends {', '.join(streams)}")
            if hz > loop_rate * (1 + 1e-9):
                raise UsageError(f"--stream {name}={hz:g} exceeds the loop rate {loop_rate:g} Hz")
            streams[name].interval_us = _interval_us(hz)
        return streams

    def describe(self) -> list[str]:
        """Human-readable start-up lines: where it sends and what it writes."""
        c, p = self.config, self.plant
        exc = c.excitation or p.excitation
        pace = "as fast as possible" if c.speed is None else "real time" if c.speed == 1 else f"{c.speed:g}x real time"
        rates = ", ".join(f"{n} {1e6 / s.interval_us:g} Hz" for n, s in self.streams.items() if s.interval_us)
        lines = [
            f"{PROG}: plant {p.name} ({p.spec.description}), loop {1 / self.ts:g} Hz, "
            f"{'nonlinear' if p.nonlinear else 'linear'}, excitation {exc.kind} {exc.amplitude:g} at {p.spec.excite}",
            f"{PROG}: sending MAVLink 2 ({'signed' if c.signing_key else 'unsigned'}) to {c.out.device} as "
            f"system {c.system_id} component {c.component_id}, profile {self.profile}, {pace}, "
            f"{'for %g s' % c.duration_s if c.duration_s else 'until SIGINT/SIGTERM'}",
            f"{PROG}: streams {rates}",
        ]
        for what, path in (("tlog", c.tlog), ("truth model", c.truth), ("mapping", c.mapping),
                           ("DataFlash log", c.dataflash), ("DataFlash mapping", c.dataflash_mapping)):
            if path is not None:
                lines.append(f"{PROG}: writing {what} {path}")
        return lines

    def write_side_files(self) -> None:
        """Truth JSON and mapping TOML, if asked for."""
        c = self.config
        if c.truth is not None:
            c.truth.write_text(self.plant.spec.truth.to_json(vehicle=c.vehicle, actuator=self.plant.actuator,
                                                             plant=self.plant.name) + "\n")
        if c.mapping is not None:
            c.mapping.write_text(self.mapping_toml())
        if c.dataflash_mapping is not None:
            c.dataflash_mapping.write_text(self.dataflash_mapping_toml())

    def mapping_toml(self) -> str:
        """A servoid mapping file (docs/contracts.md) that reads this emulator's loop signals back."""
        r, u, y = self.selectors()
        rate = 1e6 / (self.streams[PROFILE_MESSAGES[self.profile][0]].interval_us or self.ts_us)
        quote = lambda names: "[" + ", ".join(f'"{n}"' for n in names) + "]"  # noqa: E731
        return (f"# written by {PROG} --plant {self.plant.name} --profile {self.profile}\n"
                f"[[actuator]]\nvehicle = \"{self.config.vehicle}\"\nname = \"{self.plant.actuator}\"\n"
                f"rate_hz = {rate:g}\nsystem_id = {self.config.system_id}\n"
                f"component_id = {self.config.component_id}\nr = {quote(r)}\nu = {quote(u)}\ny = {quote(y)}\n")

    def dataflash_mapping_toml(self) -> str:
        """A servoid mapping file reading the loop signals back from the ``--dataflash`` log (RATE)."""
        n = self.plant.spec.truth.n_u
        rate = 1e6 / (self._rate_stream.interval_us or self.ts_us)
        scale = 1.0 / self._rate_unit

        def entries(slot: int, scaled: bool) -> str:
            sels = [f"RATE.{_RATE_COLUMNS[i][slot]}" for i in range(n)]
            return "[" + ", ".join(f'{{ sel = "{x}", scale = {scale!r} }}' if scaled and scale != 1.0 else f'"{x}"'
                                   for x in sels) + "]"

        return (f"# written by {PROG} --plant {self.plant.name} --dataflash (RATE: deg/s for rates, scaled back)\n"
                f"[[actuator]]\nvehicle = \"{self.config.vehicle}\"\nname = \"{self.plant.actuator}\"\n"
                f"rate_hz = {rate:g}\nr = {entries(0, True)}\nu = {entries(2, False)}\ny = {entries(1, True)}\n")

    def selectors(self) -> tuple[list[str], list[str], list[str]]:
        """Mapping selectors of ``r``, ``u`` and ``y`` for the active profile."""
        n_r, n_u, n_y = len(self._r_offset), self.plant.spec.truth.n_u, self.plant.spec.truth.n_y
        if self.profile == "rate":
            return ([f"ATTITUDE_TARGET.body_{a}_rate" for a in _AXES[:n_r]],
                    [f"ACTUATOR_CONTROL_TARGET.controls[{i}]" for i in range(n_u)],
                    [f"ATTITUDE.{a}speed" for a in _AXES[:n_y]])
        if self.profile == "named":
            names = lambda s, n: [f"NAMED_VALUE_FLOAT:{_sid_name(s, i, n)}" for i in range(n)]  # noqa: E731
            return names("R", n_r), names("U", n_u), names("Y", n_y)
        return ([f"DEBUG_FLOAT_ARRAY.data[{i}]" for i in range(n_r)],
                [f"DEBUG_FLOAT_ARRAY.data[{n_r + i}]" for i in range(n_u)],
                [f"DEBUG_FLOAT_ARRAY.data[{n_r + n_u + i}]" for i in range(n_y)])

    # running
    def run(self, should_stop: Callable[[], bool] = lambda: False) -> EmulatorReport:
        """Simulate and publish until ``should_stop()`` or ``duration_s`` of vehicle time."""
        c = self.config
        total = None if c.duration_s is None else int(round(c.duration_s / self.ts))
        block = max(1, int(round(0.02 / self.ts)))
        poll_every = max(1, int(round(0.002 / self.ts)))
        start = time.monotonic()
        k = 0
        while not should_stop() and (total is None or k < total):
            data = self._loop.take(block if total is None else min(block, total - k))
            for i in range(len(data.u)):
                if c.speed is not None and not self._wait_until(start + k * self.ts / c.speed, should_stop):
                    break
                self._publish(k, data, i)
                k += 1
                if k % poll_every == 0:
                    self.poll_incoming()
            else:
                continue
            break
        self.poll_incoming()
        return EmulatorReport(k, k * self.ts, time.monotonic() - start, dict(self.sent), dict(self.received),
                              dict(self.bad))

    def _wait_until(self, due: float, should_stop: Callable[[], bool]) -> bool:
        """Sleep until ``due`` (monotonic) while serving incoming traffic; False if told to stop."""
        sock = self.conn.port
        while True:
            if should_stop():
                return False
            remaining = due - time.monotonic()
            if remaining <= _EARLY_S:
                return True
            readable, _, _ = select.select([sock], [], [], min(remaining, 0.05))
            if readable:
                self.poll_incoming()

    def _publish(self, k: int, data: LoopBlock, i: int) -> None:
        t_us = self.boot_us + int(round(k * self.ts_us))
        self._t_us = t_us
        r = data.r[i] + self._r_offset
        u = data.u[i] + self.plant.u_offset
        y = data.y[i] + self.plant.y_offset
        mav = self.conn.mav
        ms = (t_us // 1000) & 0xFFFFFFFF
        if self.profile == "rate":
            self._angles[:len(y)] = _wrap_angle(self._angles[:len(y)] + data.y[i] * self.ts)
        for name, stream in self.streams.items():
            if stream.due(t_us):
                self._send(mav, name, t_us, ms, r, u, y)
        if self._dataflash is not None and self._rate_stream.due(t_us):
            self._log_rate(t_us, r, u, y)

    # the DataFlash log
    def _check_dataflash_axes(self) -> None:
        if self.config.dataflash is None:
            return
        truth = self.plant.spec.truth
        if not len(self._r_offset) == truth.n_u == truth.n_y <= 3:
            raise UsageError(f"--dataflash logs RATE (one target, rate and output per axis, at most 3 axes); plant "
                             f"{self.plant.name!r} has {len(self._r_offset)} references, {truth.n_u} inputs and "
                             f"{truth.n_y} outputs")

    def _open_dataflash(self, path: Path) -> DataflashWriter:
        writer = DataflashWriter(open(path, "wb"), (PARM, MSG, RATE))
        writer.write(MSG, self.boot_us, f"servoid sim mavlink: plant {self.plant.name}")
        writer.write(PARM, self.boot_us, "SCHED_LOOP_RATE", float(round(1.0 / self.ts)))
        return writer

    def _log_rate(self, t_us: int, r, u, y) -> None:
        columns = [0.0] * 12
        for axis in range(len(u)):
            columns[3 * axis:3 * axis + 3] = (float(r[axis]) * self._rate_unit, float(y[axis]) * self._rate_unit,
                                              float(u[axis]))
        self._dataflash.write(RATE, t_us, *columns)

    def _send(self, mav, name: str, t_us: int, ms: int, r, u, y) -> None:
        if name == "HEARTBEAT":
            mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR if self.profile == "rate" else mavlink.MAV_TYPE_GENERIC,
                               mavlink.MAV_AUTOPILOT_PX4,
                               mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
                               0, mavlink.MAV_STATE_ACTIVE)
        elif name == "SYSTEM_TIME":
            mav.system_time_send(self.unix0_us + t_us - self.boot_us, ms)
        elif name == "ATTITUDE_TARGET":
            rates = _pad(r, 3)
            mav.attitude_target_send(ms, mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE, [1.0, 0.0, 0.0, 0.0],
                                     rates[0], rates[1], rates[2], _HOVER_THRUST)
        elif name == "ACTUATOR_CONTROL_TARGET":
            controls = _pad(u, 8)
            controls[3] = _HOVER_THRUST
            mav.actuator_control_target_send(t_us, 0, controls)
        elif name == "ACTUATOR_OUTPUT_STATUS":
            if self.profile == "rate":
                outputs = _HOVER_THRUST + _QUAD_X_MIX @ _pad(u, 3)
            else:
                outputs = np.asarray(u, dtype=float)
            mav.actuator_output_status_send(t_us, (1 << len(outputs)) - 1, _pad(outputs, 32))
        elif name == "ATTITUDE":
            rates = _pad(y, 3)
            mav.attitude_send(ms, *self._angles.tolist(), rates[0], rates[1], rates[2])
        elif name == "NAMED_VALUE_FLOAT":
            for letter, values in (("R", r), ("U", u), ("Y", y)):
                for j, value in enumerate(values):
                    mav.named_value_float_send(ms, _sid_name(letter, j, len(values)).encode(), float(value))
        elif name == "DEBUG_FLOAT_ARRAY":
            mav.debug_float_array_send(t_us, b"SID", 0, _pad(np.concatenate([r, u, y]), 58))

    def _on_sent(self, msg) -> None:
        kind = msg.get_type()
        self.sent[kind] = self.sent.get(kind, 0) + 1
        if self._tlog is not None:
            self._tlog.write(tlog_record(self.unix0_us + self._t_us - self.boot_us, msg.get_msgbuf()))

    # receiving
    def poll_incoming(self, max_datagrams: int = 256) -> None:
        """Read and count what arrived; answer ``SET_MESSAGE_INTERVAL``. Never raises on bad input."""
        for _ in range(max_datagrams):
            try:
                data = self.conn.recv()
            except OSError:
                self._count(self.bad, "socket_error")
                continue
            if not data:
                return
            parsed = parse_datagram(self.conn.mav, data)
            for kind in parsed.bad:
                self._count(self.bad, kind)
            for msg in parsed.messages:
                self._count(self.received, msg.get_type())
                if msg.get_type() == "COMMAND_LONG":
                    self._on_command(msg)

    @staticmethod
    def _count(counter: dict[str, int], key: str) -> None:
        counter[key] = counter.get(key, 0) + 1

    def _on_command(self, cmd) -> None:
        c = self.config
        if cmd.target_system not in (0, c.system_id) or cmd.target_component not in (0, c.component_id):
            return
        if cmd.command != mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        else:
            result = self._set_interval(int(cmd.param1), cmd.param2)
        self.conn.mav.command_ack_send(cmd.command, result, 0, 0, cmd.get_srcSystem(), cmd.get_srcComponent())

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        cls = mavlink.mavlink_map.get(msg_id)
        stream = self.streams.get(cls.msgname) if cls is not None else None
        if stream is None or not math.isfinite(interval_us):
            return mavlink.MAV_RESULT_DENIED
        if interval_us < 0:
            stream.interval_us = None
        else:
            stream.interval_us = stream.default_us if interval_us == 0 else max(1, int(interval_us))
            stream.next_due_us = self._t_us
        return mavlink.MAV_RESULT_ACCEPTED


def _pad(values, n: int) -> list[float]:
    out = [0.0] * n
    flat = np.asarray(values, dtype=float).reshape(-1)[:n]
    out[:len(flat)] = flat.tolist()
    return out


def _wrap_angle(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _sid_name(letter: str, index: int, count: int) -> str:
    return f"SID_{letter}" if count == 1 else f"SID_{letter}{index + 1}"


# --- entry points -----------------------------------------------------------------------------------


def run_emulator(config: EmulatorConfig, *, stop: threading.Event | None = None,
                 log: TextIO | None = None) -> EmulatorReport:
    """Run one emulator (in-process API of ``servoid sim mavlink``); ``stop`` ends it early."""
    log = log if log is not None else sys.stdout
    with FlightStackEmulator(config, log=log) as emulator:
        for line in emulator.describe():
            print(line, file=log, flush=True)
        emulator.write_side_files()
        report = emulator.run(stop.is_set if stop is not None else (lambda: False))
    _print_report(report, log)
    return report


def _print_report(report: EmulatorReport, log: TextIO) -> None:
    sent = sum(report.sent.values())
    print(f"{PROG}: stopped after {report.vehicle_s:.3f} s vehicle time ({report.ticks} ticks, "
          f"{report.wall_s:.2f} s wall): sent {sent} messages, received {sum(report.received.values())}, "
          f"dropped {sum(report.bad.values())} bad", file=log, flush=True)
    print(f"{PROG}: summary {report.to_json()}", file=log, flush=True)


def main(argv: list[str] | None = None) -> int:
    """``servoid sim mavlink`` — exit 0 on completion or SIGINT/SIGTERM, 2 on bad arguments."""
    config = configure(PROG, EmulatorConfig.from_args, argv)
    if isinstance(config, int):
        return config
    stop = threading.Event()
    try:
        with stop_on_signals(stop):
            run_emulator(config, stop=stop)
    except (UsageError, OSError) as exc:  # OSError: an output file or the UDP port cannot be opened
        return usage_failure(PROG, exc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
