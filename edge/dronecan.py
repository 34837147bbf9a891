"""DroneCAN over python-can, without dronecan's broken built-in driver.

dronecan 1.0.27's ``PythonCAN`` driver fails with python-can 4.6: it insists on ``bitrate=``, calls
``flush_tx_buffer()`` after every send (``NotImplementedError`` on ``virtual``, ``socketcand``, …)
and passes milliseconds to ``Bus.recv``, which takes seconds (dronecan/pydronecan#79).
:class:`PythonCanDriver` wraps a caller-built :class:`can.BusABC` instead, and :func:`open_node`
builds the bus from a :class:`CanBusConfig`.

>>> node = open_node(CanBusConfig("virtual", "servoid-doc"), node_id=10)
>>> node.close()
"""

from __future__ import annotations

import socket
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import can
import dronecan
from dronecan.driver.common import AbstractDriver, CANFrame, DriverError

from servoid.core.errors import UsageError
from servoid.edge.net import loopback_host

#: python-can interfaces that would leave the loopback host or use multicast: never opened here.
FORBIDDEN_INTERFACES = frozenset({"udp_multicast"})
SOCKETCAND_DEFAULT_PORT = 29536


@dataclass(frozen=True, slots=True)
class CanBusConfig:
    """Where a python-can bus lives.

    Parameters
    ----------
    interface : python-can interface name: ``"virtual"`` (in-process), ``"socketcand"`` (a hub or
        daemon at ``host:port``), ``"socketcan"`` (Linux vcan/hardware) or any other python-can interface.
    channel : bus channel, e.g. ``"vcan0"``; ``virtual`` buses with the same channel share traffic.
    host, port : socketcand server address (``socketcand`` only).
    """

    interface: str
    channel: str
    host: str = "127.0.0.1"
    port: int = SOCKETCAND_DEFAULT_PORT

    def describe(self) -> str:
        """``"socketcand vcan0@127.0.0.1:29536"`` or ``"virtual vcan0"``."""
        where = f"@{self.host}:{self.port}" if self.interface == "socketcand" else ""
        return f"{self.interface} {self.channel}{where}"


@dataclass(frozen=True, slots=True)
class DriverStats:
    """Frame counters of one :class:`PythonCanDriver`."""

    frames_sent: int
    frames_received: int
    frames_ignored: int
    receive_errors: int


def open_bus(config: CanBusConfig) -> can.BusABC:
    """Open the python-can bus described by ``config``.

    Raises
    ------
    UsageError — a forbidden interface (multicast), or a socketcand host off this machine.
    can.CanError, OSError — the bus cannot be opened (e.g. no socketcand server listening).
    """
    if config.interface in FORBIDDEN_INTERFACES:
        raise UsageError(f"python-can interface {config.interface!r} uses multicast, which is not allowed")
    kwargs: dict[str, Any] = {}
    if config.interface == "socketcand":
        kwargs.update(host=loopback_host(config.host, "socketcand host"), port=int(config.port), tcp_tune=True)
    elif config.interface == "virtual":
        kwargs.update(receive_own_messages=False)
    return can.Bus(interface=config.interface, channel=config.channel, **kwargs)


