"""``servoid sim canservo``: a DroneCAN servo node and the flight-controller loop that drives it.

Two DroneCAN nodes share one bus from this process:

- the **servo** (``--node-id``): on every ``uavcan.equipment.actuator.ArrayCommand`` entry for its
  ``--actuator-id`` it applies the (float16) ``command_value`` to the simulated plant and answers
  with ``uavcan.equipment.actuator.Status`` carrying the measured ``position``;
- the **flight controller** (``--fc-node-id``): the plant spec's controller closing the loop on
  that feedback; each tick it publishes the excitation as ``uavcan.protocol.debug.KeyValue``
  ``SID_R`` and then the ``ArrayCommand``. Both nodes publish ``NodeStatus``.

Timing of tick ``k`` on the bus::

    KeyValue SID_R = r(k)  →  ArrayCommand u(k)  →  Status y(k)        (FC, FC, servo)

with ``y(k) = C x(k) + D u(k) + v(k)``, ``x(k+1) = A x(k) + B u(k)`` and
``u(k) = controller(r(k) − y(k−1)) + η(k)`` (for ``excite == "r2"``: ``r(k) + controller(−y(k−1)) + η(k)``):
the controller sees the feedback one tick late, as over a real bus. A sample ``(r, u, y)`` is
complete when its ``Status`` arrives: record the latest ``SID_R`` and command at each ``Status``.
The loop runs in lock step (the flight controller waits for each ``Status``), so the data depend
only on the seed, never on scheduling; real-time pacing is the default, ``--fast`` drops it.

DroneCAN carries ``command_value`` and ``position`` as float16 and ``KeyValue.value`` as float32:
the servo applies exactly the quantised command it received, so recorded ``u`` is the plant input.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can
import dronecan
import numpy as np
import scipy.signal

from servoid.core.errors import UsageError
from servoid.core.signals import Signals
from servoid.edge.cli import CommandParser, parse_command, stop_on_signals, usage_failure
from servoid.edge.dronecan import CanBusConfig, open_node

from servoid.sim.plants.registry import PLANTS, plant
from servoid.sim.plants.specs import PlantSpec

ACTUATOR = dronecan.uavcan.equipment.actuator
KEY_VALUE = dronecan.uavcan.protocol.debug.KeyValue
NODE_STATUS = dronecan.uavcan.protocol.NodeStatus
EXCITATION_KEY = "SID_R"
COMMAND_TYPES = {"position": ACTUATOR.Command().COMMAND_TYPE_POSITION,
                 "unitless": ACTUATOR.Command().COMMAND_TYPE_UNITLESS}
_STATUS_UNKNOWN_POWER = 127
_FEEDBACK_SLICE_S = 0.05
_SERVO_SLICE_S = 0.02
_MAX_LAG_S = 0.25


@dataclass(frozen=True, slots=True)
class ServoConfig:
    """One ``servoid sim canservo`` run.

    Parameters
    ----------
    bus : where both nodes connect.
    actuator_id : DroneCAN actuator id of the servo (0..255).
    plant : name in :data:`servoid.sim.plants.registry.PLANTS` (SISO; excitation at ``r1`` or ``r2``).
    node_id, fc_node_id : DroneCAN node ids of the servo and the flight controller (1..127, distinct).
    rate_hz : loop rate; ``None`` = the plant's ``1/ts``. Another rate rebuilds the plant at ``ts = 1/rate``.
    duration_s : simulated seconds to run; ``None`` = until stopped.
    seed : seeds the excitation and both noises.
    command_type : ``"position"`` or ``"unitless"`` (the value is the controller output either way).
    fast : no real-time pacing.
    truth_path : write the true plant here (``servoid.model/1`` JSON).
    log_path : record the bus as the servo sees it (received and sent frames); ``.log`` = candump
        format, any other python-can logger suffix works too.
    feedback_timeout_s : how long the flight controller waits for a ``Status`` before going on.
    """

    bus: CanBusConfig
    actuator_id: int
    plant: str = "servo"
    node_id: int = 20
    fc_node_id: int = 10
    rate_hz: float | None = None
    duration_s: float | None = None
    seed: int = 0
    command_type: str = "position"
    fast: bool = False
    truth_path: Path | None = None
    log_path: Path | None = None
    feedback_timeout_s: float = 2.0


@dataclass(frozen=True, slots=True)
class ServoRunStats:
    """What one run did. ``bad_transfers`` counts malformed DroneCAN traffic seen (and ignored)."""

    ticks: int
    commands_applied: int
    statuses_received: int
    missed_feedback: int
    overruns: int
    bad_transfers: int
    frames_logged: int
    seconds: float

    def describe(self) -> str:
        return (f"ticks={self.ticks} commands_applied={self.commands_applied} "
                f"statuses_received={self.statuses_received} missed_feedback={self.missed_feedback} "
                f"overruns={self.overruns} bad_transfers={self.bad_transfers} "
                f"frames_logged={self.frames_logged} seconds={self.seconds:.2f}")


class ConfigError(UsageError):
    """A ``ServoConfig`` that cannot run (unknown plant, MIMO plant, unstable loop, bad ids)."""


# --- the simulated parts (pure numerics, stepped one sample at a time) -----------------------

class _FilteredNoise:
    """:func:`servoid.sim.plants.excitation.filtered_white_noise`, produced one sample at a time."""

    _BLOCK = 1024

    def __init__(self, rng: np.random.Generator, std: float, cutoff: float = 0.8, order: int = 4):
        self._rng, self._std = rng, std
        self._ba = scipy.signal.butter(order, cutoff) if cutoff < 1 else None
        self._zi = np.zeros(order) if self._ba is not None else None
        self._block = np.zeros(0)
        self._next = 0

    def __next__(self) -> float:
        if self._next >= len(self._block):
            w = self._rng.standard_normal(self._BLOCK) * self._std
            if self._ba is not None:
                w, self._zi = scipy.signal.lfilter(*self._ba, w, zi=self._zi)
            self._block, self._next = w, 0
        value = float(self._block[self._next])
        self._next += 1
        return value


class PlantState:
    """The servo's physics: ``y = C x + D u + v``, then ``x ← A x + B u``; ``v`` = AR(1) output noise."""

    def __init__(self, spec: PlantSpec, rng: np.random.Generator):
        self._m = spec.truth
        self._x = np.zeros(self._m.order)
        self._v = 0.0
        self._rng, self._std, self._pole = rng, spec.output_noise_std, spec.output_noise_pole

    def apply(self, u: float) -> float:
        """Apply command ``u`` for one sample; returns the measured output of that sample."""
        m = self._m
        self._v = self._pole * self._v + self._std * float(self._rng.standard_normal())
        y = float(m.c[0] @ self._x + m.d[0, 0] * u) + self._v
        self._x = m.a @ self._x + m.b[:, 0] * u
        return y


