"""The mapping file (TOML): which message fields are each actuator's ``r``, ``u`` and ``y``.

::

    [[actuator]]
    vehicle = "uav1"
    name = "roll"
    rate_hz = 100
    r = ["ATTITUDE_TARGET.body_roll_rate"]
    u = ["ACTUATOR_CONTROL_TARGET.controls[0]"]
    y = ["ATTITUDE.rollspeed"]
    # optional: system_id, component_id, max_gap_s, latency_s, hold = ["u"]
    # for the service given this file as --config (checked here, not used by the drivers):
    # template = "integrator-lag" (or "auto"), fixed = { delay = 0.0 }

Selector grammar (docs/contracts.md): ``MSG.field``, ``MSG.field[i]``, ``NAMED_VALUE_FLOAT:NAME``, the table
form ``{ sel = "SERVO_OUTPUT_RAW.servo1_raw", scale = 0.002, offset = -3.0 }`` (value·scale + offset),
DroneCAN selectors ``uavcan.equipment.actuator.Status[actuator_id=3].position``,
``uavcan.protocol.debug.KeyValue:SID_R``, and the named-field log forms: a PX4 ULog field as pyulog
flattens it, ``esc_status.esc[0].esc_rpm``, ``actuator_outputs[multi_id=1].output[0]``, and an ArduPilot
DataFlash instance, ``CSRV[1].Pos``. Parsing is pure; the drivers check selectors against their
message definitions (or the log's own schema) and name the selector in any error.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

from servoid.core.errors import DataShapeError
from servoid.core.physical import check_template
from servoid.core.wire import MIN_RATE_HZ, SampleBatch, check_name
from servoid.edge.documents import DocumentError, loads_toml, read_text

ROLES = ("r", "u", "y")
_FIELD = re.compile(r"^(?P<msg>[A-Za-z_][A-Za-z0-9_.]*?)(?:\[(?P<key>[A-Za-z_][A-Za-z0-9_]*)=(?P<kval>-?\d+)\])?"
                    r"\.(?P<field>[A-Za-z_][A-Za-z0-9_]*)(?:\[(?P<index>\d+)\])?$")
_NAMED = re.compile(r"^(?P<msg>[A-Za-z_][A-Za-z0-9_.]*):(?P<name>[^\s\[\]]{1,64})$")
_IDENT = r"[A-Za-z_][A-Za-z0-9_]*"
# Named-field logs: an instance ``MSG[k]`` and nested paths ``field[i].sub`` (tried after _FIELD, whose
# lazy dotted message name would otherwise swallow DroneCAN type names).
_PATH = re.compile(rf"^(?P<msg>{_IDENT})(?:\[(?:(?P<key>{_IDENT})=(?P<kval>-?[0-9]+)|(?P<inst>[0-9]+))\])?"
                   rf"\.(?P<path>(?P<field>{_IDENT})(?:\[(?P<index>[0-9]+)\])?(?:\.{_IDENT}(?:\[[0-9]+\])?)*)$")
#: Digits beyond this in an index, instance or filter value are not a number a log can hold.
_MAX_DIGITS = 20


class MappingError(DataShapeError):
    """A mapping file or selector that cannot be used; the message names the file and selector."""


@dataclass(frozen=True, slots=True)
class Selector:
    """One signal source.

    ``message`` (MAVLink name, DroneCAN full type name, ULog topic or DataFlash message), ``field``
    and optional array ``index``; or ``name`` for keyed messages (``NAMED_VALUE_FLOAT:NAME``,
    ``…KeyValue:KEY``); optional ``filter_field = filter_value`` (``[actuator_id=3]``,
    ``[multi_id=1]``) or ``instance`` (``CSRV[1]``). ``path`` is the whole field part as named-field
    logs flatten it (``xyz[0]``, ``esc[0].esc_rpm``). Value = raw·``scale`` + ``offset``.
    """

    text: str
    message: str
    field: str | None = None
    index: int | None = None
    name: str | None = None
    filter_field: str | None = None
    filter_value: int | None = None
    scale: float = 1.0
    offset: float = 0.0
    instance: int | None = None
    path: str | None = None

    @property
    def is_dronecan(self) -> bool:
        return "." in self.message

    @property
    def is_nested(self) -> bool:
        """A path into an array of structs (``esc[0].esc_rpm``): named-field logs only."""
        return self.path is not None and "." in self.path

    @property
    def log_only(self) -> str | None:
        """Why a message decoder (MAVLink, DroneCAN) cannot read this selector, or None if it can."""
        if self.instance is not None:
            return "an instance [k] selects a DataFlash message instance"
        if self.is_nested:
            return "a nested field path is a PX4 ULog field"
        return None

    def apply(self, raw: float) -> float:
        return raw * self.scale + self.offset


@dataclass(frozen=True, slots=True)
class ActuatorMapping:
    vehicle: str
    name: str
    rate_hz: float
    r: tuple[Selector, ...]
    u: tuple[Selector, ...]
    y: tuple[Selector, ...]
    system_id: int | None = None
    component_id: int | None = None
    max_gap_s: float = 0.1
    latency_s: float = 0.05
    hold: tuple[str, ...] = ()

    @property
    def selectors(self) -> tuple[Selector, ...]:
        """All channels in wire order ``r | u | y``."""
        return self.r + self.u + self.y

    def batch(self, segment_id: int, seq: int, t_us, values) -> SampleBatch:
        """A sample batch of this actuator from aligned ``values (n, r|u|y)``."""
        return SampleBatch(self.vehicle, self.name, segment_id, seq, self.rate_hz, t_us, values, len(self.r),
                           len(self.u))


@dataclass(frozen=True, slots=True)
class Mapping:
    actuators: tuple[ActuatorMapping, ...]
    source: str = "<string>"


def parse_selector(entry, where: str) -> Selector:
    """A selector from a string or ``{sel, scale, offset}`` table."""
    scale, offset = 1.0, 0.0
    if isinstance(entry, dict):
        unknown = set(entry) - {"sel", "scale", "offset"}
        if unknown or "sel" not in entry:
            raise MappingError(f"{where}: a selector table needs 'sel' and optional 'scale', 'offset' "
                               f"(got keys {sorted(entry)})")
        try:
            scale, offset = float(entry.get("scale", 1.0)), float(entry.get("offset", 0.0))
        except (TypeError, ValueError, OverflowError):
            raise MappingError(f"{where}: scale and offset must be numbers") from None
        if not (math.isfinite(scale) and math.isfinite(offset)):
            raise MappingError(f"{where}: scale and offset must be finite")
        entry = entry["sel"]
    if not isinstance(entry, str):
        raise MappingError(f"{where}: a selector must be a string or a table, got {type(entry).__name__}")
    text = entry.strip()
    m = _NAMED.match(text)
    if m:
        return Selector(text, m["msg"], name=m["name"], scale=scale, offset=offset)
    m = _FIELD.match(text) or _PATH.match(text)
    groups = m.groupdict() if m else {}
    if any(len(digits) > _MAX_DIGITS for g in ("index", "kval", "inst", "path")
           for digits in re.findall(r"\d+", groups.get(g) or "")):
        raise MappingError(f"{where}: selector {_shown(text)} has an index or filter value too long to be a number")
    if m:
        index = None if m["index"] is None else int(m["index"])
        path = groups.get("path") or (m["field"] if index is None else f"{m['field']}[{index}]")
        return Selector(text, m["msg"], field=m["field"], index=index,
                        filter_field=m["key"], filter_value=None if m["kval"] is None else int(m["kval"]),
                        scale=scale, offset=offset, instance=None if groups.get("inst") is None else int(m["inst"]),
                        path=path)
    raise MappingError(f"{where}: selector {_shown(text)} is not MSG.field, MSG.field[i], MSG:NAME, "
                       "TYPE[key=value].field, MSG[k].field or topic.field[i].sub")


def _shown(value, limit: int = 60) -> str:
    """``repr(value)``, shortened: an error message echoes hostile input without growing with it."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}… ({len(text)} characters)"