class PythonCanDriver(AbstractDriver):
    """A dronecan CAN driver over an already opened python-can bus (classic CAN, 29-bit ids).

    Sends synchronously (no writer thread, no ``flush_tx_buffer``); ``receive`` passes its timeout
    to ``Bus.recv`` in seconds and drops error and remote frames. :meth:`close` shuts the bus down.
    """

    def __init__(self, bus: can.BusABC):
        super().__init__()
        self._bus = bus
        self._waiting: deque[can.Message] = deque()
        self._accepted_types: frozenset[int] | None = None
        self._lock = threading.Lock()
        self._sent = self._received = self._ignored = self._errors = 0

    @property
    def bus(self) -> can.BusABC:
        return self._bus

    def send_frame(self, frame: CANFrame) -> None:
        if frame.canfd:
            raise DriverError("CAN FD frames are not supported by this driver")
        message = can.Message(arbitration_id=frame.id, is_extended_id=frame.extended, data=bytes(frame.data))
        try:
            self._bus.send(message)
        except (can.CanError, OSError) as exc:
            raise DriverError(f"CAN send failed on {self._bus.channel_info}: {exc}") from exc
        frame.ts_monotonic, frame.ts_real = time.monotonic(), time.time()
        with self._lock:
            self._sent += 1
        self._tx_hook(frame)

    def set_filter_list(self, ids) -> None:
        """Hand only message transfers of these DroneCAN data type ids (and all services) to the node.

        Filtered frames still reach the IO hooks (a bus log stays complete); they are just not
        decoded. ``None`` accepts everything.
        """
        self._accepted_types = None if ids is None else frozenset(int(i) for i in ids)

    def get_filter_list(self):
        return None if self._accepted_types is None else sorted(self._accepted_types)

    def _accepts(self, frame: CANFrame) -> bool:
        if self._accepted_types is None or not frame.extended:
            return True
        service = frame.id & 0x80
        return bool(service) or (frame.id >> 8) & 0xFFFF in self._accepted_types

    def wait(self, timeout: float) -> bool:
        """Block until a frame is there (up to ``timeout`` s) without consuming it.

        ``Node.spin(t)`` always runs for ``t``; ``wait`` then ``node.spin(0)`` returns as soon as
        traffic arrives.
        """
        if not self._waiting:
            message = self._recv(timeout)
            if message is not None:
                self._waiting.append(message)
        return bool(self._waiting)

    def _recv(self, timeout: float | None) -> can.Message | None:
        try:
            message = self._bus.recv(timeout)
        except can.CanError:
            with self._lock:
                self._errors += 1
            return None
        if message is None:
            self._raise_if_peer_closed()
        return message

    def _raise_if_peer_closed(self) -> None:
        """python-can's socketcand client reads end-of-connection as "no frame" forever (a busy spin):
        peek at its socket and turn a closed connection into a :class:`DriverError`."""
        sock = getattr(self._bus, "_SocketCanDaemonBus__socket", None)
        if sock is None:
            return
        try:
            closed = sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            raise DriverError(f"socketcand connection failed: {exc}") from exc
        if closed:
            raise DriverError("the socketcand server closed the connection")

    def receive(self, timeout: float | None = None) -> CANFrame | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            message = self._waiting.popleft() if self._waiting else self._recv(remaining)
            if message is None:
                return None
            frame = self._to_frame(message)
            if frame is not None and self._accepts(frame):
                return frame

    def _to_frame(self, message: can.Message) -> CANFrame | None:
        if message.is_error_frame or message.is_remote_frame:
            with self._lock:
                self._ignored += 1
            return None
        frame = CANFrame(message.arbitration_id, bytearray(message.data), message.is_extended_id,
                         ts_monotonic=time.monotonic(), ts_real=time.time(), canfd=message.is_fd)
        with self._lock:
            self._received += 1
        self._rx_hook(frame)
        return frame

    def close(self) -> None:
        self._bus.shutdown()

    def stats(self) -> DriverStats:
        with self._lock:
            return DriverStats(self._sent, self._received, self._ignored, self._errors)


def node_info(name: str) -> Any:
    """A ``uavcan.protocol.GetNodeInfo.Response`` carrying ``name`` (what ``GetNodeInfo`` answers)."""
    info = dronecan.uavcan.protocol.GetNodeInfo.Response()
    info.name = name
    return info


def open_node(config: CanBusConfig, node_id: int | None = None, *, name: str | None = None,
              **node_kwargs: Any) -> dronecan.node.Node:
    """A dronecan :class:`~dronecan.node.Node` on a new bus; ``node_id=None`` is a passive listener.

    ``node.close()`` closes the driver and shuts the bus down; the driver is ``node.can_driver``.
    """
    if node_id is not None and not 1 <= int(node_id) <= 127:
        raise UsageError(f"DroneCAN node id must be in 1..127, got {node_id}")
    if name is not None:
        node_kwargs.setdefault("node_info", node_info(name))
    driver = PythonCanDriver(open_bus(config))
    return dronecan.node.Node(driver, node_id=node_id, **node_kwargs)
