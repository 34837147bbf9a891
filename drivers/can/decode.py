"""DroneCAN transfers → per-actuator uniform sample batches (no I/O: transfers in, batches out).

The CAN analogue of :mod:`servoid.drivers.mavlink.decode`. Selectors are resolved once against
dronecan's DSDL definitions, so an unknown type or field is a clear
:class:`~servoid.drivers.mapping.MappingError` naming the selector before any traffic is read::

    uavcan.equipment.actuator.Status[actuator_id=3].position          top-level filter and field
    uavcan.equipment.actuator.ArrayCommand[actuator_id=3].command_value  filter inside the ``commands`` entries
    uavcan.equipment.esc.Status[esc_index=0].rpm
    uavcan.equipment.esc.RawCommand.cmd[0]                             element of an array field
    uavcan.protocol.debug.KeyValue:SID_R                               ``value`` of the entry with that ``key``

Values are taken as dronecan decodes them (float16 fields exactly as quantised on the wire,
NaN/inf included; the aligner counts and drops non-finite values), then ``scale``/``offset``.

Sampling
--------
A loop tick goes out as ``KeyValue r(k)`` → ``ArrayCommand u(k)`` → ``Status y(k)``. A sample is
complete when the message of the **first ``y`` selector** arrives: it takes the latest value of
every channel at that moment (skipped until every channel has been seen once, and while some
channel's latest value is older than ``max_gap_s``).
Resampling on receive time instead would put the ~1 ms between a command and its Status across a
grid point now and then, shifting ``u`` against ``y`` by one sample.

DroneCAN carries no timestamps, and receive times jitter by a good fraction of a period, so a
:class:`SampleClock` places the completed samples on the absolute grid ``t_k = round(k·10⁶/rate_hz)`` µs
(the :class:`~servoid.core.align.Aligner`'s grid): consecutive samples are consecutive grid points,
the transfer id of the completing message counts the ones that went missing, and the receive time
(UNIX time live, the log's time on replay) only anchors a segment — its first sample goes to the
first grid point at or after its receive time — and breaks it: a silence longer than ``max_gap_s``
or than transfer ids can count, receive time running more than ``max_gap_s`` ahead of the sample
clock (a loop slower than ``rate_hz``), or the receive clock stepping back start a new segment.
Sample clocks running ahead of receive time are accepted (a replay or emulator faster than real
time). The aligner then sees exact grid points, so live, replayed and differently transported
copies of one run give the same samples; their stamps can differ by a whole period when the first
receive times straddle a grid point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import dronecan
import numpy as np
from dronecan.dsdl.parser import CompoundType, PrimitiveType, Type

from servoid.core.wire import ActuatorLinkStatus, LinkStatus, SampleBatch

from servoid.drivers.mapping import ActuatorMapping, Mapping, MappingError, Selector
from servoid.drivers.stream import AlignedOutput

#: DroneCAN transfer ids are 5 bits per (data type, source node).
TRANSFER_ID_MODULUS = 32
_NUMERIC_KINDS = (PrimitiveType.KIND_BOOLEAN, PrimitiveType.KIND_UNSIGNED_INT, PrimitiveType.KIND_SIGNED_INT,
                  PrimitiveType.KIND_FLOAT)


# --- selector resolution ---------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class CanChannel:
    """A DroneCAN selector checked against the DSDL: which message, filter, field and index.

    ``elements`` names the array of compound entries (``ArrayCommand.commands``) that holds the
    filter and the field, when they are not top-level; ``key`` is set for ``TYPE:NAME`` selectors.
    """

    selector: Selector
    type_name: str
    data_type_id: int
    field: str
    index: int | None = None
    key: bytes | None = None
    filter_field: str | None = None
    filter_value: int | None = None
    elements: str | None = None

    def value(self, payload) -> float | None:
        """The selected value of a decoded message, or ``None`` when it carries none for this selector."""
        if self.key is not None:
            if bytes(payload.key) != self.key:
                return None
            return self.selector.apply(float(payload.value))
        holder = self._holder(payload)
        if holder is None:
            return None
        raw = getattr(holder, self.field)
        if self.index is not None:
            if self.index >= len(raw):
                return None
            raw = raw[self.index]
        return self.selector.apply(float(raw))

    def _holder(self, payload):
        if self.filter_field is None:
            return payload
        if self.elements is None:
            return payload if getattr(payload, self.filter_field) == self.filter_value else None
        for entry in getattr(payload, self.elements):
            if getattr(entry, self.filter_field) == self.filter_value:
                return entry
        return None


def _fields(compound: CompoundType) -> dict[str, Type]:
    return {f.name: f.type for f in compound.fields if f.name}


def _is_numeric(t: Type) -> bool:
    return t.category == Type.CATEGORY_PRIMITIVE and t.kind in _NUMERIC_KINDS


def _integer_range(t: Type) -> tuple[int, int] | None:
    if t.category != Type.CATEGORY_PRIMITIVE or t.kind == PrimitiveType.KIND_FLOAT:
        return None
    if t.kind == PrimitiveType.KIND_SIGNED_INT:
        return -(1 << (t.bitlen - 1)), (1 << (t.bitlen - 1)) - 1
    return 0, (1 << t.bitlen) - 1


def message_type(selector: Selector, where: str) -> CompoundType:
    """The DSDL message type a DroneCAN selector names (MappingError for anything else)."""
    if not selector.is_dronecan:
        raise MappingError(f"{where}: {selector.text!r} is a MAVLink selector; the CAN driver reads DroneCAN "
                           "types such as uavcan.equipment.actuator.Status (use `servoid drive mavlink`)")
    dtype = dronecan.TYPENAMES.get(selector.message)
    if not isinstance(dtype, CompoundType) or dtype.kind != CompoundType.KIND_MESSAGE:
        kind = "a service, not a message" if isinstance(dtype, CompoundType) else "not a DroneCAN message type"
        raise MappingError(f"{where}: {selector.message!r} in selector {selector.text!r} is {kind} "
                           "known to dronecan")
    if dtype.default_dtid is None:
        raise MappingError(f"{where}: {selector.message} in selector {selector.text!r} has no default data "
                           "type id, so it never appears on a bus as itself")
    return dtype


def _resolve_keyed(selector: Selector, dtype: CompoundType, where: str) -> CanChannel:
    fields = _fields(dtype)
    key, value = fields.get("key"), fields.get("value")
    if (key is None or key.category != Type.CATEGORY_ARRAY or value is None or not _is_numeric(value)):
        raise MappingError(f"{where}: {dtype.full_name} has no key/value fields ({selector.text!r}); NAME "
                           "selectors work with uavcan.protocol.debug.KeyValue")
    name = selector.name.encode()
    if len(name) > key.max_size:
        raise MappingError(f"{where}: {selector.text!r}: key {selector.name!r} is longer than the "
                           f"{key.max_size} bytes {dtype.full_name}.key holds")
    return CanChannel(selector, dtype.full_name, dtype.default_dtid, "value", key=name)


def _filter_holder(selector: Selector, dtype: CompoundType, where: str) -> tuple[CompoundType, str | None, Type]:
    """Where ``[filter_field=…]`` lives: the message itself, or the entries of one of its arrays."""
    fields = _fields(dtype)
    name = selector.filter_field
    if name in fields:
        return dtype, None, fields[name]
    for array_name, t in fields.items():
        if (t.category == Type.CATEGORY_ARRAY and t.value_type.category == Type.CATEGORY_COMPOUND
                and name in _fields(t.value_type)):
            return t.value_type, array_name, _fields(t.value_type)[name]
    raise MappingError(f"{where}: {selector.text!r}: {dtype.full_name} has no field {name!r} to filter on "
                       f"(fields: {', '.join(fields)})")


def _check_filter(selector: Selector, filter_type: Type, where: str) -> None:
    span = _integer_range(filter_type)
    if span is None:
        raise MappingError(f"{where}: {selector.text!r}: {selector.filter_field} is not an integer field, "
                           "so it cannot select entries")
    if not span[0] <= selector.filter_value <= span[1]:
        raise MappingError(f"{where}: {selector.text!r}: {selector.filter_field}={selector.filter_value} is "
                           f"outside its range {span[0]}..{span[1]}")


def _check_field(selector: Selector, holder: CompoundType, where: str) -> None:
    fields = _fields(holder)
    t = fields.get(selector.field)
    if t is None:
        raise MappingError(f"{where}: {holder.full_name} has no field {selector.field!r} "
                           f"(selector {selector.text!r}; fields: {', '.join(fields)})")
    if t.category == Type.CATEGORY_ARRAY:
        if not _is_numeric(t.value_type):
            raise MappingError(f"{where}: {selector.text!r}: {selector.field} holds {t.value_type}, not numbers")
        if selector.index is None:
            raise MappingError(f"{where}: {selector.text!r}: field {selector.field} is an array; add [i]")
        if selector.index >= t.max_size:
            raise MappingError(f"{where}: {selector.text!r}: field {selector.field} has at most "
                               f"{t.max_size} elements")
    elif not _is_numeric(t):
        raise MappingError(f"{where}: {selector.text!r}: field {selector.field} is {t}, not a number")
    elif selector.index is not None:
        raise MappingError(f"{where}: {selector.text!r}: field {selector.field} is not an array")


def resolve(selector: Selector, where: str) -> CanChannel:
    """Check a DroneCAN selector against dronecan's DSDL types; errors name the selector."""
    dtype = message_type(selector, where)
    if selector.log_only:
        raise MappingError(f"{where}: {selector.text!r}: {selector.log_only}, not a DroneCAN field")
    if selector.name is not None:
        return _resolve_keyed(selector, dtype, where)
    holder, elements = dtype, None
    if selector.filter_field is not None:
        holder, elements, filter_type = _filter_holder(selector, dtype, where)
        _check_filter(selector, filter_type, where)
    _check_field(selector, holder, where)
    return CanChannel(selector, dtype.full_name, dtype.default_dtid, selector.field, selector.index,
                      filter_field=selector.filter_field, filter_value=selector.filter_value, elements=elements)


