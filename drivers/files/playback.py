"""Recorded MAVLink telemetry onto the bus as a live driver would: tlog records through a
:class:`~servoid.drivers.mavlink.link.LinkDecoder`, paced by their stamps, with the link status
every second of log time and once more at the end (``"final": true``).

``servoid replay`` and ``servoid drive mavlink --connect FILE.tlog`` both run :func:`publish_records`.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

from servoid.edge.mavlink import mavlink

from servoid.drivers.files.tlog import TlogRecord, decode_records
from servoid.drivers.mavlink.link import LinkDecoder
from servoid.drivers.publish import BusPublisher

#: Link status cadence [µs of log time].
STATUS_EVERY_US = 1_000_000


@dataclass(frozen=True, slots=True)
class ReplayReport:
    """What a replay (or the driver reading a file) did."""

    records: int
    log_span_s: float
    wall_s: float
    batches: int
    samples: int
    stopped: bool
    scan: dict
    end_us: int = 0  # stamp of the last record

    def to_json(self) -> str:
        return json.dumps({"records": self.records, "log_span_s": round(self.log_span_s, 6),
                           "wall_s": round(self.wall_s, 3), "batches": self.batches, "samples": self.samples,
                           "stopped": self.stopped, **self.scan}, sort_keys=True)


def publish_status(publisher: BusPublisher, decoder: LinkDecoder, now_us: int, **extra) -> None:
    """One link-status put per vehicle of ``decoder`` at ``now_us`` (its receive clock)."""
    for vehicle in decoder.vehicles:
        publisher.publish_link_status(decoder.status(vehicle, now_us), **extra)


def publish_records(records: Iterable[TlogRecord], decoder: LinkDecoder, publisher: BusPublisher, *,
                    speed: float | None, stop: threading.Event, mav: mavlink.MAVLink | None = None,
                    source: str = "replay") -> ReplayReport:
    """Decode and publish tlog records, paced by their stamps at ``speed`` (None: no waiting).

    Ends at the last record or when ``stop`` is set, then flushes (``decoder.finish()``) and
    publishes the final link status.
    """
    seen = _Seen()
    wall0 = time.monotonic()
    batches0, samples0 = publisher.batches, publisher.samples
    next_status, last_t = None, 0
    stopped = False
    for tick in decode_records(seen.track(records), decoder, mav=mav):
        if speed is not None:
            stop.wait(max(0.0, wall0 + (tick.t_us - seen.first_us) / 1e6 / speed - time.monotonic()))
        stopped = stop.is_set()
        publisher.publish_all(tick.batches)
        last_t = tick.t_us
        if next_status is None or tick.t_us >= next_status:
            publish_status(publisher, decoder, tick.t_us, source=source)
            next_status = tick.t_us + STATUS_EVERY_US
        if stopped:
            break
    publisher.publish_all(decoder.finish())
    last_t = max(last_t, seen.last_us)
    publish_status(publisher, decoder, last_t, source=source, final=True)
    return ReplayReport(seen.count, (last_t - seen.first_us) / 1e6 if seen.count else 0.0,
                        time.monotonic() - wall0, publisher.batches - batches0, publisher.samples - samples0,
                        stopped, {}, last_t)


@dataclass(slots=True)
class _Seen:
    """First and last stamp and number of the records that went by."""

    first_us: int = 0
    last_us: int = 0
    count: int = 0

    def track(self, records: Iterable[TlogRecord]) -> Iterator[TlogRecord]:
        for rec in records:
            if not self.count:
                self.first_us = rec.t_us
            self.count += 1
            self.last_us = rec.t_us
            yield rec
