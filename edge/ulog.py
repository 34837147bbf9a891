"""PX4 ULog files through pyulog: topics, their flattened fields as numpy arrays, dropouts.

:func:`read_ulog` parses a log once and keeps only the topics asked for, but lists every topic the
log subscribes (so an error can say what the log has). Field names are pyulog's flattening of the
topic's format: ``rollspeed``, ``xyz[0]``, ``control[3]``, ``esc[0].esc_rpm``; ``timestamp`` is the
topic's own clock (µs since boot). Padding fields are dropped.

What pyulog does that this wrapper undoes (docs/dependencies.md):

* it prints warnings and corruption notices on stdout — they are captured here (stdout is the
  ``--json`` channel of ``servoid identify``), and its corruption flag is returned instead;
* it raises assorted exceptions on hostile bytes (``ULogException``, ``struct.error``,
  ``RecursionError`` for a format that contains itself, …) — every one becomes a :class:`UlogError`;
* it flattens nested formats eagerly, so a few hundred bytes of formats nesting 65535-element
  arrays would expand to billions of fields — the formats are sized from the header before the
  data are read, and a log whose formats flatten beyond :data:`MAX_FIELDS` is refused.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pyulog import ULog

from servoid.core.errors import DataFileError

#: A topic format flattening to more fields than this is refused (PX4's largest have a few hundred).
MAX_FIELDS = 65_536
#: Longest error text echoed from pyulog.
_DETAIL = 120


class UlogError(DataFileError):
    """A ULog file that cannot be read (the message names the file)."""


@dataclass(frozen=True, slots=True, eq=False)
class UlogTopic:
    """One topic instance: ``t_us`` (its ``timestamp``, int64 µs since boot) and its numeric fields."""

    name: str
    multi_id: int
    t_us: np.ndarray
    fields: Mapping[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.t_us)


@dataclass(frozen=True, slots=True)
class UlogDropout:
    """Data the logger lost: after ``t_us`` (the last stamp written before it), for ``duration_ms``."""

    t_us: int
    duration_ms: int


@dataclass(frozen=True, slots=True, eq=False)
class UlogLog:
    """What :func:`read_ulog` read.

    subscribed : every topic name the log subscribes, sorted (with data or not, read or not);
    topics : the topic instances read that hold data; corrupt : pyulog met damaged data (and skipped it).
    """

    path: str
    start_us: int
    last_us: int
    subscribed: tuple[str, ...]
    topics: tuple[UlogTopic, ...]
    dropouts: tuple[UlogDropout, ...]
    corrupt: bool

    def multi_ids(self, name: str) -> tuple[int, ...]:
        return tuple(sorted(t.multi_id for t in self.topics if t.name == name))

    def topic(self, name: str, multi_id: int = 0) -> UlogTopic | None:
        return next((t for t in self.topics if t.name == name and t.multi_id == multi_id), None)

    @property
    def messages(self) -> int:
        """Data records of the topics read."""
        return sum(len(t) for t in self.topics)


@dataclass(frozen=True, slots=True, eq=False)
class UlogSchema:
    """The formats a log defines, as pyulog will flatten them: format name → field names (padding left
    out); ``nested``: formats that are a field type of another (``esc_report`` in ``esc_status``)."""

    path: str
    fields: Mapping[str, tuple[str, ...]]
    nested: frozenset[str] = frozenset()

    @property
    def topics(self) -> tuple[str, ...]:
        """The formats that are not only a part of others, sorted: what a selector can name."""
        return tuple(sorted(set(self.fields) - self.nested))


class _Subscriptions:
    """The ``message_name_filter_list`` handed to pyulog: keeps the wanted topics, remembers every name asked."""

    def __init__(self, wanted: Iterable[str] | None):
        self.wanted = None if wanted is None else frozenset(wanted)
        self.seen: set[str] = set()

    def __contains__(self, name) -> bool:
        self.seen.add(str(name))
        return self.wanted is None or name in self.wanted


def read_ulog(path: str | Path, select: Callable[[UlogSchema], Iterable[str]] | None = None) -> UlogLog:
    """Parse the ULog at ``path``, keeping the data of the topics ``select(schema)`` names (None: all).

    ``select`` sees the formats before any data is read (and may raise, e.g. for a selector the log
    cannot have); the data are then read in one pass.

    Raises
    ------
    UlogError — missing, empty, not a ULog, or damaged beyond what pyulog reads (one line).
    """
    p = Path(path)
    if not p.is_file():
        raise UlogError(f"{p}: no such file")
    schema = read_ulog_schema(p)
    if not schema.fields:
        raise UlogError(f"{p}: the log defines no topics (cut in its header or definitions?)")
    wanted = _Subscriptions(None if select is None else select(schema))
    ulog = _parse(p, lambda f: ULog(f, wanted))
    read = []
    for data in ulog.data_list:
        stamps = data.data.get("timestamp")
        if stamps is None:
            continue
        fields = {name: values for name, values in data.data.items()
                  if name != "timestamp" and not _is_padding(name) and values.dtype.kind in "biuf"}
        read.append(UlogTopic(data.name, int(data.multi_id), stamps.astype(np.int64), fields))
    return UlogLog(str(p), int(ulog.start_timestamp), int(ulog.last_timestamp), tuple(sorted(wanted.seen)),
                   tuple(read), tuple(UlogDropout(int(d.timestamp), int(d.duration)) for d in ulog.dropouts),
                   bool(ulog.file_corruption))


def read_ulog_schema(path: str | Path) -> UlogSchema:
    """The formats of a ULog's definitions section, flattened; refuses formats that would flatten
    beyond :data:`MAX_FIELDS` (or contain themselves)."""
    p = Path(path)
    if not p.is_file():
        raise UlogError(f"{p}: no such file")
    formats = _parse(p, lambda f: ULog(f, [], parse_header_only=True)).message_formats
    sizes: dict[str, int] = {}

    def size(name: str, depth: int) -> int:
        if name in sizes:
            return sizes[name]
        if depth > 32:
            raise UlogError(f"{p}: format {name[:40]!r} nests deeper than 32 levels (or contains itself)")
        total = 0
        for type_name, array_size, _ in formats[name].fields:
            inner = size(type_name, depth + 1) if type_name in formats else 1
            total += inner * max(array_size, 1)
            if total > MAX_FIELDS:
                raise UlogError(f"{p}: format {name[:40]!r} flattens to more than {MAX_FIELDS} fields")
        sizes[name] = total
        return total

    for name in formats:
        size(name, 0)
    nested = frozenset(t for f in formats.values() for t, _, _ in f.fields if t in formats)
    return UlogSchema(str(p), {name: tuple(_flatten(formats, name, "")) for name in formats}, nested)


def _flatten(formats, type_name: str, prefix: str) -> Iterator[str]:
    """Field names as pyulog's ``_parse_nested_type`` builds them (sizes checked before)."""
    for field_type, array_size, name in formats[type_name].fields:
        if _is_padding(name):
            continue
        names = [f"{prefix}{name}[{i}]" for i in range(array_size)] if array_size > 0 else [f"{prefix}{name}"]
        for full in names:
            if field_type in formats:
                yield from _flatten(formats, field_type, full + ".")
            else:
                yield full


def _is_padding(name: str) -> bool:
    return "._padding" in f".{name}"


def _parse(p: Path, parse):
    """Run ``parse(file)`` (pyulog) with its prints captured and its exceptions turned into :class:`UlogError`;
    the file is opened (and always closed) here: pyulog leaves the files it opens open when it raises."""
    try:
        with open(p, "rb") as f:
            if not f.read(1):
                raise UlogError(f"{p}: empty file, not a ULog")
            f.seek(0)
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                return parse(f)
    except UlogError:
        raise
    except OSError as exc:
        raise UlogError(f"{p}: cannot read ULog ({exc.strerror or exc})") from None
    except Exception as exc:  # pyulog raises whatever its parsing hits on damaged bytes
        detail = " ".join(str(exc).split())[:_DETAIL] or type(exc).__name__
        raise UlogError(f"{p}: not a readable ULog ({detail})") from None