# --- the sample clock ------------------------------------------------------------------------

@dataclass(slots=True)
class ClockCounters:
    """``lost``: samples the transfer ids say never arrived; ``relocks``: segments broken by receive
    time; ``repeated``: a transfer id seen twice in a row; ``other_source``: completing messages
    from another node than the one the clock follows."""

    lost: int = 0
    relocks: int = 0
    repeated: int = 0
    other_source: int = 0


@dataclass(frozen=True, slots=True)
class Stamp:
    """Where one completed sample goes: grid time ``t_us`` (``None`` = drop it) and whether it starts a
    new segment on a new anchor."""

    t_us: int | None
    relocked: bool = False


class SampleClock:
    """Completed samples → grid times: counted by transfer id, anchored and checked by receive time.

    See the module docstring. ``stamp`` is called once per completed sample with its receive time
    [µs], the transfer id of the message that completed it and that message's source node.
    """

    def __init__(self, rate_hz: float, max_gap_s: float):
        self._period = 1e6 / rate_hz
        self._max_gap = max_gap_s * 1e6
        self._k: int | None = None
        self._rx_last = 0
        self._transfer_id = 0
        self._source: int | None = None
        self.counters = ClockCounters()

    def grid_time(self, k: int) -> int:
        """The aligner's grid point ``k`` [µs] (same rounding)."""
        return int(np.rint(np.float64(k) * self._period))

    def stamp(self, rx_us: int, transfer_id: int, source: int) -> Stamp:
        """The grid time of the sample completed at ``rx_us`` by transfer ``transfer_id`` from ``source``."""
        if self._k is None:
            return self._lock(rx_us, transfer_id, source, relocked=False)
        dt = rx_us - self._rx_last
        if source != self._source:
            if dt > self._max_gap:  # the followed node fell silent: follow this one
                return self._lock(rx_us, transfer_id, source, relocked=True)
            self.counters.other_source += 1
            return Stamp(None)
        steps = (transfer_id - self._transfer_id) % TRANSFER_ID_MODULUS
        if dt > self._max_gap or dt > (steps + TRANSFER_ID_MODULUS - 1) * self._period or dt < -self._max_gap:
            return self._lock(rx_us, transfer_id, source, relocked=True, steps=steps)
        if steps == 0:
            self.counters.repeated += 1
            return Stamp(None)
        k = self._k + steps
        if rx_us - self.grid_time(k) > self._max_gap:
            return self._lock(rx_us, transfer_id, source, relocked=True, steps=steps)
        self.counters.lost += steps - 1
        self._k, self._rx_last, self._transfer_id = k, rx_us, transfer_id
        return Stamp(self.grid_time(k))

    def _lock(self, rx_us: int, transfer_id: int, source: int, *, relocked: bool, steps: int = 1) -> Stamp:
        k = math.ceil(rx_us / self._period - 1e-9)
        if self._k is not None:
            # A stream's time never runs backwards, even after a sample clock that ran ahead.
            k = max(k, self._k + max(steps, 1))
        if relocked:
            self.counters.relocks += 1
        self._k, self._rx_last, self._transfer_id, self._source = k, rx_us, transfer_id, source
        return Stamp(self.grid_time(k), relocked)


