"""Offline identification input: a recorded log (``.tlog``, PX4 ``.ulg``, ArduPilot DataFlash ``.bin`` or CAN
``.log``/``.asc``/``.blf``) + mapping → Signals."""

from __future__ import annotations

from pathlib import Path

from servoid.core.errors import DataShapeError
from servoid.core.signals import Signals

from servoid.drivers.files.canlog import read_can_log
from servoid.drivers.files.dataflash import load_dataflash_signals
from servoid.drivers.files.tlog import load_tlog_signals
from servoid.drivers.files.ulog import load_ulog_signals
from servoid.drivers.mapping import load_mapping, select_actuators
from servoid.drivers.stream import signals_from_batches

CAN_LOG_SUFFIXES = (".log", ".asc", ".blf")
ULOG_SUFFIXES = (".ulg",)
DATAFLASH_SUFFIXES = (".bin",)


def load_log_signals(path: str | Path, mapping_path: str | Path, actuator: str | None = None) -> Signals:
    """Signals of one mapped actuator from a MAVLink tlog, a ULog, a DataFlash log or a CAN log, by file suffix."""
    p = Path(path)
    if p.suffix.lower() == ".tlog":
        return load_tlog_signals(p, mapping_path, actuator)
    if p.suffix.lower() in ULOG_SUFFIXES:
        return load_ulog_signals(p, mapping_path, actuator)
    if p.suffix.lower() in DATAFLASH_SUFFIXES:
        return load_dataflash_signals(p, mapping_path, actuator)
    if p.suffix.lower() in CAN_LOG_SUFFIXES:
        mapping = select_actuators(load_mapping(mapping_path), actuator)
        batches, counters = read_can_log(p, mapping)
        return signals_from_batches(mapping.actuators[0], next(iter(batches.values())), str(p), counters)
    known = (".tlog", *ULOG_SUFFIXES, *DATAFLASH_SUFFIXES, *CAN_LOG_SUFFIXES)
    raise DataShapeError(f"{p}: not a recorded log ({', '.join(known)})")
