"""Writing ArduPilot DataFlash logs (``.bin``, the onboard log format), by struct packing alone.

A log is a sequence of messages ``0xA3 0x95 <type id> <payload>``, little-endian, no padding. Each
type is defined once, before its first message, by an ``FMT`` message (type 128, itself defined by
the first record of the log): ``Type`` (B), ``Length`` (B, the whole message with its 3-byte header),
``Name`` (char[4]), ``Format`` (char[16], one character per column) and ``Columns`` (char[64],
comma-separated names). So a reader needs nothing but the log to decode it — pymavlink's
``DFReader_binary`` reads what this module writes.

Column characters (ArduPilot's ``LogStructure.h``): ``b B h H i I q Q`` integers, ``f`` float,
``d`` double, ``n`` / ``N`` / ``Z`` char[4] / [16] / [64], ``c C e E`` integers in hundredths and
``L`` degrees·1e7. This writer packs values as given: scaled columns take the raw integer.

:data:`RATE` is ArduPilot's rate-controller message (targets and rates in deg/s, outputs −1…1),
:data:`PARM` a parameter, :data:`MSG` a text message.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import BinaryIO

HEADER = b"\xa3\x95"
#: DataFlash column character → struct code.
STRUCT_CODES = {"b": "b", "B": "B", "h": "h", "H": "H", "i": "i", "I": "I", "q": "q", "Q": "Q", "f": "f",
                "d": "d", "n": "4s", "N": "16s", "Z": "64s", "c": "h", "C": "H", "e": "i", "E": "I", "L": "i",
                "M": "B"}


@dataclass(frozen=True, slots=True)
class MessageFormat:
    """One message type: id, name (≤ 4 ASCII characters), column characters and column names."""

    type_id: int
    name: str
    format: str
    columns: tuple[str, ...]

    def __post_init__(self) -> None:
        if not 0 <= self.type_id <= 255:
            raise ValueError(f"type id must be 0..255, got {self.type_id}")
        if not (self.name.isascii() and 1 <= len(self.name) <= 4):
            raise ValueError(f"message name must be 1-4 ASCII characters, got {self.name!r}")
        if len(self.format) > 16 or any(c not in STRUCT_CODES for c in self.format):
            raise ValueError(f"{self.name}: format must be at most 16 of {''.join(STRUCT_CODES)}, got {self.format!r}")
        if len(self.columns) != len(self.format) or len(",".join(self.columns)) > 64:
            raise ValueError(f"{self.name}: one column name per format character, 64 characters in all")
        if self.length > 255:
            raise ValueError(f"{self.name}: messages are at most 255 bytes, this one is {self.length}")

    @property
    def body(self) -> struct.Struct:
        return struct.Struct("<" + "".join(STRUCT_CODES[c] for c in self.format))

    @property
    def length(self) -> int:
        """The whole message, header included (the ``Length`` of its FMT record)."""
        return len(HEADER) + 1 + self.body.size

    def pack(self, *values) -> bytes:
        """One message of this type; text columns take ``str`` or ``bytes`` (cut and NUL-padded)."""
        fields = [v.encode("ascii") if isinstance(v, str) else v for v in values]
        return HEADER + bytes([self.type_id]) + self.body.pack(*fields)


FMT = MessageFormat(128, "FMT", "BBnNZ", ("Type", "Length", "Name", "Format", "Columns"))
PARM = MessageFormat(64, "PARM", "QNf", ("TimeUS", "Name", "Value"))
MSG = MessageFormat(91, "MSG", "QZ", ("TimeUS", "Message"))
RATE = MessageFormat(153, "RATE", "Qffffffffffff", ("TimeUS", "RDes", "R", "ROut", "PDes", "P", "POut", "YDes", "Y",
                                                    "YOut", "ADes", "A", "AOut"))


def format_record(fmt: MessageFormat) -> bytes:
    """The ``FMT`` message defining ``fmt``."""
    return FMT.pack(fmt.type_id, fmt.length, fmt.name, fmt.format, ",".join(fmt.columns))


class DataflashWriter:
    """Writes a DataFlash log to a binary file: the formats first, then messages of those types."""

    def __init__(self, file: BinaryIO, formats: tuple[MessageFormat, ...] = (PARM, MSG, RATE)):
        self._file = file
        self._known = {FMT.type_id: FMT}
        self.written = 0
        self._file.write(format_record(FMT))
        for fmt in formats:
            self.define(fmt)

    def define(self, fmt: MessageFormat) -> None:
        if self._known.get(fmt.type_id, fmt) != fmt:
            raise ValueError(f"type id {fmt.type_id} is {self._known[fmt.type_id].name} already")
        self._known[fmt.type_id] = fmt
        self._file.write(format_record(fmt))

    def write(self, fmt: MessageFormat, *values) -> None:
        if self._known.get(fmt.type_id) != fmt:
            raise ValueError(f"{fmt.name} is written before its FMT record")
        self._file.write(fmt.pack(*values))
        self.written += 1

    def close(self) -> None:
        self._file.close()