# --- one actuator ----------------------------------------------------------------------------

@dataclass(slots=True)
class StreamCounters:
    """``transfers``: transfers that updated a channel; ``completed``: samples put on the grid;
    ``incomplete``: completions skipped because some channel had no value yet; ``stale``: skipped
    because some channel's latest value was older than ``max_gap_s``."""

    transfers: int = 0
    completed: int = 0
    incomplete: int = 0
    stale: int = 0


@dataclass
class CanActuatorStream:
    """One actuator: resolved channels, the latest value of each, the sample clock and its
    :class:`~servoid.drivers.stream.AlignedOutput`."""

    mapping: ActuatorMapping
    channels: tuple[CanChannel, ...]
    clock_channel: int
    clock: SampleClock
    output: AlignedOutput
    counters: StreamCounters = field(default_factory=StreamCounters)
    _latest: list = field(default_factory=list)
    _latest_rx: list = field(default_factory=list)
    _pending_t: list = field(default_factory=list)
    _pending_v: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self._latest = [None] * len(self.channels)
        self._latest_rx = [0] * len(self.channels)

    @classmethod
    def build(cls, mapping: ActuatorMapping, source: str) -> "CanActuatorStream":
        where = f"{source}: {mapping.vehicle}/{mapping.name}"
        for key in ("system_id", "component_id"):
            if getattr(mapping, key) is not None:
                raise MappingError(f"{where}: {key} filters MAVLink sources; DroneCAN selectors choose by type and "
                                   "[field=value] (e.g. [actuator_id=3])")
        channels = tuple(resolve(s, where) for s in mapping.selectors)
        return cls(mapping, channels, len(mapping.r) + len(mapping.u), SampleClock(mapping.rate_hz, mapping.max_gap_s),
                   AlignedOutput(mapping))

    @property
    def data_type_ids(self) -> frozenset[int]:
        return frozenset(ch.data_type_id for ch in self.channels)

    def on_transfer(self, data_type_id: int, payload, rx_us: int, transfer_id: int, source: int) -> list[SampleBatch]:
        """Offer one decoded message transfer; returns batches completed by a clock re-anchor."""
        completes = updated = False
        for k, ch in enumerate(self.channels):
            if ch.data_type_id != data_type_id:
                continue
            value = ch.value(payload)
            if value is None:
                continue
            self._latest[k], self._latest_rx[k] = value, rx_us
            updated = True
            completes |= k == self.clock_channel
        self.counters.transfers += updated
        if not completes:
            return []
        if any(v is None for v in self._latest):
            self.counters.incomplete += 1
            return []
        if rx_us - min(self._latest_rx) > self.mapping.max_gap_s * 1e6:
            # A channel that stopped updating is not held forever (as the aligner holds no value past max_gap_s).
            self.counters.stale += 1
            return []
        return self._complete(rx_us, transfer_id, source)

    def _complete(self, rx_us: int, transfer_id: int, source: int) -> list[SampleBatch]:
        stamp = self.clock.stamp(rx_us, transfer_id, source)
        out = self._reset() if stamp.relocked else []
        if stamp.t_us is not None:
            self._pending_t.append(stamp.t_us)
            self._pending_v.append(list(self._latest))
            self.counters.completed += 1
        return out

    def pull(self) -> list[SampleBatch]:
        """Batches of every grid point up to the latest sample.

        Samples reach the aligner in order and on grid points, so there is nothing to reorder: the
        aligner decides without its reorder window (``latency_s`` does not delay CAN samples), and
        a stream that falls silent has published all it had.
        """
        self._flush()
        return self.output.pull(final=True)

    def gap(self) -> list[SampleBatch]:
        """A break in the data (e.g. the bus went away): emit what is decidable, forget the latest
        channel values and make sure the next samples start a new segment, so no sample pairs
        values from both sides of the break."""
        self._latest = [None] * len(self.channels)
        self._latest_rx = [0] * len(self.channels)
        return self._reset()

    def _reset(self) -> list[SampleBatch]:
        self._flush()
        return self.output.reset()

    def _flush(self) -> None:
        if not self._pending_t:
            return
        values = np.asarray(self._pending_v, dtype=np.float64)
        for k in range(len(self.channels)):
            self.output.push(k, self._pending_t, values[:, k])
        self._pending_t, self._pending_v = [], []

    def status(self) -> ActuatorLinkStatus:
        """This actuator's part of the link status."""
        c, s = self.clock.counters, self.counters
        return self.output.link_status(transfers=s.transfers, completed=s.completed, incomplete=s.incomplete,
                                       stale=s.stale, lost=c.lost, relocks=c.relocks, repeated=c.repeated,
                                       other_source=c.other_source)


