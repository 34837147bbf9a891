"""Offline identification input: a recorded log (``.tlog`` or CAN ``.log``/``.asc``/``.blf``) + mapping → Signals."""

from __future__ import annotations

from pathlib import Path

from servoid.core.errors import DataShapeError
from servoid.core.signals import Signals

from servoid.drivers.files.canlog import read_can_log
from servoid.drivers.files.tlog import load_tlog_signals
from servoid.drivers.mapping import load_mapping, select_actuators
from servoid.drivers.stream import signals_from_batches

CAN_LOG_SUFFIXES = (".log", ".asc", ".blf")


def load_log_signals(path: str | Path, mapping_path: str | Path, actuator: str | None = None) -> Signals:
    """Signals of one mapped actuator from a MAVLink tlog or a CAN log, by file suffix."""
    p = Path(path)
    if p.suffix.lower() == ".tlog":
        return load_tlog_signals(p, mapping_path, actuator)
    if p.suffix.lower() in CAN_LOG_SUFFIXES:
        mapping = select_actuators(load_mapping(mapping_path), actuator)
        batches, counters = read_can_log(p, mapping)
        return signals_from_batches(mapping.actuators[0], next(iter(batches.values())), str(p), counters)
    raise DataShapeError(f"{p}: not a recorded log (.tlog, {', '.join(CAN_LOG_SUFFIXES)})")