class LoopController:
    """The flight controller's arithmetic: excitation, the spec's controller, input noise."""

    def __init__(self, spec: PlantSpec, rng_excitation: np.random.Generator, rng_input: np.random.Generator):
        k = spec.controller
        self._a, self._b, self._c, self._d = k.a, k.b[:, 0], k.c[0], k.d[0, 0]
        self._xk = np.zeros(k.a.shape[0])
        self._r = _FilteredNoise(rng_excitation, spec.excitation_std)
        self._rng_input, self._input_std = rng_input, spec.input_noise_std
        self._on_command = spec.excite == "r2"

    def step(self, feedback: float) -> tuple[float, float]:
        """``(r, u)`` of this tick given the latest measured output."""
        r = next(self._r)
        e = -feedback if self._on_command else r - feedback
        u = float(self._c @ self._xk + self._d * e)
        self._xk = self._a @ self._xk + self._b * e
        u += self._input_std * float(self._rng_input.standard_normal())
        return r, (u + r if self._on_command else u)


def _generators(seed: int) -> tuple[np.random.Generator, ...]:
    """Independent streams for the excitation, the output noise and the input noise."""
    return tuple(np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))


def wire_float16(value: float) -> float:
    """``value`` as a DroneCAN float16 field carries it (dronecan's own conversion, saturating)."""
    return float(ACTUATOR.Command(command_value=value).command_value)


def wire_float32(value: float) -> float:
    """``value`` as ``KeyValue.value`` (float32) carries it."""
    return float(KEY_VALUE(value=value).value)


