"""MAVLink frames out of datagrams: one parse per UDP datagram, ``BAD_DATA`` counted by kind."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from servoid.edge.mavlink import mavlink


BadDataKind = Literal["bad_prefix", "bad_crc", "bad_signature", "bad_length", "truncated", "other"]


def bad_data_kind(reason: str) -> BadDataKind:
    """Counter name for a ``BAD_DATA`` reason as pymavlink words it."""
    text = reason.lower()
    if "prefix" in text:
        return "bad_prefix"
    if "crc" in text:
        return "bad_crc"
    if "signature" in text:
        return "bad_signature"
    if "length" in text or "needs" in text or "unpack" in text:
        return "bad_length"
    return "other"


@dataclass(frozen=True, slots=True, eq=False)
class DatagramParse:
    """What one datagram held: good messages and the ``BAD_DATA`` counted by kind."""

    messages: tuple
    bad: tuple[BadDataKind, ...]


def parse_datagram(mav: mavlink.MAVLink, data: bytes) -> DatagramParse:
    """Parse one UDP datagram with ``mav`` (signing state included) and leave the parser empty.

    Over UDP a frame never spans datagrams, so a frame cut short is counted as ``truncated`` and
    dropped instead of swallowing the start of the next datagram. ``mav.robust_parsing`` must be on
    (mavutil sets it).
    """
    _reset_parser(mav)
    messages, bad = [], []
    try:
        parsed = mav.parse_buffer(data) or []
    except Exception:  # hostile bytes must never stop the caller; pymavlink raises a few kinds
        parsed, bad = [], ["other"]
    for m in parsed:
        if m.get_type() == "BAD_DATA":
            bad.append(bad_data_kind(getattr(m, "reason", "")))
        else:
            messages.append(m)
    if mav.buf_len() > 0:
        bad.append("truncated")
    _reset_parser(mav)
    return DatagramParse(tuple(messages), tuple(bad))


def _reset_parser(mav: mavlink.MAVLink) -> None:
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False
