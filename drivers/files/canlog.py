"""Replay of CAN log files (candump ``.log``, ``.asc``, ``.blf``, … — what ``can.LogReader`` reads).

Frames go through the same passive dronecan node, decoder and aligner as the live driver
(:mod:`servoid.drivers.can.driver`), stamped with the log's own timestamps, so a replay gives the
windows the live driver gave for the same traffic.

Damaged logs are read, not refused: in a candump ``.log`` every malformed or truncated line is
counted (``log_errors``) and skipped; in the other formats the first unreadable record ends the
replay (counted), which is what a truncated file looks like — a BLF file shorter than its header
says is counted too, since python-can stops reading it without an error.

>>> counters = replay_can_log(Path("servo.log"), mapping, publisher, speed=None)   # doctest: +SKIP
"""

from __future__ import annotations

import io
import re
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import dronecan
from dronecan.driver.common import AbstractDriver, CANFrame

from servoid.core.errors import DataFileError
from servoid.core.wire import LinkStatus, SampleBatch

from servoid.drivers.can.decode import CanLinkDecoder, build_streams
from servoid.drivers.can.node import NodeTap
from servoid.drivers.mapping import Mapping

#: The replay loop publishes at least this often (frames) when replaying as fast as possible.
FRAMES_PER_STEP = 2000
STATUS_PERIOD_S = 1.0
_CANDUMP_BLOCK = 512
# candump -L: "(sec.usec) channel ID#DATA [R|T]", DATA hex pairs, "R[dlc]" (remote) or "#F…" (CAN FD).
_CANDUMP_LINE = re.compile(r"^\(\d+(?:\.\d+)?\)\s+\S+\s+[0-9A-Fa-f]{1,8}#"
                           r"(?:[Rr]\d?|#[0-9A-Fa-f](?:[0-9A-Fa-f]{2})*|(?:[0-9A-Fa-f]{2})*)(?:\s+[RTrt])?$")


class CanLogError(DataFileError):
    """A CAN log that cannot be opened at all (the message names the file)."""


@dataclass(frozen=True, slots=True)
class LogDriverStats:
    """Counters of one :class:`LogFrameDriver` (the shape of ``PythonCanDriver.stats()`` plus ``log_errors``)."""

    frames_sent: int
    frames_received: int
    frames_ignored: int
    receive_errors: int
    log_errors: int


def _candump_messages(file, errors: list[int]) -> Iterator[can.Message]:
    """python-can's candump reader, fed in blocks so a bad line costs that line only."""
    with file as f:
        block: list[str] = []
        for line in f:
            text = line.strip()
            if not text:
                continue
            if not _CANDUMP_LINE.match(text):
                errors[0] += 1
                continue
            block.append(text)
            if len(block) >= _CANDUMP_BLOCK:
                yield from _read_block(block, errors)
                block = []
        yield from _read_block(block, errors)


def _read_block(lines: list[str], errors: list[int]) -> Iterator[can.Message]:
    while lines:
        done = 0
        try:
            for message in can.io.CanutilsLogReader(io.StringIO("\n".join(lines) + "\n")):
                done += 1
                yield message
            return
        except Exception:  # python-can raises assorted errors on lines it cannot parse
            errors[0] += 1
            lines = lines[done + 1:]


def _open_reader(path: Path):
    try:
        return can.LogReader(path)
    except Exception as exc:  # unknown suffix, unreadable header, …
        raise CanLogError(f"{path}: cannot read as a CAN log ({exc})") from None


def _generic_messages(path: Path, reader, errors: list[int]) -> Iterator[can.Message]:
    try:
        yield from reader
        # python-can's BLF reader ends quietly at a cut; its header still has the full size.
        declared = getattr(reader, "file_size", None)
        if isinstance(declared, int) and path.stat().st_size < declared:
            errors[0] += 1
    except Exception:  # a truncated or corrupted record: the rest of the file is unreadable
        errors[0] += 1
    finally:
        reader.stop()


