"""ArduPilot DataFlash logs (``.bin``) through pymavlink's ``DFReader``: formats, and columns as numpy arrays.

``DFReader_binary`` indexes the log (the offset of every message, per type, and the formats of the
``FMT`` records, with the instance field FMTU marks with ``#``); :func:`read_dataflash` then decodes
the asked message types in bulk from those offsets with the formats' own struct layout, scaled as
DFReader scales them (``c``/``C``/``e``/``E`` × 0.01, ``L`` × 1e-7) — a message at a time through
DFReader's Python parser would cost seconds per megabyte. Text and array columns are left out.

What DFReader does that this wrapper undoes (docs/dependencies.md):

* it prints parse problems on stdout and stderr ("bad header", "Skipped … bad bytes", struct errors),
  its C indexer one line per skipped byte straight to file descriptor 2 — silenced here while it
  runs (stdout is the ``--json`` channel of ``servoid identify``, stderr its one error line); bytes
  no indexed message covers are counted instead (``skipped_bytes``);
* it raises whatever its parser hits on hostile bytes (a bare ``Exception`` for an unknown format
  character, ``RecursionError`` after many unparsable messages in a row, ``ValueError`` for an empty
  file) — every one becomes a :class:`DataflashError`;
* a format whose ``FMT`` length disagrees with its column types cannot be decoded: such a type is
  listed (``bad_formats``) and never read.

Import order: pymavlink is imported through :mod:`servoid.edge.mavlink`, which sets MAVLink 2 first.
"""

from __future__ import annotations

import contextlib
import io
import os
import struct
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from servoid.core.errors import DataFileError
from servoid.edge.mavlink import DFReader

#: struct character (as DFReader's FORMAT_TO_STRUCT spells a column) → numpy little-endian type.
_NUMPY = {"b": "i1", "B": "u1", "h": "<i2", "H": "<u2", "i": "<i4", "I": "<u4", "q": "<i8", "Q": "<u8",
          "f": "<f4", "d": "<f8", "e": "<f2"}
#: Messages decoded per gather step (bounds the index array to a few MB whatever the log size).
_CHUNK = 16_384
_DETAIL = 120


class DataflashError(DataFileError):
    """A DataFlash log that cannot be read (the message names the file)."""


@dataclass(frozen=True, slots=True)
class DataflashFormat:
    """One message type as its ``FMT`` record defines it; ``instance_field`` as FMTU marks it (or None)."""

    type_id: int
    name: str
    columns: tuple[str, ...]
    format: str
    instance_field: str | None
    count: int
    numeric: tuple[str, ...]  # the columns decoded into numbers
    decodable: bool


@dataclass(frozen=True, slots=True, eq=False)
class DataflashMessages:
    """Every message of one type, in log order: numeric columns as float64 (scaled), ``TimeUS`` exact."""

    name: str
    columns: Mapping[str, np.ndarray]
    time_us: np.ndarray | None  # int64 ``TimeUS`` (or ``TimeMS`` × 1000), None if the type has neither

    def __len__(self) -> int:
        return 0 if not self.columns else len(next(iter(self.columns.values())))


@dataclass(frozen=True, slots=True, eq=False)
class DataflashLog:
    """What :func:`read_dataflash` read: every format, the messages of the types asked for."""

    path: str
    formats: Mapping[str, DataflashFormat]
    messages: Mapping[str, DataflashMessages]
    size: int
    skipped_bytes: int

    @property
    def present(self) -> tuple[str, ...]:
        """Names of the message types the log holds at least one message of (FMT aside), sorted."""
        return tuple(sorted(n for n, f in self.formats.items() if f.count and n != "FMT"))


def read_dataflash(path: str | Path,
                   select: Callable[[Mapping[str, DataflashFormat]], Iterable[str]] | None = None) -> DataflashLog:
    """Index the DataFlash log at ``path`` and decode the message types ``select(formats)`` names (None: all).

    ``select`` sees every format (by name) once the log is indexed, before any message is decoded,
    and may raise (e.g. for a selector the log cannot satisfy).

    Raises
    ------
    DataflashError — missing, empty or unreadable (one line).
    """
    p = Path(path)
    if not p.is_file():
        raise DataflashError(f"{p}: no such file")
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise DataflashError(f"{p}: cannot read DataFlash log ({exc.strerror or exc})") from None
    if size == 0:
        raise DataflashError(f"{p}: empty file, not a DataFlash log")
    reader = _open(p)
    try:
        formats = {fmt.name: fmt for fmt in (_format(reader, t) for t in sorted(reader.formats))}
        if not any(f.count for n, f in formats.items() if n != "FMT"):
            raise DataflashError(f"{p}: no DataFlash messages (not a DataFlash log, or cut before its first one)")
        wanted = set(formats) if select is None else set(select(formats)) & set(formats)
        data = np.frombuffer(reader.data_map, dtype=np.uint8)
        try:
            messages = {n: _decode(data, reader, formats[n]) for n in sorted(wanted) if formats[n].decodable}
        finally:
            del data  # the mmap cannot close while a view of it exists
        covered = sum(f.count * reader.formats[f.type_id].len for f in formats.values() if f.decodable)
    finally:
        _close(reader)
    return DataflashLog(str(p), formats, messages, size, max(0, size - covered))