def expected_signals(spec: PlantSpec, n_samples: int, seed: int) -> Signals:
    """The ``(r, u, y)`` samples a run of ``spec`` with ``seed`` puts on the bus, computed without a bus.

    A lossless recording of a run (see :class:`LoopRecorder`) equals this exactly.
    """
    rng_r, rng_v, rng_eta = _generators(seed)
    servo, loop = PlantState(spec, rng_v), LoopController(spec, rng_r, rng_eta)
    out = np.zeros((n_samples, 3))
    y = 0.0
    for k in range(n_samples):
        r, u = loop.step(y)
        u = wire_float16(u)
        y = wire_float16(servo.apply(u))
        out[k] = wire_float32(r), u, y
    return Signals(r=out[:, :1], u=out[:, 1:2], y=out[:, 2:], ts=spec.ts)


def delayed_loop_radius(spec: PlantSpec) -> float:
    """Spectral radius of the loop with the controller fed ``y(k−1)`` (how this emulator closes it)."""
    p, k = spec.truth, spec.controller
    n, m = p.order, k.a.shape[0]
    # states [x_p, x_k, y(k-1)]; u = C_k x_k − D_k y(k−1) (exogenous inputs set to zero)
    u_x = np.hstack([np.zeros((1, n)), k.c, -k.d])
    y_x = np.hstack([p.c, np.zeros((1, m + 1))]) + p.d @ u_x
    a = np.vstack([np.hstack([p.a, np.zeros((n, m + 1))]) + p.b @ u_x,
                   np.hstack([np.zeros((m, n)), k.a, -k.b]),
                   y_x])
    return float(np.max(np.abs(np.linalg.eigvals(a))))


def resolve_plant(name: str, rate_hz: float | None) -> PlantSpec:
    """The plant spec at the requested rate, checked for what this emulator can run."""
    try:
        spec = plant(name)
        if rate_hz is not None and not math.isclose(rate_hz * spec.ts, 1.0, rel_tol=1e-9):
            spec = PLANTS[name](ts=1.0 / rate_hz)
    except KeyError as exc:
        raise ConfigError(str(exc.args[0])) from None
    except TypeError:
        raise ConfigError(f"plant {name!r} has a fixed sample period {spec.ts} s; omit --rate") from None
    if (spec.truth.n_u, spec.truth.n_y) != (1, 1):
        raise ConfigError(f"plant {name!r} has {spec.truth.n_u} inputs and {spec.truth.n_y} outputs; "
                          "the servo node emulates one actuator (SISO plants only)")
    if spec.excite not in ("r1", "r2"):
        raise ConfigError(f"plant {name!r} excites {spec.excite!r}; one SID_R key carries r1 or r2 only")
    radius = delayed_loop_radius(spec)
    if radius >= 1:
        raise ConfigError(f"the loop of plant {name!r} with one tick of feedback delay is unstable "
                          f"(spectral radius {radius:.3f})")
    return spec


# --- the two nodes --------------------------------------------------------------------------

class _HandlerFailure(Exception):
    """A bug or I/O failure in one of our own handlers (as opposed to bad traffic on the bus)."""


def _guarded(handler):
    def call(event):
        try:
            handler(event)
        except Exception as exc:
            raise _HandlerFailure(f"{handler.__qualname__}: {exc!r}") from exc
    return call


class _SpinCounter:
    def __init__(self):
        self.bad_transfers = 0

    def spin(self, node, timeout: float) -> None:
        """``node.spin`` that survives malformed transfers from other nodes (counted)."""
        try:
            node.spin(timeout)
        except _HandlerFailure:
            raise
        except Exception:
            self.bad_transfers += 1