def build_streams(mapping: Mapping) -> list[CanActuatorStream]:
    """One :class:`CanActuatorStream` per mapped actuator (selectors checked, errors name them)."""
    return [CanActuatorStream.build(a, mapping.source) for a in mapping.actuators]


# --- the whole bus ---------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class FrameCounters:
    """What the frame source saw: frames received, error/remote frames dropped, receive errors,
    frames with 11-bit ids (not DroneCAN), unreadable log records."""

    frames: int = 0
    error_frames: int = 0
    bus_errors: int = 0
    standard_frames: int = 0
    log_errors: int = 0


def bad_traffic_kind(exc: BaseException) -> str:
    """A short name for why dronecan could not decode a transfer."""
    text = str(exc)
    if isinstance(exc, dronecan.transport.TransferError):
        if text.startswith("Unrecognised"):
            return "unknown_type"
        return "bad_crc" if text.startswith("CRC") else "bad_framing"
    if isinstance(exc, IndexError):
        return "empty_frame"
    return "bad_payload"


@dataclass(slots=True)
class BusCounters:
    transfers: int = 0
    bad_packets: dict[str, int] = field(default_factory=dict)


class CanLinkDecoder:
    """Every mapped actuator of one CAN bus and the bus-wide counters.

    The live driver and the log replay hand it the same decoded transfers, so the same traffic
    gives the same batches whichever way it arrives.
    """

    def __init__(self, streams: list[CanActuatorStream]):
        self.streams = list(streams)
        self.counters = BusCounters()
        self._by_type: dict[int, list[CanActuatorStream]] = {}
        for s in self.streams:
            for dtid in s.data_type_ids:
                self._by_type.setdefault(dtid, []).append(s)

    @property
    def data_type_ids(self) -> list[int]:
        """DroneCAN data type ids any stream reads (the driver's receive filter)."""
        return sorted(self._by_type)

    @property
    def vehicles(self) -> list[str]:
        return sorted({s.mapping.vehicle for s in self.streams})

    def on_transfer(self, transfer, rx_us: int) -> list[SampleBatch]:
        """One received dronecan transfer (message transfers only; services are not samples)."""
        if transfer.service_not_message:
            return []
        streams = self._by_type.get(transfer.data_type_id, ())
        if not streams:
            return []
        self.counters.transfers += 1
        out: list[SampleBatch] = []
        for s in streams:
            out += s.on_transfer(transfer.data_type_id, transfer.payload, rx_us, transfer.transfer_id,
                                 transfer.source_node_id)
        return out

    def on_bad(self, kind: str) -> None:
        self.counters.bad_packets[kind] = self.counters.bad_packets.get(kind, 0) + 1

    def pull(self) -> list[SampleBatch]:
        out: list[SampleBatch] = []
        for s in self.streams:
            out += s.pull()
        return out

    def finish(self) -> list[SampleBatch]:
        """End of data: every grid point that can still be decided."""
        return self.pull()

    def gap(self) -> list[SampleBatch]:
        """The bus went away: every stream emits what it has and starts a new segment afterwards."""
        out: list[SampleBatch] = []
        for s in self.streams:
            out += s.gap()
        return out

    def status(self, vehicle: str, frames: FrameCounters) -> LinkStatus:
        """Link status of ``vehicle``. Bus counters are bus-wide: one CAN bus carries every vehicle mapped on it."""
        streams = [s for s in self.streams if s.mapping.vehicle == vehicle]
        return LinkStatus(
            vehicle, "dronecan", frames.frames, dict(self.counters.bad_packets), 0,
            {s.mapping.name: s.status() for s in streams}, sum(s.output.resampled for s in streams),
            {"transfers": self.counters.transfers, "error_frames": frames.error_frames,
             "bus_errors": frames.bus_errors, "standard_frames": frames.standard_frames,
             "log_errors": frames.log_errors})
