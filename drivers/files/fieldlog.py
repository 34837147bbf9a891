"""Named-field logs (PX4 ULog, ArduPilot DataFlash) → per-channel arrays → each actuator's aligned batches.

Both formats are a schema (topics or messages with named numeric fields, every record stamped with
its own boot-time clock) and the records. Their readers (:mod:`.ulog`, :mod:`.dataflash`) resolve the
mapping's selectors against the file's schema, then hand over one :class:`FieldLog`: per actuator and
channel (``r | u | y`` order) the sample times and values, scale and offset applied. From there both go
the same way, through :class:`FieldLogDecoder`:

* the channels are pushed into each actuator's :class:`~servoid.drivers.stream.AlignedOutput` in bulk,
  one tick of log time (:data:`TICK_US`) at a time, and pulled after every tick, as a live driver is
  ticked: replay (paced by the ticks) and offline identification (which collects every tick's batches)
  see the same batches, segments and counters;
* a segment break (a ULog dropout record) ends every actuator's segment there: the samples up to it
  are emitted, those after it start a new segment. Gaps longer than the mapping's ``max_gap_s`` start
  a new segment by themselves (the aligner does that);
* ticks jump over silent stretches of the log, so the work follows the samples, never the span of
  the stamps (two samples a year apart cost two ticks).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from servoid.core.wire import LinkStatus, SampleBatch

from servoid.drivers.files.playback import ReplayReport
from servoid.drivers.mapping import ActuatorMapping, Selector
from servoid.drivers.stream import AlignedOutput

#: The decoder is ticked (pull) every this much log time [µs], as the live drivers are.
TICK_US = 100_000
#: Link status cadence of a replay [µs of log time].
STATUS_EVERY_US = 1_000_000
#: Names listed in an error before "… and N more".
LISTED = 12


@dataclass(frozen=True, slots=True, eq=False)
class Channel:
    """One resolved selector's samples: ``t_us`` int64 sorted, ``values`` float64 (scale, offset applied).

    ``source`` names the record stream it comes from (``vehicle_attitude[0]``, ``RATE``): channels of
    one source share their records, which the link status counts once.
    """

    selector: Selector
    source: str
    t_us: np.ndarray
    values: np.ndarray

    @classmethod
    def of(cls, selector: Selector, source: str, t_us, raw) -> "Channel":
        t = np.asarray(t_us, dtype=np.int64)
        order = np.argsort(t, kind="stable")
        values = np.asarray(raw, dtype=np.float64)[order] * selector.scale + selector.offset
        return cls(selector, source, t[order], values)


@dataclass(frozen=True, slots=True, eq=False)
class ActuatorChannels:
    """One mapped actuator and its channels, in the mapping's ``r | u | y`` order."""

    mapping: ActuatorMapping
    channels: tuple[Channel, ...]


@dataclass(frozen=True, slots=True, eq=False)
class FieldLog:
    """A log resolved for a mapping: what :class:`FieldLogDecoder` runs.

    link : ``"ulog"`` or ``"dataflash"`` (the link status's ``link``); breaks_us : segment breaks (a
    break at ``t`` ends the segments after the samples stamped ``t``); bad_packets : damage by kind;
    counters : what the format counts on top (dropouts, skipped bytes, …), flattened into the status.
    """

    source: str
    link: str
    actuators: tuple[ActuatorChannels, ...]
    breaks_us: tuple[int, ...] = ()
    bad_packets: Mapping[str, int] = field(default_factory=dict)
    counters: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True, eq=False)
class Tick:
    """Batches emitted once the log was read up to ``t_us`` (the latest stamp pushed)."""

    t_us: int
    batches: tuple[SampleBatch, ...]