@contextlib.contextmanager
def _silenced():
    """DFReader prints from Python (``sys.stdout``, ``sys.stderr``) and from its C indexer (``fprintf`` to
    file descriptor 2, which no Python-level redirection reaches): both go to nothing while it runs."""
    with open(os.devnull, "w") as null, contextlib.redirect_stdout(io.StringIO()), \
            contextlib.redirect_stderr(io.StringIO()):
        try:
            saved = os.dup(2)
        except OSError:  # no descriptor 2 at all: nothing to protect
            saved = None
        if saved is not None:
            os.dup2(null.fileno(), 2)
        try:
            yield
        finally:
            if saved is not None:
                os.dup2(saved, 2)
                os.close(saved)


def _open(p: Path):
    try:
        with _silenced():
            return DFReader.DFReader_binary(str(p), zero_time_base=True)
    except OSError as exc:
        raise DataflashError(f"{p}: cannot read DataFlash log ({exc.strerror or exc})") from None
    except Exception as exc:  # DFReader raises whatever its parser hits on damaged bytes
        detail = " ".join(str(exc).split())[:_DETAIL] or type(exc).__name__
        raise DataflashError(f"{p}: not a readable DataFlash log ({detail})") from None


def _close(reader) -> None:
    with contextlib.suppress(Exception):
        reader.close()


def _layout(fmt) -> list[tuple[str, str, float | None]] | None:
    """``(numpy type, DataFlash character, multiplier)`` per column, or None when undecodable."""
    out = []
    for char in fmt.msg_fmts:
        spec = DFReader.FORMAT_TO_STRUCT.get(char)
        if spec is None:
            return None
        code, mult, _ = spec
        if code.endswith("s"):
            out.append((f"S{int(code[:-1])}", char, None))
        elif code in _NUMPY:
            out.append((_NUMPY[code], char, mult))
        else:
            return None
    return out


def _format(reader, type_id: int) -> DataflashFormat:
    fmt = reader.formats[type_id]
    layout = _layout(fmt)
    decodable = (layout is not None and len(fmt.columns) == len(layout)
                 and _struct_size(fmt.msg_struct) == fmt.len - 3 and len(set(fmt.columns)) == len(fmt.columns))
    numeric = tuple(c for c, (_, char, _) in zip(fmt.columns, layout or ()) if char not in "nNZa") if decodable else ()
    offsets = reader.offsets[type_id] if 0 <= type_id < len(reader.offsets) else ()
    count = sum(1 for ofs in offsets if ofs + fmt.len <= reader.data_len)  # a cut last message does not count
    return DataflashFormat(type_id, fmt.name, tuple(fmt.columns), "".join(fmt.msg_fmts), fmt.instance_field,
                           count, numeric, decodable)


def _struct_size(msg_struct: str) -> int:
    try:
        return struct.calcsize(msg_struct)
    except struct.error:
        return -1


def _decode(data: np.ndarray, reader, fmt: DataflashFormat) -> DataflashMessages:
    length = reader.formats[fmt.type_id].len
    layout = _layout(reader.formats[fmt.type_id])
    dtype = np.dtype([(f"c{i}", code) for i, (code, _, _) in enumerate(layout)])
    offsets = np.asarray(reader.offsets[fmt.type_id], dtype=np.int64)
    offsets = offsets[offsets + length <= len(data)]
    body = np.arange(3, length, dtype=np.int64)
    rows = np.empty(len(offsets), dtype=dtype)
    for start in range(0, len(offsets), _CHUNK):
        block = offsets[start:start + _CHUNK]
        rows[start:start + len(block)] = data[block[:, None] + body].view(dtype).reshape(-1)
    columns: dict[str, np.ndarray] = {}
    for i, (name, (_, char, mult)) in enumerate(zip(fmt.columns, layout)):
        if char in "nNZa":
            continue
        values = rows[f"c{i}"].astype(np.float64)
        if mult is not None:
            # DFReader divides by 100 and 1e7 rather than multiplying (float rounding): do the same.
            values = values / (1.0 / mult) if 0.0 < mult < 1.0 else values * mult
        columns[name] = values
    clock = None
    if "TimeUS" in fmt.columns:
        clock = rows[f"c{fmt.columns.index('TimeUS')}"].astype(np.int64)
    elif "TimeMS" in fmt.columns:
        clock = rows[f"c{fmt.columns.index('TimeMS')}"].astype(np.int64) * 1000
    return DataflashMessages(fmt.name, columns, clock)
