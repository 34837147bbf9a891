"""Offline: a MAVLink telemetry log (``.tlog``) + mapping → batches or identifier-ready signals.

A tlog is a sequence of records ``[uint64 big-endian UNIX µs][one MAVLink frame]``. It is read
here record by record rather than through mavutil's log reader, so that

* a damaged log is read up to its last good record: a record cut short at the end of the file is
  counted (``truncated_bytes``) and ends the read, bytes between records that do not look like one
  (a frame marker after a stamp close to the previous one) are skipped and counted, frames failing
  their CRC arrive as ``BAD_DATA`` and are counted by the decoder;
* each record reaches the :class:`~servoid.drivers.mavlink.link.LinkDecoder` with its own stamp as the receive
  time, exactly as a live driver would have received it, and the decoder is ticked every 100 ms of
  log time (:func:`decode_records`): replay and offline identification see the batches, segments
  and link losses of the live run.
"""

from __future__ import annotations

import mmap
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from servoid.core.errors import DataFileError
from servoid.core.signals import Signals
from servoid.core.wire import SampleBatch
from servoid.edge.mavlink import mavlink
from servoid.edge.mavlink_frames import parse_datagram

from servoid.drivers.mapping import load_mapping, select_actuators
from servoid.drivers.mavlink.decode import ActuatorStream, build_streams
from servoid.drivers.mavlink.link import LinkDecoder
from servoid.drivers.stream import signals_from_batches

_STAMP = struct.Struct(">Q")
_MARKER_V1, _MARKER_V2 = 0xFE, 0xFD
#: Consecutive record stamps further apart than this mean the reader lost the record boundary
#: (mavutil's log reader uses the same bound to resynchronise).
MAX_STAMP_JUMP_US = 3 * 24 * 3600 * 10**6
#: The decoder is ticked (link checks, pull) every this much log time [µs], as the live driver is.
TICK_US = 100_000


class TlogError(DataFileError):
    """A tlog that cannot be read (the message names the file)."""


@dataclass(frozen=True, slots=True)
class TlogRecord:
    """One record: its stamp (UNIX µs, link-id bits included) and the raw MAVLink frame."""

    t_us: int
    frame: bytes


@dataclass(slots=True)
class TlogScan:
    """What reading a tlog found besides good records."""

    records: int = 0
    skipped_bytes: int = 0
    truncated_bytes: int = 0


def _frame_length(data, pos: int) -> int | None:
    """Length of the frame starting at ``pos`` from its header (which must be there), or None if no
    frame starts there."""
    marker = data[pos]
    if marker == _MARKER_V2:
        signed = data[pos + 2] & mavlink.MAVLINK_IFLAG_SIGNED
        return mavlink.HEADER_LEN_V2 + data[pos + 1] + 2 + (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if signed else 0)
    if marker == _MARKER_V1:
        return mavlink.HEADER_LEN_V1 + data[pos + 1] + 2
    return None


def iter_records(data, scan: TlogScan | None = None) -> Iterator[TlogRecord]:
    """The records of tlog bytes ``data`` (bytes or mmap), resynchronising over damage (see module)."""
    scan = scan if scan is not None else TlogScan()
    pos, last_t = 0, None
    n = len(data)
    while pos < n:
        if pos + _STAMP.size + 3 > n:  # not even a stamp and the length bytes of a header
            scan.truncated_bytes += n - pos
            return
        (t_us,) = _STAMP.unpack_from(data, pos)
        length = _frame_length(data, pos + _STAMP.size)
        if length is None or (last_t is not None and abs(t_us - last_t) > MAX_STAMP_JUMP_US):
            pos += 1
            scan.skipped_bytes += 1
            continue
        end = pos + _STAMP.size + length
        if end > n:
            scan.truncated_bytes += n - pos
            return
        scan.records += 1
        last_t = t_us
        yield TlogRecord(t_us, bytes(data[pos + _STAMP.size:end]))
        pos = end