class ServoNode:
    """The servo: applies commands, reports ``Status``; spins in its own thread."""

    def __init__(self, config: ServoConfig, spec: PlantSpec, rng: np.random.Generator, log: can.Listener | None):
        self._config = config
        self._plant = PlantState(spec, rng)
        self._node = open_node(config.bus, config.node_id, name="org.servoid.sim.servo",
                               catch_handler_exceptions=False)
        self._node.mode = NODE_STATUS().MODE_OPERATIONAL
        self._node.add_handler(ACTUATOR.ArrayCommand, _guarded(self._on_command))
        self._node.can_driver.set_filter_list([ACTUATOR.ArrayCommand.default_dtid])
        self._accepted = set(COMMAND_TYPES.values())
        self._spinner = _SpinCounter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="servoid-canservo-servo", daemon=True)
        self.commands_applied = 0
        self.frames_logged = 0
        self.failure: BaseException | None = None
        if log is not None:
            self._node.can_driver.add_io_hook(self._make_logger(log))

    @property
    def bad_transfers(self) -> int:
        return self._spinner.bad_transfers

    def _make_logger(self, log: can.Listener):
        # The servo's own thread sees its receptions and transmissions in causal order.
        channel = self._config.bus.channel

        def hook(direction, frame):
            log.on_message_received(can.Message(timestamp=frame.ts_real, arbitration_id=frame.id,
                                                is_extended_id=frame.extended, data=bytes(frame.data),
                                                channel=channel, is_rx=direction == "rx"))
            self.frames_logged += 1
        return hook

    def _on_command(self, event) -> None:
        for command in event.message.commands:
            if command.actuator_id == self._config.actuator_id and command.command_type in self._accepted:
                y = self._plant.apply(float(command.command_value))
                self._node.broadcast(ACTUATOR.Status(actuator_id=self._config.actuator_id, position=y,
                                                     force=math.nan, speed=math.nan,
                                                     power_rating_pct=_STATUS_UNKNOWN_POWER))
                self.commands_applied += 1

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._spinner.spin(self._node, _SERVO_SLICE_S)
        except BaseException as exc:
            self.failure = exc

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        self._node.close()


class FlightControllerNode:
    """The simulated flight controller: publishes ``SID_R`` and ``ArrayCommand``, reads ``Status``."""

    def __init__(self, config: ServoConfig, spec: PlantSpec, rng_excitation, rng_input):
        self._config = config
        self._loop = LoopController(spec, rng_excitation, rng_input)
        self._node = open_node(config.bus, config.fc_node_id, name="org.servoid.sim.flight_controller",
                               catch_handler_exceptions=False)
        self._node.mode = NODE_STATUS().MODE_OPERATIONAL
        self._node.add_handler(ACTUATOR.Status, _guarded(self._on_status))
        self._node.can_driver.set_filter_list([ACTUATOR.Status.default_dtid])
        self._command_type = COMMAND_TYPES[config.command_type]
        self._spinner = _SpinCounter()
        self.feedback = 0.0
        self.statuses_received = 0

    @property
    def bad_transfers(self) -> int:
        return self._spinner.bad_transfers

    def _on_status(self, event) -> None:
        if (event.transfer.source_node_id == self._config.node_id
                and event.message.actuator_id == self._config.actuator_id):
            self.feedback = float(event.message.position)
            self.statuses_received += 1

    def send_tick(self) -> None:
        """Publish this tick's excitation and command."""
        r, u = self._loop.step(self.feedback)
        self._node.broadcast(KEY_VALUE(key=EXCITATION_KEY, value=r))
        command = ACTUATOR.Command(actuator_id=self._config.actuator_id, command_type=self._command_type,
                                   command_value=u)
        self._node.broadcast(ACTUATOR.ArrayCommand(commands=[command]))

    def spin(self, timeout: float) -> None:
        """Handle traffic for ``timeout`` seconds."""
        self._spinner.spin(self._node, timeout)

    def spin_once(self, timeout: float) -> None:
        """Handle traffic as soon as some arrives (at most ``timeout`` seconds of waiting)."""
        self._node.can_driver.wait(timeout)
        self._spinner.spin(self._node, 0)

    def close(self) -> None:
        self._node.close()


class LoopRecorder:
    """Collects this emulator's samples from the bus: one ``(r, u, y)`` row per ``Status``.

    Attach to any node on the bus (a passive ``node_id=None`` node suffices). A row takes the
    latest ``SID_R`` and command seen before the servo's ``Status``, which is how the emulator
    orders a tick; rows before the first ``SID_R`` and command are skipped.
    """

    def __init__(self, node, actuator_id: int, servo_node_id: int | None = None):
        self._actuator, self._servo = actuator_id, servo_node_id
        self._r: float | None = None
        self._u: float | None = None
        self.rows: list[tuple[float, float, float]] = []
        self.times: list[float] = []
        self.node_status_sources: set[int] = set()
        node.add_handler(KEY_VALUE, self._on_key_value)
        node.add_handler(ACTUATOR.ArrayCommand, self._on_command)
        node.add_handler(ACTUATOR.Status, self._on_status)
        node.add_handler(NODE_STATUS, lambda e: self.node_status_sources.add(e.transfer.source_node_id))

    def _on_key_value(self, event) -> None:
        if bytes(event.message.key) == EXCITATION_KEY.encode():
            self._r = float(event.message.value)

    def _on_command(self, event) -> None:
        for command in event.message.commands:
            if command.actuator_id == self._actuator:
                self._u = float(command.command_value)

    def _on_status(self, event) -> None:
        if event.message.actuator_id != self._actuator:
            return
        if self._servo is not None and event.transfer.source_node_id != self._servo:
            return
        if self._r is not None and self._u is not None:
            self.rows.append((self._r, self._u, float(event.message.position)))
            self.times.append(event.transfer.ts_monotonic)

    def signals(self, ts: float) -> Signals:
        """The rows so far as :class:`~servoid.core.Signals` with sample period ``ts``."""
        a = np.asarray(self.rows, dtype=float).reshape(-1, 3)
        return Signals(r=a[:, :1], u=a[:, 1:2], y=a[:, 2:], ts=ts)


