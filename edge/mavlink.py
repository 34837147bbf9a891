"""MAVLink 2 setup shared by ``servoid.sim`` and ``servoid.drivers``: protocol, dialect, connections, keys.

This is the only module of servoid that sets ``MAVLINK20`` — its one import-time effect, on purpose:
pymavlink picks its wire protocol from the environment when a dialect is loaded, and otherwise speaks
MAVLink 1 (whose dialects lack ``ACTUATOR_OUTPUT_STATUS``) until it happens to receive a MAVLink 2
frame. Import ``mavutil`` and the dialect from here, never from pymavlink directly::

    from servoid.edge.mavlink import mavlink, mavutil, connect

``DFReader`` (DataFlash logs, which loads ``mavutil``) comes from here too, for the same reason;
:mod:`servoid.edge.dataflash` wraps it. Frames from datagrams: :mod:`servoid.edge.mavlink_frames`;
tlog records: :mod:`servoid.edge.tlog`; loopback connection strings: :mod:`servoid.edge.net`.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

from pymavlink import DFReader, mavutil  # noqa: E402  (needs MAVLINK20 first)
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from servoid.core.errors import UsageError  # noqa: E402

#: The dialect servoid speaks: ArduPilot's superset of common.xml, MAVLink 2.
DIALECT = "ardupilotmega"
# mavutil may have been imported (as MAVLink 1, dialect "all") before this module: rebind it.
mavutil.set_dialect(DIALECT)

#: Length of a MAVLink 2 signing key [bytes].
SIGNING_KEY_BYTES = 32

__all__ = ["DFReader", "DIALECT", "SIGNING_KEY_BYTES", "SigningKeyError", "connect", "mavlink", "mavutil",
           "parse_signing_key"]


class SigningKeyError(UsageError):
    """A signing key that is not 32 bytes written as 64 hexadecimal digits."""


def parse_signing_key(text: str | None, what: str = "--signing-key") -> bytes | None:
    """The 32-byte MAVLink 2 signing key written as 64 hex digits (an optional ``0x`` is allowed);
    ``None`` stays ``None`` (no signing).

    Raises
    ------
    SigningKeyError — wrong length or not hexadecimal; the message starts with ``what`` and says which.
    """
    if text is None:
        return None
    try:
        return _signing_key(text)
    except SigningKeyError as exc:
        raise SigningKeyError(f"{what}: {exc}") from None


def _signing_key(text: str) -> bytes:
    digits = text.strip()
    if digits[:2].lower() == "0x":
        digits = digits[2:]
    if len(digits) != 2 * SIGNING_KEY_BYTES:
        raise SigningKeyError(
            f"signing key must be {2 * SIGNING_KEY_BYTES} hex digits ({SIGNING_KEY_BYTES} bytes), "
            f"got {len(digits)} characters"
        )
    try:
        return bytes.fromhex(digits)
    except ValueError:
        raise SigningKeyError("signing key must contain only hexadecimal digits 0-9, a-f") from None


def connect(device: str, *, source_system: int = 255, source_component: int = 0, **kwargs) -> mavutil.mavfile:
    """``mavutil.mavlink_connection`` with servoid's dialect (MAVLink 2, ``ardupilotmega``)."""
    return mavutil.mavlink_connection(device, dialect=DIALECT, source_system=source_system,
                                      source_component=source_component, **kwargs)