def read_records(path: str | Path, scan: TlogScan | None = None) -> Iterator[TlogRecord]:
    """Records of the tlog at ``path``; raises :class:`TlogError` when it cannot be opened."""
    p = Path(path)
    try:
        f = open(p, "rb")
    except OSError as exc:
        raise TlogError(f"{p}: cannot open tlog ({exc.strerror or exc})") from None
    return _mapped_records(p, f, scan)


def _mapped_records(p: Path, f, scan: TlogScan | None) -> Iterator[TlogRecord]:
    with f:
        if p.stat().st_size == 0:
            return
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            yield from iter_records(data, scan)


def new_parser(*, source_system: int = 255, source_component: int = 0) -> mavlink.MAVLink:
    """A MAVLink 2 parser with nowhere to send, robust parsing on (garbage → ``BAD_DATA``)."""
    mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
    mav.robust_parsing = True
    return mav


@dataclass(frozen=True, slots=True, eq=False)
class Tick:
    """Batches the decoder emitted at log time ``t_us`` (the stamp of the record that triggered it)."""

    t_us: int
    batches: tuple[SampleBatch, ...]


def decode_records(records: Iterable[TlogRecord], decoder: LinkDecoder, *, mav: mavlink.MAVLink | None = None,
                   tick_us: int = TICK_US) -> Iterator[Tick]:
    """Feed records to ``decoder``, ticking it every ``tick_us`` of log time; yields each tick.

    Batches that a clock reset completes mid-stream are yielded with the next tick. The caller
    ends with ``decoder.finish()`` (kept out so that a stopped replay can flush too).
    """
    mav = mav if mav is not None else new_parser()
    pending: list[SampleBatch] = []
    next_tick = None
    for rec in records:
        if next_tick is None:
            next_tick = rec.t_us + tick_us
        elif rec.t_us >= next_tick:
            pending += decoder.tick(rec.t_us)
            yield Tick(rec.t_us, tuple(pending))
            pending = []
            next_tick = rec.t_us + tick_us
        pending += decoder.on_parsed(parse_datagram(mav, rec.frame), rec.t_us)
    if pending:
        yield Tick(next_tick - tick_us if next_tick is not None else 0, tuple(pending))


def read_tlog(path: str | Path, streams: list[ActuatorStream]) -> tuple[dict[tuple[str, str], list[SampleBatch]], dict]:
    """Run every record of a tlog through ``streams``; returns batches per (vehicle, actuator) and counters.

    A truncated or corrupted log is read up to its last good record; bad records are counted
    (``bad_data``; details in ``bad_packets``, ``skipped_bytes``, ``truncated_bytes``).
    """
    p = Path(path)
    if not p.is_file():
        raise TlogError(f"{p}: no such file")
    decoder = LinkDecoder(streams)
    scan = TlogScan()
    out: dict[tuple[str, str], list[SampleBatch]] = {(s.mapping.vehicle, s.mapping.name): [] for s in streams}
    last_t = 0
    for tick in decode_records(read_records(p, scan), decoder):
        last_t = tick.t_us
        for b in tick.batches:
            out[(b.vehicle, b.actuator)].append(b)
    for b in decoder.finish():
        out[(b.vehicle, b.actuator)].append(b)
    c = decoder.counters
    counters = {"messages": c.messages, "bad_data": sum(c.bad_packets.values()) + c.rejected_signatures,
                "bad_packets": dict(c.bad_packets), "records": scan.records, "skipped_bytes": scan.skipped_bytes,
                "truncated_bytes": scan.truncated_bytes,
                "vehicles": {v: decoder.status(v, last_t).to_dict() for v in decoder.vehicles}}
    return out, counters


def load_tlog_signals(path: str | Path, mapping_path: str | Path, actuator: str | None = None) -> Signals:
    """Signals of one mapped actuator (``vehicle/name`` or ``name``; default: the first) from a tlog."""
    mapping = select_actuators(load_mapping(mapping_path), actuator)
    batches, counters = read_tlog(path, build_streams(mapping))
    return signals_from_batches(mapping.actuators[0], next(iter(batches.values())), f"{path}", counters, TlogError)