# --- the run --------------------------------------------------------------------------------

def _validate(config: ServoConfig) -> None:
    if not 0 <= config.actuator_id <= 255:
        raise ConfigError(f"--actuator-id must be in 0..255, got {config.actuator_id}")
    for flag, node_id in (("--node-id", config.node_id), ("--fc-node-id", config.fc_node_id)):
        if not 1 <= node_id <= 127:
            raise ConfigError(f"{flag} must be in 1..127, got {node_id}")
    if config.node_id == config.fc_node_id:
        raise ConfigError(f"--node-id and --fc-node-id must differ (both {config.node_id})")
    if config.command_type not in COMMAND_TYPES:
        raise ConfigError(f"--command-type must be one of {', '.join(COMMAND_TYPES)}")
    if config.rate_hz is not None and not (math.isfinite(config.rate_hz) and config.rate_hz > 0):
        raise ConfigError(f"--rate must be a positive number of Hz, got {config.rate_hz}")
    if config.duration_s is not None and not (math.isfinite(config.duration_s) and config.duration_s >= 0):
        raise ConfigError(f"--duration must be >= 0 seconds, got {config.duration_s}")


def _wait_for_feedback(fc: FlightControllerNode, servo: ServoNode, expected: int, timeout: float,
                       stop: threading.Event) -> bool:
    deadline = time.monotonic() + timeout
    while fc.statuses_received < expected:
        if servo.failure is not None:
            raise RuntimeError(f"servo node failed: {servo.failure}") from servo.failure
        if stop.is_set() or time.monotonic() > deadline:
            return False
        fc.spin_once(_FEEDBACK_SLICE_S)
    return True


def run(config: ServoConfig, stop: threading.Event | None = None, *, out=None) -> ServoRunStats:
    """Run both nodes until ``config.duration_s`` of simulated time has passed or ``stop`` is set.

    Raises
    ------
    ConfigError — the configuration cannot run.
    can.CanError, OSError — the bus cannot be opened.
    RuntimeError, dronecan.driver.common.DriverError — the bus failed during the run.
    """
    _validate(config)
    spec = resolve_plant(config.plant, config.rate_hz)
    stop = stop or threading.Event()
    out = out or sys.stdout
    ticks_total = None if config.duration_s is None else int(round(config.duration_s / spec.ts))
    rng_r, rng_v, rng_eta = _generators(config.seed)
    if config.truth_path is not None:
        config.truth_path.write_text(spec.truth.to_json(actuator=str(config.actuator_id)) + "\n")
    log = can.Logger(config.log_path) if config.log_path is not None else None
    servo = fc = None
    counts = _TickCounts()
    started = time.monotonic()
    try:
        servo = ServoNode(config, spec, rng_v, log)
        fc = FlightControllerNode(config, spec, rng_r, rng_eta)
        _announce(config, spec, ticks_total, out)
        servo.start()
        _run_ticks(config, spec.ts, fc, servo, ticks_total, stop, counts)
    finally:
        for part in (fc, servo):
            if part is not None:
                part.close()
        if log is not None:
            log.stop()
    return ServoRunStats(counts.ticks, servo.commands_applied, fc.statuses_received, counts.missed,
                         counts.overruns, servo.bad_transfers + fc.bad_transfers, servo.frames_logged,
                         time.monotonic() - started)


@dataclass
class _TickCounts:
    ticks: int = 0
    missed: int = 0
    overruns: int = 0