def _finite_float(value) -> bool:
    """A number that is finite as a float (an integer too large for a float is not)."""
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def _number(table: dict, key: str, default, where: str, *, minimum: float = 0.0, integer: bool = False):
    value = table.get(key, default)
    if value is None:
        return None
    ok = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok or not _finite_float(value) or value < minimum:
        raise MappingError(f"{where}: {key} must be a {'whole ' if integer else ''}number >= {minimum}, "
                           f"got {_shown(value)}")
    return value


#: Keys of an actuator table that only ``servoid serve --config`` uses (docs/contracts.md); the drivers
#: check them, so that a mapping they accept is one the service accepts, and otherwise ignore them.
SERVICE_KEYS = ("template", "fixed")


def _check_service_keys(table: dict, where: str) -> None:
    template, fixed = table.get("template"), table.get("fixed", {})
    if not isinstance(fixed, dict) or not all(
            isinstance(k, str) and len(k) <= 64 and not isinstance(v, bool) and isinstance(v, (int, float))
            and _finite_float(v) for k, v in fixed.items()):
        raise MappingError(f"{where}: fixed must be a table of parameter = finite number, e.g. {{ delay = 0.0 }}, "
                           f"got {_shown(fixed)}")
    if "template" not in table:  # fixed alone names parameters of the service's template, checked there
        return
    try:
        check_template(template, fixed)
    except DataShapeError as exc:
        raise MappingError(f"{where}: {exc}") from None