class FieldLogDecoder:
    """The actuators of one :class:`FieldLog`, fed a tick at a time (see the module docstring)."""

    def __init__(self, log: FieldLog, *, tick_us: int = TICK_US):
        self.log = log
        self.tick_us = int(tick_us)
        self.outputs = [AlignedOutput(a.mapping) for a in log.actuators]
        self._pos = [[0] * len(a.channels) for a in log.actuators]
        self.breaks = 0  # segment breaks applied
        self.first_us: int | None = None
        self.last_us = 0

    @property
    def vehicles(self) -> list[str]:
        return sorted({a.mapping.vehicle for a in self.log.actuators})

    def ticks(self) -> Iterator[Tick]:
        """Push the log tick by tick; yields each tick's batches (the caller ends with :meth:`finish`)."""
        breaks = sorted({int(b) + 1 for b in self.log.breaks_us})
        b, end, fresh = 0, None, False
        while (t := self._next_stamp()) is not None:
            if self.first_us is None:
                self.first_us = t
            end = t + self.tick_us if end is None or t >= end + self.tick_us else end + self.tick_us
            out: list[SampleBatch] = []
            while b < len(breaks) and breaks[b] <= end:
                fresh |= self._push_until(breaks[b])
                if fresh:  # a break with no sample since the last one separates nothing
                    out += self._reset()
                    fresh = False
                b += 1
            fresh |= self._push_until(end)
            for output in self.outputs:
                out += output.pull()
            yield Tick(self.last_us, tuple(out))

    def finish(self) -> list[SampleBatch]:
        """End of data: every grid point that can still be decided, without the reorder wait."""
        out: list[SampleBatch] = []
        for output in self.outputs:
            out += output.pull(final=True)
        return out

    @property
    def messages(self) -> int:
        """Records read so far of the sources the mapping reads (channels of one source count once)."""
        read: dict[str, int] = {}
        for a, pos in zip(self.log.actuators, self._pos):
            for ch, n in zip(a.channels, pos):
                read[ch.source] = max(read.get(ch.source, 0), n)
        return sum(read.values())

    def status(self, vehicle: str) -> LinkStatus:
        """Link status of ``vehicle`` as far as the log has been read."""
        mine = [(a, o, pos) for a, o, pos in zip(self.log.actuators, self.outputs, self._pos)
                if a.mapping.vehicle == vehicle]
        return LinkStatus(vehicle, self.log.link, self.messages, dict(self.log.bad_packets), 0,
                          {a.mapping.name: o.link_status(messages=sum(pos)) for a, o, pos in mine},
                          sum(o.resampled for _, o, _ in mine),
                          {**self.log.counters, "segment_breaks": self.breaks})

    def _next_stamp(self) -> int | None:
        stamps = [int(ch.t_us[k]) for a, pos in zip(self.log.actuators, self._pos)
                  for ch, k in zip(a.channels, pos) if k < len(ch.t_us)]
        return min(stamps) if stamps else None

    def _push_until(self, end_us: int) -> bool:
        """Push every sample stamped before ``end_us``; True if there was any."""
        pushed = False
        for a, output, pos in zip(self.log.actuators, self.outputs, self._pos):
            for k, ch in enumerate(a.channels):
                cut = int(np.searchsorted(ch.t_us, end_us, side="left"))
                if cut > pos[k]:
                    output.push(k, ch.t_us[pos[k]:cut], ch.values[pos[k]:cut])
                    self.last_us = max(self.last_us, int(ch.t_us[cut - 1]))
                    pos[k] = cut
                    pushed = True
        return pushed

    def _reset(self) -> list[SampleBatch]:
        self.breaks += 1
        out: list[SampleBatch] = []
        for output in self.outputs:
            out += output.reset()
        return out


def read_field_log(log: FieldLog) -> tuple[dict[tuple[str, str], list[SampleBatch]], dict]:
    """Every batch of a resolved log per ``(vehicle, actuator)`` (each mapped actuator present), and the counters."""
    decoder = FieldLogDecoder(log)
    out: dict[tuple[str, str], list[SampleBatch]] = {(a.mapping.vehicle, a.mapping.name): []
                                                     for a in log.actuators}
    for tick in decoder.ticks():
        for batch in tick.batches:
            out[(batch.vehicle, batch.actuator)].append(batch)
    for batch in decoder.finish():
        out[(batch.vehicle, batch.actuator)].append(batch)
    counters = {"messages": decoder.messages, "bad_data": sum(log.bad_packets.values()),
                "bad_packets": dict(log.bad_packets), **log.counters, "segment_breaks": decoder.breaks,
                "vehicles": {v: decoder.status(v).to_dict() for v in decoder.vehicles}}
    return out, counters


def publish_field_log(log: FieldLog, publisher, *, speed: float | None, stop: threading.Event,
                      source: str = "replay") -> ReplayReport:
    """Decode and publish a resolved log, paced by its ticks at ``speed`` (None: no waiting).

    Link status goes out every second of log time and once more at the end (``"final": true``); the
    replay ends at the last sample or when ``stop`` is set (what was decoded is still published).
    """
    decoder = FieldLogDecoder(log)
    wall0 = time.monotonic()
    sent = [0, 0]  # batches, samples

    def publish(batches) -> None:
        batches = list(batches)
        publisher.publish_all(batches)
        sent[0] += len(batches)
        sent[1] += sum(len(batch) for batch in batches)

    next_status, stopped = None, False
    for tick in decoder.ticks():
        if speed is not None:
            stop.wait(max(0.0, wall0 + (tick.t_us - decoder.first_us) / 1e6 / speed - time.monotonic()))
        stopped = stop.is_set()
        publish(tick.batches)
        if next_status is None or tick.t_us >= next_status:
            _publish_status(publisher, decoder, source=source)
            next_status = tick.t_us + STATUS_EVERY_US
        if stopped:
            break
    publish(decoder.finish())
    _publish_status(publisher, decoder, source=source, final=True)
    first = decoder.first_us if decoder.first_us is not None else decoder.last_us
    return ReplayReport(decoder.messages, (decoder.last_us - first) / 1e6, time.monotonic() - wall0,
                        sent[0], sent[1], stopped,
                        {"messages": decoder.messages, "bad_packets": dict(log.bad_packets), **log.counters,
                         "segment_breaks": decoder.breaks}, decoder.last_us)


def _publish_status(publisher, decoder: FieldLogDecoder, **extra) -> None:
    for vehicle in decoder.vehicles:
        publisher.publish_link_status(decoder.status(vehicle), **extra)


def listing(names, limit: int = LISTED) -> str:
    """``a, b, c`` — at most ``limit`` names, then ``… and N more`` (errors stay one short line)."""
    names = list(names)
    if not names:
        return "none"
    shown = ", ".join(str(n)[:40] for n in names[:limit])
    return shown if len(names) <= limit else f"{shown}, … and {len(names) - limit} more"