def log_messages(path: Path, errors: list[int]) -> Iterator[can.Message]:
    """Every readable message of a CAN log; ``errors[0]`` counts unreadable lines/records."""
    if not path.is_file():
        raise CanLogError(f"{path}: no such file")
    if path.suffix.lower() == ".log":
        try:
            file = path.open("r", errors="replace")
        except OSError as exc:
            raise CanLogError(f"{path}: cannot open ({exc.strerror or exc})") from None
        return _candump_messages(file, errors)
    return _generic_messages(path, _open_reader(path), errors)


class LogFrameDriver(AbstractDriver):
    """A dronecan CAN driver that receives the frames of a log file, stamped with the log's time.

    ``speed=None`` delivers frames as fast as they are asked for, pausing (``receive`` returns
    ``None``) every :data:`FRAMES_PER_STEP` frames so the caller can publish; ``speed=X`` paces them at
    ``X`` times the recorded rate. The receive filter follows ``PythonCanDriver``: services and
    11-bit frames always pass, message frames only of the accepted data type ids.
    """

    def __init__(self, path: Path, *, speed: float | None = None, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        super().__init__()
        if speed is not None and not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        self._errors = [0]
        self._messages = log_messages(Path(path), self._errors)
        self._speed, self._clock, self._sleep = speed, clock, sleep
        self._next: can.Message | None = None
        self._origin: tuple[float, float] | None = None  # (log time, wall time) of the first frame
        self._accepted: frozenset[int] | None = None
        self._since_pause = 0
        self._received = self._ignored = 0
        self.exhausted = False

    def set_filter_list(self, ids) -> None:
        self._accepted = None if ids is None else frozenset(int(i) for i in ids)

    def get_filter_list(self):
        return None if self._accepted is None else sorted(self._accepted)

    def send_frame(self, frame: CANFrame) -> None:
        raise dronecan.driver.common.DriverError("a log replay cannot transmit")

    def _peek(self) -> can.Message | None:
        if self._next is None and not self.exhausted:
            self._next = next(self._messages, None)
            self.exhausted = self._next is None
        return self._next

    def _due_in(self, message: can.Message) -> float:
        if self._speed is None:
            return 0.0
        now = self._clock()
        if self._origin is None:
            self._origin = (message.timestamp, now)
        log0, wall0 = self._origin
        return wall0 + (message.timestamp - log0) / self._speed - now

    def receive(self, timeout: float | None = None) -> CANFrame | None:
        while True:
            message = self._peek()
            if message is None or self._pause():
                return None
            wait = self._due_in(message)
            if wait > 0:
                if timeout is not None and wait > timeout:
                    self._sleep(timeout)
                    return None
                self._sleep(wait)
            self._next = None
            frame = self._to_frame(message)
            if frame is not None and self._accepts(frame):
                return frame

    def _pause(self) -> bool:
        if self._speed is not None or self._since_pause < FRAMES_PER_STEP:
            return False
        self._since_pause = 0
        return True

    def _to_frame(self, message: can.Message) -> CANFrame | None:
        self._since_pause += 1
        if message.is_error_frame or message.is_remote_frame:
            self._ignored += 1
            return None
        frame = CANFrame(message.arbitration_id, bytearray(message.data), message.is_extended_id,
                         ts_monotonic=message.timestamp, ts_real=message.timestamp, canfd=message.is_fd)
        self._received += 1
        self._rx_hook(frame)
        return frame

    def _accepts(self, frame: CANFrame) -> bool:
        if self._accepted is None or not frame.extended or frame.id & 0x80:
            return True
        return (frame.id >> 8) & 0xFFFF in self._accepted

    def close(self) -> None:
        close = getattr(self._messages, "close", None)
        if close is not None:
            close()

    def stats(self) -> LogDriverStats:
        return LogDriverStats(0, self._received, self._ignored, 0, self._errors[0])


def replay_can_log(path: Path, mapping: Mapping, publisher, *, speed: float | None = None,
                   stop: threading.Event | None = None) -> dict:
    """Replay a CAN log through the CAN driver's decoding onto ``publisher``.

    Parameters
    ----------
    path : a log ``can.LogReader`` reads (candump ``.log``, ``.asc``, ``.blf``, …).
    mapping : DroneCAN selectors per actuator (:func:`~servoid.drivers.mapping.load_mapping`).
    publisher : has ``publish_all(batches)`` and ``publish_link_status(status)``
        (:class:`~servoid.drivers.publish.BusPublisher`); link status goes out every second and at the end.
    speed : ``None`` as fast as possible, else that multiple of the recorded rate.
    stop : set it to end the replay early (what was decoded is still published).

    Returns
    -------
    dict — bus-wide counters (``messages``, ``transfers``, ``bad_packets``, ``log_errors``, …),
    ``batches``, ``samples``, ``stopped`` (ended by ``stop``) and ``vehicles``: each vehicle's final
    link status.

    Raises
    ------
    MappingError — a selector that is not a DroneCAN message field.
    CanLogError — the file is missing or not a CAN log python-can reads.
    """
    decoder = CanLinkDecoder(build_streams(mapping))
    driver = LogFrameDriver(Path(path), speed=speed)
    node = dronecan.node.Node(driver, node_id=None, catch_handler_exceptions=False)
    tap = NodeTap(node, decoder)
    sent = {"batches": 0, "samples": 0}

    def publish(batches: list[SampleBatch]) -> None:
        publisher.publish_all(batches)
        sent["batches"] += len(batches)
        sent["samples"] += sum(len(batch) for batch in batches)

    def publish_status() -> dict[str, dict]:
        statuses = {v: tap.status(v) for v in decoder.vehicles}
        for status in statuses.values():
            publisher.publish_link_status(status)
        return {v: status.to_dict() for v, status in statuses.items()}

    try:
        status_due = time.monotonic() + STATUS_PERIOD_S
        while not driver.exhausted and not (stop is not None and stop.is_set()):
            tap.spin(0 if speed is None else 0.05)
            publish(tap.take())
            if time.monotonic() >= status_due:
                publish_status()
                status_due += STATUS_PERIOD_S
        publish(tap.finish())
        statuses = publish_status()
    finally:
        node.close()
    return {**_summary(path, tap, statuses, sent), "stopped": not driver.exhausted}


def _summary(path: Path, tap: NodeTap, statuses: dict, sent: dict) -> dict:
    frames = tap.frame_counters()
    bad = dict(sorted(tap.decoder.counters.bad_packets.items()))
    return {"file": str(path), "messages": frames.frames, "transfers": tap.decoder.counters.transfers,
            "bad_packets": bad, "bad_packets_total": sum(bad.values()), "error_frames": frames.error_frames,
            "standard_frames": frames.standard_frames, "log_errors": frames.log_errors,
            "gaps": sum(s["gaps"] for s in statuses.values()),
            "resampled_samples": sum(s["resampled_samples"] for s in statuses.values()),
            **sent, "vehicles": statuses}


class CollectingPublisher:
    """A publisher that keeps what it is given (tests, offline use)."""

    def __init__(self):
        self.batches: dict[tuple[str, str], list[SampleBatch]] = {}
        self.link_status: dict[str, list[dict]] = {}  # JSON objects per vehicle

    def publish(self, batch: SampleBatch) -> None:
        self.batches.setdefault((batch.vehicle, batch.actuator), []).append(batch)

    def publish_all(self, batches) -> None:
        for batch in batches:
            self.publish(batch)

    def publish_link_status(self, status: LinkStatus, **extra) -> None:
        self.link_status.setdefault(status.vehicle, []).append(status.to_dict(**extra))


def read_can_log(path: Path, mapping: Mapping) -> tuple[dict[tuple[str, str], list[SampleBatch]], dict]:
    """Every batch of a CAN log per ``(vehicle, actuator)`` (each mapped actuator present), and the counters."""
    collected = CollectingPublisher()
    counters = replay_can_log(Path(path), mapping, collected, speed=None)
    batches = {(a.vehicle, a.name): collected.batches.get((a.vehicle, a.name), []) for a in mapping.actuators}
    return batches, counters
