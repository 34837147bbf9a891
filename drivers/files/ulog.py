"""Offline and replay input: a PX4 ULog (``.ulg``) + mapping → batches or identifier-ready signals.

Selectors name a topic and a field as pyulog flattens it (docs/contracts.md):
``vehicle_rates_setpoint.roll``, ``actuator_controls_0.control[0]``, ``vehicle_angular_velocity.xyz[0]``,
``esc_status.esc[0].esc_rpm``, with ``[multi_id=k]`` for one instance of a multi-instance topic
(``actuator_outputs[multi_id=1].output[0]``; without it, instance 0). Older and newer PX4 topic
sets are just different names (``vehicle_attitude.rollspeed`` before ``vehicle_angular_velocity``).

* Selectors are checked against the log's formats before its data are read; a topic or field the
  log does not have is a :class:`~servoid.drivers.mapping.MappingError` naming the selector and
  listing what the log has. Only the mapped topics' data are kept.
* Clock: each topic's own ``timestamp`` (µs since boot), so channels of different topics share it.
* Dropouts: every dropout record of the log ends the segments of every actuator (the data after it
  start a new segment); gaps longer than the mapping's ``max_gap_s`` do so by themselves.
* Damage: pyulog reads past corrupted records (the status counts ``bad_packets.corrupt``); a file it
  cannot read at all is a :class:`~servoid.edge.ulog.UlogError`, one line.
"""

from __future__ import annotations

from pathlib import Path

from servoid.core.signals import Signals
from servoid.edge.ulog import UlogError, UlogLog, UlogSchema, read_ulog

from servoid.drivers.files.fieldlog import ActuatorChannels, Channel, FieldLog, listing, read_field_log
from servoid.drivers.mapping import Mapping, MappingError, Selector, load_mapping, select_actuators
from servoid.drivers.stream import signals_from_batches

__all__ = ["UlogError", "load_ulog_signals", "open_ulog", "read_ulog_batches"]


def _address(selector: Selector, where: str) -> tuple[str, int, str]:
    """``(topic, multi_id, flattened field)`` of a ULog selector."""
    if selector.name is not None:
        raise MappingError(f"{where}: {selector.text!r}: ULog fields are topic.field, not MSG:NAME")
    if selector.instance is not None:
        raise MappingError(f"{where}: {selector.text!r}: ULog selects a topic instance with [multi_id=k]")
    if selector.filter_field not in (None, "multi_id"):
        raise MappingError(f"{where}: {selector.text!r}: ULog filters only by [multi_id=k], "
                           f"not [{selector.filter_field}=…]")
    topic, _, prefix = selector.message.partition(".")  # topic names have no dots; nested struct fields do
    path = f"{prefix}.{selector.path}" if prefix else selector.path
    return topic, selector.filter_value or 0, path


def _check(selector: Selector, schema: UlogSchema, where: str) -> str:
    topic, _, path = _address(selector, where)
    fields = schema.fields.get(topic)
    if fields is None:
        raise MappingError(f"{where}: {selector.text!r}: the log has no topic {topic!r} "
                           f"(topics: {listing(schema.topics)})")
    if path not in fields or path == "timestamp":
        arrays = sorted({f.split("[")[0] for f in fields if "[" in f})
        hint = f"; arrays need an index: {listing(f'{a}[i]' for a in arrays)}" if selector.index is None and (
            path in arrays) else ""
        raise MappingError(f"{where}: {selector.text!r}: topic {topic} has no field {path!r} "
                           f"(fields: {listing(f for f in fields if f != 'timestamp')}{hint})")
    return topic


def _channel(selector: Selector, log: UlogLog, where: str) -> Channel:
    topic, multi_id, path = _address(selector, where)
    data = log.topic(topic, multi_id)
    if data is None:
        ids = log.multi_ids(topic)
        raise MappingError(f"{where}: {selector.text!r}: topic {topic} "
                           + (f"has no instance multi_id={multi_id} (instances: {listing(ids)})" if ids
                              else "is in the log's formats but logged no data"))
    if path not in data.fields:
        raise MappingError(f"{where}: {selector.text!r}: field {path} of {topic} is not a number")
    return Channel.of(selector, f"{topic}[{multi_id}]", data.t_us, data.fields[path])


def open_ulog(path: str | Path, mapping: Mapping) -> FieldLog:
    """Read the mapped topics of a ULog and resolve every selector of ``mapping`` (see the module).

    Raises
    ------
    MappingError — a selector the log cannot satisfy (named, with what the log has).
    UlogError — the file is missing or not a readable ULog.
    """
    where = {a: f"{mapping.source}: {a.vehicle}/{a.name}" for a in mapping.actuators}

    def topics(schema: UlogSchema) -> set[str]:
        return {_check(s, schema, where[a]) for a in mapping.actuators for s in a.selectors}

    log = read_ulog(path, topics)
    actuators = tuple(ActuatorChannels(a, tuple(_channel(s, log, where[a]) for s in a.selectors))
                      for a in mapping.actuators)
    return FieldLog(str(path), "ulog", actuators, tuple(d.t_us for d in log.dropouts),
                    {"corrupt": 1} if log.corrupt else {},
                    {"dropouts": len(log.dropouts), "dropout_ms": sum(d.duration_ms for d in log.dropouts)})


def read_ulog_batches(path: str | Path, mapping: Mapping):
    """Every batch of a ULog per ``(vehicle, actuator)``, and the counters (:func:`~.fieldlog.read_field_log`)."""
    return read_field_log(open_ulog(path, mapping))


def load_ulog_signals(path: str | Path, mapping_path: str | Path, actuator: str | None = None) -> Signals:
    """Signals of one mapped actuator (``vehicle/name`` or ``name``; default: the first) from a ULog."""
    mapping = select_actuators(load_mapping(mapping_path), actuator)
    batches, counters = read_ulog_batches(path, mapping)
    return signals_from_batches(mapping.actuators[0], next(iter(batches.values())), str(path), counters, UlogError)
