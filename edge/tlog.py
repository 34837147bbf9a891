"""The tlog record format (MAVLink telemetry logs as MAVProxy and QGroundControl write them)."""

from __future__ import annotations

import struct

_TLOG_STAMP = struct.Struct(">Q")


def tlog_record(t_us: int, packet: bytes) -> bytes:
    """One tlog record: 8-byte big-endian UNIX time [µs] followed by the raw packet.

    The low two bits of the stamp are cleared because tlog readers (mavutil, MAVProxy) use them as a
    link id.

    Parameters
    ----------
    t_us : int — UNIX time [µs], ``0 <= t_us < 2**64``
    packet : bytes — one complete MAVLink frame (e.g. ``msg.get_msgbuf()``)
    """
    t_us = int(t_us)
    if not 0 <= t_us < 1 << 64:
        raise ValueError(f"tlog time must be a non-negative 64-bit number of microseconds, got {t_us}")
    return _TLOG_STAMP.pack(t_us & ~3) + bytes(packet)