def _actuator(table, where: str) -> ActuatorMapping:
    if not isinstance(table, dict):
        raise MappingError(f"{where}: each [[actuator]] must be a table")
    known = {"vehicle", "name", "rate_hz", *ROLES, "system_id", "component_id", "max_gap_s", "latency_s", "hold",
             *SERVICE_KEYS}
    unknown = set(table) - known
    if unknown:
        raise MappingError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
    for key in ("vehicle", "name", "rate_hz", *ROLES):
        if key not in table:
            raise MappingError(f"{where}: missing key {key!r}")
    try:
        vehicle, name = check_name(table["vehicle"], "vehicle"), check_name(table["name"], "name")
    except DataShapeError as exc:
        raise MappingError(f"{where}: {exc}") from None
    where = f"{where} ({vehicle}/{name})"
    roles = {}
    for role in ROLES:
        entries = table[role]
        if isinstance(entries, (str, dict)):
            entries = [entries]
        if not isinstance(entries, list) or not entries:
            raise MappingError(f"{where}: {role} must be a non-empty list of selectors")
        roles[role] = tuple(parse_selector(e, f"{where} {role}[{i}]") for i, e in enumerate(entries))
    hold = table.get("hold", [])
    if not isinstance(hold, list) or not all(isinstance(h, str) for h in hold) or not set(hold) <= set(ROLES):
        raise MappingError(f"{where}: hold must be a list of roles among {ROLES}")
    _check_service_keys(table, where)
    rate = _number(table, "rate_hz", None, where, minimum=MIN_RATE_HZ)
    if rate > 100_000:
        raise MappingError(f"{where}: rate_hz must be in [{MIN_RATE_HZ:g}, 100000], got {rate}")
    return ActuatorMapping(vehicle, name, float(rate), roles["r"], roles["u"], roles["y"],
                           _number(table, "system_id", None, where, integer=True),
                           _number(table, "component_id", None, where, integer=True),
                           float(_number(table, "max_gap_s", 0.1, where, minimum=1e-6)),
                           float(_number(table, "latency_s", 0.05, where)), tuple(hold))


def parse_mapping(text: str, source: str = "<string>") -> Mapping:
    """Parse mapping TOML text; errors name ``source`` and the offending actuator/selector."""
    try:
        doc = loads_toml(text, source)
    except DocumentError as exc:  # not TOML, or nested past the bound
        raise MappingError(str(exc)) from None
    actuators = doc.get("actuator")
    if not isinstance(actuators, list) or not actuators:
        raise MappingError(f"{source}: no [[actuator]] tables")
    unknown = set(doc) - {"actuator"}
    if unknown:
        raise MappingError(f"{source}: unknown top-level key(s) {', '.join(sorted(unknown))}")
    parsed = tuple(_actuator(t, f"{source}: actuator {i + 1}") for i, t in enumerate(actuators))
    seen = set()
    for a in parsed:
        if (a.vehicle, a.name) in seen:
            raise MappingError(f"{source}: actuator {a.vehicle}/{a.name} is mapped twice")
        seen.add((a.vehicle, a.name))
    return Mapping(parsed, source)


def load_mapping(path: str | Path) -> Mapping:
    p = Path(path)
    try:
        text = read_text(p, "mapping file")  # a regular file of bounded size (a FIFO would block)
    except DocumentError as exc:
        raise MappingError(str(exc)) from None
    return parse_mapping(text, str(p))


def select_actuators(mapping: Mapping, actuator: str | None) -> Mapping:
    """The mapping restricted to one actuator (``vehicle/name`` or ``name``; None: the first)."""
    chosen = [a for a in mapping.actuators
              if actuator is None or actuator in (a.name, f"{a.vehicle}/{a.name}")][:1]
    if not chosen:
        names = ", ".join(f"{a.vehicle}/{a.name}" for a in mapping.actuators)
        raise DataShapeError(f"{mapping.source}: no actuator {actuator!r}; mapped: {names}")
    return Mapping(tuple(chosen), mapping.source)