def _run_ticks(config: ServoConfig, ts: float, fc: FlightControllerNode, servo: ServoNode,
               ticks_total: int | None, stop: threading.Event, counts: _TickCounts) -> None:
    """The flight controller's clock: pace (unless fast), publish, wait for the servo's answer."""
    t0 = time.monotonic()
    while (ticks_total is None or counts.ticks < ticks_total) and not stop.is_set():
        if not config.fast:
            due = t0 + counts.ticks * ts
            lag = time.monotonic() - due
            if lag > _MAX_LAG_S:
                counts.overruns += 1
                t0 += lag
            while (wait := due - time.monotonic()) > 0 and not stop.is_set():
                fc.spin(min(wait, 0.05))
        fc.send_tick()
        counts.ticks += 1
        if not _wait_for_feedback(fc, servo, counts.ticks, config.feedback_timeout_s, stop) and not stop.is_set():
            counts.missed += 1


def _announce(config: ServoConfig, spec: PlantSpec, ticks_total: int | None, out) -> None:
    length = "until stopped" if ticks_total is None else f"{ticks_total} ticks"
    print(f"servoid sim canservo: servo node {config.node_id} (actuator {config.actuator_id}) and flight "
          f"controller node {config.fc_node_id} on {config.bus.describe()}; plant {spec.name}, "
          f"{1 / spec.ts:g} Hz, {'fast' if config.fast else 'real time'}, {length}, seed {config.seed}",
          file=out, flush=True)
    for what, path in (("truth", config.truth_path), ("bus log", config.log_path)):
        if path is not None:
            print(f"servoid sim canservo: writing {what} to {path}", file=out, flush=True)


# --- command line ---------------------------------------------------------------------------

PROG = "servoid sim canservo"


def _parser() -> argparse.ArgumentParser:
    p = CommandParser(prog=PROG,
                                description="DroneCAN servo node (actuator.Status feedback) and a simulated flight "
                                            "controller (ArrayCommand, KeyValue SID_R) closing its loop.")
    p.add_argument("--interface", required=True, help="python-can interface: virtual, socketcand, socketcan, …")
    p.add_argument("--channel", required=True, help="CAN channel, e.g. vcan0")
    p.add_argument("--host", default="127.0.0.1", help="socketcand server (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=29536, help="socketcand port (default 29536)")
    p.add_argument("--actuator-id", type=int, required=True, help="DroneCAN actuator id of the servo")
    p.add_argument("--plant", default="servo", help=f"plant: {', '.join(sorted(PLANTS))} (default servo)")
    p.add_argument("--node-id", type=int, default=20, help="servo node id (default 20)")
    p.add_argument("--fc-node-id", type=int, default=10, help="flight-controller node id (default 10)")
    p.add_argument("--rate", type=float, help="loop rate [Hz] (default: the plant's sample rate)")
    p.add_argument("--duration", type=float, help="simulated seconds to run (default: until SIGINT/SIGTERM)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--command-type", choices=sorted(COMMAND_TYPES), default="position",
                   help="ArrayCommand command_type (default position)")
    p.add_argument("--fast", action="store_true", help="run as fast as the bus allows instead of real time")
    p.add_argument("--truth", type=Path, help="write the true plant model (servoid.model/1 JSON)")
    p.add_argument("--log", type=Path, help="record the bus (.log = candump format)")
    return p


def config_from_args(args: argparse.Namespace) -> ServoConfig:
    return ServoConfig(bus=CanBusConfig(args.interface, args.channel, args.host, args.port),
                       actuator_id=args.actuator_id, plant=args.plant, node_id=args.node_id,
                       fc_node_id=args.fc_node_id, rate_hz=args.rate, duration_s=args.duration, seed=args.seed,
                       command_type=args.command_type, fast=args.fast, truth_path=args.truth, log_path=args.log)


def main(argv: list[str] | None = None) -> int:
    args = parse_command(_parser(), argv)
    if isinstance(args, int):
        return args
    stop = threading.Event()
    try:
        config = config_from_args(args)
        with stop_on_signals(stop):
            stats = run(config, stop)
    except (UsageError, OSError, can.CanError) as exc:
        return usage_failure(PROG, exc)
    except (RuntimeError, dronecan.driver.common.DriverError) as exc:
        print(f"{PROG}: bus failure: {exc}", file=sys.stderr)
        return 1
    print(f"servoid sim canservo: stopped; {stats.describe()}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
