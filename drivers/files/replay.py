"""``servoid replay FILE.tlog|.ulg|.bin|.log --mapping FILE.toml``: a recorded run onto zenoh, as a live driver.

A MAVLink telemetry log (``.tlog``, ``.mavlink``) goes through the same decoder as the live driver
(:class:`~servoid.drivers.mavlink.link.LinkDecoder`), fed record by record with each record's stamp as receive
time and ticked every 100 ms of log time, so the batches carry the live run's grid, values and
segment ids (batch boundaries, and so ``seq``, follow the replay's ticks). Pacing follows the record
stamps: ``--speed X`` plays X times real time (default 1), ``--as-fast-as-possible`` does not wait.
Link status is published every second of log time and once more at the end (``"final": true``).

CAN logs (``.log`` candump, ``.asc``, ``.blf``) go through the CAN driver's decoding
(:func:`servoid.drivers.files.canlog.replay_can_log`), which publishes the same way.

PX4 ULogs (``.ulg``) and ArduPilot DataFlash logs (``.bin``) are resolved against their own schema
(:mod:`servoid.drivers.files.ulog`, :mod:`servoid.drivers.files.dataflash`) and published a tick of
100 ms log time at a time (:func:`servoid.drivers.files.fieldlog.publish_field_log`), paced the same
way, with link status ``link`` = ``"ulog"`` / ``"dataflash"``.

Exit status: 0 at the end of the log or on SIGINT/SIGTERM (after publishing what was decoded);
2 for bad arguments, a mapping error or an unreadable log (one line on stderr); 1 when the zenoh
session cannot be opened.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from servoid.core.errors import DataFileError, DataShapeError, UsageError
from servoid.core.wire import check_name
from servoid.edge.bus import add_bus_arguments, config_from_args, open_session
from servoid.edge.cli import CommandParser, configure, stop_on_signals, usage_failure

from servoid.drivers.files.dataflash import open_dataflash
from servoid.drivers.files.fieldlog import publish_field_log
from servoid.drivers.files.tlog import TlogScan, read_records
from servoid.drivers.files.ulog import open_ulog
from servoid.drivers.mapping import load_mapping
from servoid.drivers.mavlink.decode import build_streams
from servoid.drivers.mavlink.link import LinkDecoder
from servoid.drivers.files.playback import ReplayReport, publish_records
from servoid.drivers.publish import BusPublisher, add_publish_arguments, describe_publishing

PROG = "servoid replay"
MAVLINK_SUFFIXES = (".tlog", ".mavlink")
CAN_SUFFIXES = (".log", ".asc", ".blf")
ULOG_SUFFIXES = (".ulg",)
DATAFLASH_SUFFIXES = (".bin",)


@dataclass(frozen=True, slots=True)
class ReplayConfig:
    """``servoid replay`` settings. ``speed`` None = as fast as possible."""

    file: Path
    mapping: Path
    speed: float | None
    zenoh_config: zenoh.Config = field(compare=False, repr=False)
    driver_id: str
    bundle: bool = False

    @classmethod
    def from_args(cls, argv: list[str] | None) -> "ReplayConfig":
        p = CommandParser(prog=PROG, description="replay a .tlog / .ulg / .bin / CAN log onto zenoh as a live "
                                                 "driver would")
        p.add_argument("file", type=Path, help="MAVLink telemetry log (.tlog), PX4 ULog (.ulg), ArduPilot DataFlash "
                                               "log (.bin) or CAN log (.log, .asc, .blf)")
        p.add_argument("--mapping", type=Path, required=True, help="mapping TOML")
        pace = p.add_mutually_exclusive_group()
        pace.add_argument("--speed", type=float, default=1.0, help="multiple of real time [1]")
        pace.add_argument("--as-fast-as-possible", action="store_true", help="do not wait between records")
        p.add_argument("--driver-id", default=None, help="liveliness id [replay-<file stem>]")
        add_publish_arguments(p)
        add_bus_arguments(p)
        args = p.parse_args(argv)
        if not args.as_fast_as_possible and not (math.isfinite(args.speed) and args.speed > 0):
            raise UsageError(f"--speed must be a positive number, got {args.speed:g}")
        driver_id = args.driver_id or _sanitise(f"replay-{args.file.stem}")
        try:
            check_name(driver_id, "--driver-id")
            zconf = config_from_args(args)
        except DataShapeError as exc:
            raise UsageError(str(exc)) from None
        return cls(args.file, args.mapping, None if args.as_fast_as_possible else args.speed, zconf, driver_id,
                   args.bundle)


def _sanitise(name: str) -> str:
    return "".join(c if c.isalnum() or c in "_-" else "_" for c in name)[:64]


def main(argv: list[str] | None = None) -> int:
    """``servoid replay`` — see the module docstring for the exit statuses."""
    config = configure(PROG, ReplayConfig.from_args, argv)
    if isinstance(config, int):
        return config
    suffix = config.file.suffix.lower()
    if not config.file.is_file():
        return _failure(f"{config.file}: no such file", 2)
    if suffix in CAN_SUFFIXES:
        return _replay_can(config)
    if suffix in ULOG_SUFFIXES + DATAFLASH_SUFFIXES:
        return _replay_field_log(config, open_ulog if suffix in ULOG_SUFFIXES else open_dataflash)
    if suffix not in MAVLINK_SUFFIXES:
        known = MAVLINK_SUFFIXES + ULOG_SUFFIXES + DATAFLASH_SUFFIXES + CAN_SUFFIXES
        return _failure(f"{config.file}: unknown log type {suffix or '(none)'!r}; expected {', '.join(known)}", 2)
    try:
        decoder = LinkDecoder(build_streams(load_mapping(config.mapping)))
        scan = TlogScan()
        records = read_records(config.file, scan)
    except (DataShapeError, DataFileError) as exc:
        return _failure(str(exc), 2)
    return _run(config, lambda publisher, stop: _replay_tlog(config, decoder, records, scan, publisher, stop),
                describe=describe_publishing(PROG, (s.mapping for s in decoder.streams), config.zenoh_config,
                                             config.driver_id, bundle=config.bundle))


def _replay_tlog(config, decoder, records, scan, publisher, stop) -> ReplayReport:
    report = publish_records(records, decoder, publisher, speed=config.speed, stop=stop)
    return dataclasses.replace(report, scan={
        "skipped_bytes": scan.skipped_bytes, "truncated_bytes": scan.truncated_bytes,
        "messages": decoder.counters.messages, "bad_packets": dict(decoder.counters.bad_packets)})


def _replay_can(config: ReplayConfig) -> int:
    from servoid.drivers.files.canlog import replay_can_log  # python-can and dronecan, for CAN logs only

    try:
        mapping = load_mapping(config.mapping)
    except DataShapeError as exc:
        return _failure(str(exc), 2)

    def replay(publisher: BusPublisher, stop: threading.Event) -> dict:
        return replay_can_log(config.file, mapping, publisher, speed=config.speed, stop=stop)

    return _run(config, replay, describe=[])


def _replay_field_log(config: ReplayConfig, open_log) -> int:
    """A ULog or DataFlash log: resolved (and read) before the session opens, so a bad mapping costs no bus."""
    try:
        mapping = load_mapping(config.mapping)
        log = open_log(config.file, mapping)
    except (DataShapeError, DataFileError) as exc:
        return _failure(str(exc), 2)

    def replay(publisher: BusPublisher, stop: threading.Event) -> ReplayReport:
        return publish_field_log(log, publisher, speed=config.speed, stop=stop)

    return _run(config, replay, describe=describe_publishing(PROG, mapping.actuators, config.zenoh_config,
                                                             config.driver_id, bundle=config.bundle))


def _run(config: ReplayConfig, replay, *, describe: list[str]) -> int:
    """Open the session, run ``replay(publisher, stop)`` (SIGINT/SIGTERM set ``stop``), report."""
    pace = "as fast as possible" if config.speed is None else f"{config.speed:g}x real time"
    stop = threading.Event()
    with stop_on_signals(stop):
        try:
            session = open_session(config.zenoh_config)
        except zenoh.ZError as exc:
            return _failure(f"cannot open the zenoh session ({exc})", 1)
        with session:
            publisher = BusPublisher(session, config.driver_id, bundle=config.bundle)
            try:
                print(f"{PROG}: replaying {config.file} ({config.file.stat().st_size} bytes), {pace}", flush=True)
                for line in describe:
                    print(line, flush=True)
                report = replay(publisher, stop)
            except (DataShapeError, DataFileError) as exc:
                return _failure(str(exc), 2)
            finally:
                publisher.close()
    _print_report(report)
    return 0


def _failure(message: str, status: int) -> int:
    usage_failure(PROG, message)
    return status


def _print_report(report) -> None:
    if isinstance(report, ReplayReport):
        print(f"{PROG}: {'stopped' if report.stopped else 'done'}: {report.records} records, "
              f"{report.log_span_s:.3f} s of log in {report.wall_s:.2f} s, published {report.batches} batches "
              f"({report.samples} samples)", flush=True)
        print(f"{PROG}: summary {report.to_json()}", flush=True)
    else:
        print(f"{PROG}: summary {json.dumps(report, sort_keys=True, default=str)}", flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
