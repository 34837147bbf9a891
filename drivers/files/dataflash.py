"""Offline and replay input: an ArduPilot DataFlash log (``.bin``) + mapping → batches or signals.

Selectors name a message and a column as the log's ``FMT`` records define them (docs/contracts.md):
``RATE.RDes``, ``RATE.R``, ``RATE.ROut``, ``SIDD.Targ``; older message sets are just other names
(``PIDR.Des``, ``IMU2.GyrX``). A multi-instance message takes the instance in brackets, ``ESC[0].RPM``,
``CSRV[1].Pos``: the instance column is the one FMTU marks (``ESC.Instance``, ``CSRV.Id``), else the
first integer column of :data:`INSTANCE_COLUMNS` the message has; ``ESC[Instance=0].RPM`` names the
column itself.
Values are scaled as DFReader scales them (centi-degrees ``c``/``C``/``e``/``E`` × 0.01, ``L`` × 1e-7).

* Selectors are checked against the log's formats before any message is decoded: an unknown message
  or column is a :class:`~servoid.drivers.mapping.MappingError` naming the selector and listing what
  the log has. A message with several instances and no ``[k]`` is refused too (their samples would
  interleave on one channel).
* Clock: each message's own ``TimeUS`` (µs since boot; ``TimeMS`` × 1000 in logs that old).
* Gaps longer than the mapping's ``max_gap_s`` start a new segment (the aligner). Bytes between
  messages that do not parse are skipped and counted (``skipped_bytes``); a file DFReader cannot
  index at all is a :class:`~servoid.edge.dataflash.DataflashError`, one line.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from servoid.core.signals import Signals
from servoid.edge.dataflash import DataflashError, DataflashFormat, DataflashLog, read_dataflash

from servoid.drivers.files.fieldlog import ActuatorChannels, Channel, FieldLog, listing, read_field_log
from servoid.drivers.mapping import Mapping, MappingError, Selector, load_mapping, select_actuators
from servoid.drivers.stream import signals_from_batches

__all__ = ["DataflashError", "load_dataflash_signals", "open_dataflash", "read_dataflash_batches"]

#: Instance columns of messages logged without FMTU (in this order of preference; integer columns only,
#: so that PIDR's float ``I`` term is never taken for one).
INSTANCE_COLUMNS = ("Instance", "Inst", "Id", "I")
_INTEGER = frozenset("bBhHiIqQM")


def _format(selector: Selector, formats, present, where: str) -> DataflashFormat:
    if selector.name is not None or selector.is_dronecan or selector.is_nested or selector.index is not None:
        raise MappingError(f"{where}: {selector.text!r}: DataFlash selectors are MSG.Column or MSG[instance].Column")
    fmt = formats.get(selector.message)
    if fmt is None or not fmt.count:
        only = ", only its format" if fmt is not None else ""
        raise MappingError(f"{where}: {selector.text!r}: the log has no {selector.message!r} message{only} "
                           f"(messages: {listing(present)})")
    if not fmt.decodable:
        raise MappingError(f"{where}: {selector.text!r}: the log's FMT record of {fmt.name} is malformed")
    if selector.field not in fmt.columns:
        raise MappingError(f"{where}: {selector.text!r}: {fmt.name} has no column {selector.field!r} "
                           f"(columns: {listing(fmt.numeric)})")
    if selector.field not in fmt.numeric:
        raise MappingError(f"{where}: {selector.text!r}: {fmt.name}.{selector.field} is text, not a number")
    if "TimeUS" not in fmt.columns and "TimeMS" not in fmt.columns:
        raise MappingError(f"{where}: {selector.text!r}: {fmt.name} has no TimeUS clock")
    return fmt


def _instance_column(selector: Selector, fmt: DataflashFormat, where: str) -> str | None:
    if selector.filter_field is not None:
        if selector.filter_field not in fmt.numeric:
            raise MappingError(f"{where}: {selector.text!r}: {fmt.name} has no number column "
                               f"{selector.filter_field!r} to select on")
        return selector.filter_field
    if selector.instance is None:
        return None
    column = _instance_of(fmt)
    if column is None:
        raise MappingError(f"{where}: {selector.text!r}: {fmt.name} has no instance column; older logs "
                           f"name instances apart (IMU2, ESC2, …)")
    return column


def _instance_of(fmt: DataflashFormat) -> str | None:
    """The instance column: the one FMTU marks, else the first integer column of :data:`INSTANCE_COLUMNS`."""
    if fmt.instance_field is not None:
        return fmt.instance_field
    kinds = dict(zip(fmt.columns, fmt.format))
    return next((c for c in INSTANCE_COLUMNS if c in fmt.numeric and kinds.get(c) in _INTEGER), None)


def _channel(selector: Selector, log: DataflashLog, where: str) -> Channel:
    fmt = log.formats[selector.message]
    messages = log.messages[fmt.name]
    column = _instance_column(selector, fmt, where)
    wanted = selector.filter_value if selector.filter_field is not None else selector.instance
    keep = np.ones(len(messages), bool)
    if column is not None:
        keep = messages.columns[column] == wanted
        if not keep.any():
            found = np.unique(messages.columns[column]).astype(np.int64)
            raise MappingError(f"{where}: {selector.text!r}: {fmt.name} has no {column} {wanted} "
                               f"(found: {listing(found)})")
    elif (inst := _instance_of(fmt)) is not None and len(found := np.unique(messages.columns[inst])) > 1:
        raise MappingError(f"{where}: {selector.text!r}: {fmt.name} has {len(found)} instances "
                           f"({inst} {listing(found.astype(np.int64))}): add [k]")
    source = fmt.name if column is None else f"{fmt.name}[{column}={wanted}]"
    return Channel.of(selector, source, messages.time_us[keep], messages.columns[selector.field][keep])


def open_dataflash(path: str | Path, mapping: Mapping) -> FieldLog:
    """Index a DataFlash log, resolve every selector of ``mapping`` and decode the mapped messages.

    Raises
    ------
    MappingError — a selector the log cannot satisfy (named, with what the log has).
    DataflashError — the file is missing or not a DataFlash log DFReader indexes.
    """
    where = {a: f"{mapping.source}: {a.vehicle}/{a.name}" for a in mapping.actuators}

    def names(formats) -> set[str]:
        present = sorted(n for n, f in formats.items() if f.count and n != "FMT")
        return {_format(s, formats, present, where[a]).name for a in mapping.actuators for s in a.selectors}

    log = read_dataflash(path, names)
    actuators = tuple(ActuatorChannels(a, tuple(_channel(s, log, where[a]) for s in a.selectors))
                      for a in mapping.actuators)
    return FieldLog(str(path), "dataflash", actuators, (), {},
                    {"skipped_bytes": log.skipped_bytes, "log_bytes": log.size})


def read_dataflash_batches(path: str | Path, mapping: Mapping):
    """Every batch of a DataFlash log per ``(vehicle, actuator)``, and the counters."""
    return read_field_log(open_dataflash(path, mapping))


def load_dataflash_signals(path: str | Path, mapping_path: str | Path, actuator: str | None = None) -> Signals:
    """Signals of one mapped actuator (``vehicle/name`` or ``name``; default: the first) from a DataFlash log."""
    mapping = select_actuators(load_mapping(mapping_path), actuator)
    batches, counters = read_dataflash_batches(path, mapping)
    return signals_from_batches(mapping.actuators[0], next(iter(batches.values())), str(path), counters,
                                DataflashError)
