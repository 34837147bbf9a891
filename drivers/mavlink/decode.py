"""MAVLink messages → per-actuator uniform sample batches (no I/O: messages in, batches out).

Selectors are resolved once against the dialect, so an unknown message or field is a clear
:class:`~servoid.drivers.mapping.MappingError` naming the selector before any traffic is read.

Clocks: a channel is stamped with its message's own ``time_usec`` / ``time_boot_ms`` when the
message has one (uint32 stamps unwrapped; a backward step of more than
:data:`REORDER_TOLERANCE_US`, on a 32- or 64-bit clock, is a reboot and starts a new segment), else
with the receive (or tlog) time. An actuator whose selectors do not *all* carry a vehicle clock uses
receive time for every channel, so its channels are always on one clock.

Samples are buffered per channel and handed to the :class:`~servoid.core.align.Aligner` in bulk
before every ``pull``/``gap``/reset: the result is the same as pushing them one by one (the aligner
only decides grid points at ``pull``), at a fraction of the cost per message.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from servoid.core.align import Unwrapper
from servoid.core.wire import ActuatorLinkStatus, SampleBatch
from servoid.edge.mavlink import mavlink

from servoid.drivers.mapping import ActuatorMapping, Mapping, MappingError, Selector
from servoid.drivers.stream import AlignedOutput

#: Backward steps of a vehicle clock up to this many µs are reordering, not a reboot.
REORDER_TOLERANCE_US = 1_000_000


@dataclass(frozen=True, slots=True)
class ResolvedSelector:
    """A selector checked against the dialect: which message, field, array index and clock."""

    selector: Selector
    msg_type: str
    field: str
    index: int | None
    clock_field: str | None  # "time_usec" | "time_boot_ms" | None
    clock_bits: int  # 32 or 64

    def value(self, msg) -> float | None:
        if self.selector.name is not None:
            name = getattr(msg, "name", "")
            name = name.decode(errors="replace") if isinstance(name, bytes) else str(name)
            if name.rstrip("\x00") != self.selector.name:
                return None
        raw = getattr(msg, self.field, None)
        if self.index is not None:
            try:
                raw = raw[self.index]
            except (IndexError, TypeError):
                return None
        try:
            return self.selector.apply(float(raw))
        except (TypeError, ValueError):
            return None


def _message_class(name: str):
    cls = getattr(mavlink, f"MAVLink_{name.lower()}_message", None)
    return cls if cls is not None and getattr(cls, "msgname", None) == name else None


def resolve(selector: Selector, where: str) -> ResolvedSelector:
    """Check a MAVLink selector against the dialect."""
    if selector.is_dronecan:
        raise MappingError(f"{where}: {selector.text!r} is a DroneCAN selector; the MAVLink driver reads "
                           "MAVLink messages (use `servoid drive can`)")
    if selector.log_only:
        raise MappingError(f"{where}: {selector.text!r}: {selector.log_only}, not a MAVLink field")
    cls = _message_class(selector.message)
    if cls is None:
        raise MappingError(f"{where}: unknown MAVLink message {selector.message!r} in selector {selector.text!r}")
    if selector.name is not None:
        if "name" not in cls.fieldnames or "value" not in cls.fieldnames:
            raise MappingError(f"{where}: {selector.message} has no name/value fields ({selector.text!r}); "
                               "NAME selectors work with NAMED_VALUE_FLOAT / NAMED_VALUE_INT")
        fieldname, index = "value", None
    else:
        fieldname, index = selector.field, selector.index
        if fieldname not in cls.fieldnames:
            raise MappingError(f"{where}: message {selector.message} has no field {fieldname!r} "
                               f"(selector {selector.text!r}; fields: {', '.join(cls.fieldnames)})")
        length = dict(zip(cls.ordered_fieldnames, cls.array_lengths)).get(fieldname, 0)
        if index is not None and not 0 <= index < max(length, 0):
            raise MappingError(f"{where}: {selector.text!r}: field {fieldname} "
                               + (f"has {length} elements" if length else "is not an array"))
        if length and index is None:
            raise MappingError(f"{where}: {selector.text!r}: field {fieldname} is an array; add [i]")
        ftype = dict(zip(cls.fieldnames, cls.fieldtypes))[fieldname]
        if ftype.startswith("char"):
            raise MappingError(f"{where}: {selector.text!r}: field {fieldname} is text, not a number")
    clock, bits = None, 64
    types = dict(zip(cls.fieldnames, cls.fieldtypes))
    for candidate in ("time_usec", "time_boot_ms"):
        if candidate in types:
            clock, bits = candidate, 32 if types[candidate] == "uint32_t" else 64
            break
    return ResolvedSelector(selector, selector.message, fieldname, index, clock, bits)


@dataclass(slots=True)
class StreamCounters:
    messages: int = 0
    clock_resets: int = 0


@dataclass
class ActuatorStream:
    """One actuator: resolved channels, their clocks and its :class:`~servoid.drivers.stream.AlignedOutput`."""

    mapping: ActuatorMapping
    channels: tuple[ResolvedSelector, ...]
    use_vehicle_clock: bool
    output: AlignedOutput
    counters: StreamCounters = field(default_factory=StreamCounters)
    _unwrap: dict = field(default_factory=dict)
    _pending: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self._pending = [([], []) for _ in self.channels]

    @classmethod
    def build(cls, mapping: ActuatorMapping, source: str) -> "ActuatorStream":
        where = f"{source}: {mapping.vehicle}/{mapping.name}"
        channels = tuple(resolve(s, where) for s in mapping.selectors)
        return cls(mapping, channels, all(c.clock_field for c in channels), AlignedOutput(mapping))

    def _stamp(self, ch: ResolvedSelector, msg, rx_us: int) -> tuple[int | None, bool]:
        if not self.use_vehicle_clock:
            return rx_us, False
        raw = getattr(msg, ch.clock_field, None)
        if raw is None:
            return None, False
        key = (ch.msg_type, ch.clock_field)
        if key not in self._unwrap:
            tick = 1000 if ch.clock_field == "time_boot_ms" else 1
            # A 64-bit clock never wraps, but it does restart at a reboot: the same rule detects it.
            self._unwrap[key] = Unwrapper(modulus=2**ch.clock_bits, tick_us=tick,
                                          jitter_ticks=REORDER_TOLERANCE_US // tick)
        return self._unwrap[key](raw)

    def feed(self, msg, rx_us: int) -> list[SampleBatch]:
        """Offer one message; returns batches that became complete (after a reset)."""
        if self.mapping.system_id is not None and msg.get_srcSystem() != self.mapping.system_id:
            return []
        if self.mapping.component_id is not None and msg.get_srcComponent() != self.mapping.component_id:
            return []
        out = []
        mtype = msg.get_type()
        for k, ch in enumerate(self.channels):
            if ch.msg_type != mtype:
                continue
            value = ch.value(msg)
            if value is None:
                continue
            t_us, reset = self._stamp(ch, msg, rx_us)
            if t_us is None:
                continue
            if reset:
                self.counters.clock_resets += 1
                out += self._reset()
                self._unwrap = {key: u for key, u in self._unwrap.items() if key == (ch.msg_type, ch.clock_field)}
            times, values = self._pending[k]
            times.append(t_us)
            values.append(value)
            self.counters.messages += 1
        return out

    def pull(self, *, final: bool = False) -> list[SampleBatch]:
        """Batches of the grid points decided now (``final=True``: end of data, no reorder wait)."""
        self._flush()
        return self.output.pull(final=final)

    def gap(self) -> list[SampleBatch]:
        """Link lost: emit what is decidable and make sure the next samples start a new segment."""
        return self._reset()

    def status(self) -> ActuatorLinkStatus:
        return self.output.link_status(messages=self.counters.messages, clock_resets=self.counters.clock_resets)

    def _reset(self) -> list[SampleBatch]:
        self._flush()
        return self.output.reset()

    def _flush(self) -> None:
        for k, (times, values) in enumerate(self._pending):
            if times:
                self.output.push(k, times, values)
                times.clear()
                values.clear()


def build_streams(mapping: Mapping) -> list[ActuatorStream]:
    """One :class:`ActuatorStream` per mapped actuator (selectors checked, errors name them)."""
    return [ActuatorStream.build(a, mapping.source) for a in mapping.actuators]
