"""The loopback policy, in one place: servoid never talks beyond this machine.

Every address a user gives — a host, a ``HOST:PORT``, a MAVLink UDP connection string, a zenoh
endpoint, a viewer URL — goes through one of these functions, which accept the loopback interface
only (``127.0.0.0/8``, ``::1``, ``localhost``) and raise :class:`LoopbackError` otherwise. Real
deployments (routers, TLS, access control) use a zenoh config *file*, which the bus module checks
for explicit endpoints and disabled scouting instead.
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass
from typing import Literal
from urllib.parse import urlparse

from servoid.core.errors import UsageError

_ZENOH_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic)/(?P<host>127\.\d+\.\d+\.\d+|localhost|\[::1\]):(?P<port>\d+)$")


class LoopbackError(UsageError):
    """An address beyond this machine (or not an address at all)."""


def is_loopback(host: str) -> bool:
    """``127.0.0.0/8``, ``::1`` or ``localhost``."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def loopback_host(host: str, what: str = "--host") -> str:
    """A loopback IPv4 host (``localhost`` → ``127.0.0.1``)."""
    if host == "localhost":
        return "127.0.0.1"
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        raise LoopbackError(f"{what} must be a loopback IPv4 address such as 127.0.0.1, got {host!r}") from None
    if address.version != 4 or not address.is_loopback:
        raise LoopbackError(f"{what} must be a loopback IPv4 address such as 127.0.0.1, got {host!r} "
                            "(servoid never talks beyond this machine)")
    return host


def port_number(text: str, what: str) -> int:
    if not text.isdigit() or not 0 < int(text) < 65536:
        raise LoopbackError(f"{what}: port must be an integer in 1..65535")
    return int(text)


def loopback_host_port(text: str, what: str) -> tuple[str, int]:
    """``HOST:PORT`` on this machine → ``("127.0.0.1", port)``."""
    host, _, port = text.rpartition(":")
    if host not in ("127.0.0.1", "localhost"):
        raise LoopbackError(f"{what} {text!r}: host {host or '(none)'!r} refused; only 127.0.0.1 or localhost "
                            "is allowed")
    return "127.0.0.1", port_number(port, f"{what} {text!r}")


@dataclass(frozen=True, slots=True)
class UdpEndpoint:
    """A MAVLink UDP connection string split up: ``kind`` ``udpin`` (bind) or ``udpout`` (send to)."""

    kind: Literal["udpin", "udpout"]
    host: str
    port: int

    @property
    def device(self) -> str:
        """The mavutil connection string."""
        return f"{self.kind}:{self.host}:{self.port}"


_UDP_KINDS = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout"}


def loopback_udp(device: str) -> UdpEndpoint:
    """``udpin:HOST:PORT`` / ``udp:HOST:PORT`` / ``udpout:HOST:PORT`` on this machine; broadcast,
    multicast, serial and TCP strings are refused."""
    parts = device.split(":")
    if len(parts) != 3 or parts[0] not in _UDP_KINDS:
        raise LoopbackError(f"{device!r}: expected udpout:127.0.0.1:PORT or udpin:127.0.0.1:PORT")
    host, port = loopback_host_port(f"{parts[1]}:{parts[2]}", repr(device))
    return UdpEndpoint(_UDP_KINDS[parts[0]], host, port)


def loopback_zenoh_endpoint(endpoint: str) -> str:
    """A zenoh endpoint on this host (``tcp/127.0.0.1:PORT``, ``[::1]``); a config file for anything else."""
    if not _ZENOH_ENDPOINT.match(endpoint):
        raise LoopbackError(f"endpoint {endpoint!r} refused: use tcp/127.0.0.1:PORT (or a --zenoh-config file for "
                            "real deployments)")
    return endpoint


def loopback_url(url: str, what: str) -> str:
    """A URL whose host is this machine (e.g. a rerun viewer ``rerun+http://127.0.0.1:9876/proxy``)."""
    if not is_loopback(urlparse(url).hostname or ""):
        raise LoopbackError(f"{what} {url!r} refused: use a loopback address, e.g. rerun+http://127.0.0.1:9876/proxy")
    return url
