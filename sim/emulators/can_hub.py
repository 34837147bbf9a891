"""``servoid sim canbus``: a CAN hub speaking the socketcand protocol on 127.0.0.1.

Processes using python-can's standard ``socketcand`` interface share one CAN bus through it, with
no vcan kernel module::

    bus = can.Bus(interface="socketcand", channel="vcan0", host="127.0.0.1", port=port)

Protocol (the subset python-can's client uses; see ``can/interfaces/socketcand/socketcand.py``):

======================  =========================================================================
server → client         ``< hi >`` on connect
client → server         ``< open CH >`` → ``< ok >`` (``< error could not open bus >`` for an
                        unserved channel); ``< rawmode >`` → ``< ok >``; ``< echo >`` → ``< echo >``
client → server         ``< send ID DLC b0 b1 … >``: ID hex, 3 digits (or fewer) = standard,
                        8 = extended; DLC and bytes unpadded hex, DLC ≤ 8
server → other clients  ``< frame ID sec.usec HEX >`` (``HEX`` = the data bytes, 2 digits each)
======================  =========================================================================

The python-can client compares each handshake reply with one ``recv`` and an exact string, so
every reply goes out on its own, and frames reach a client only ``handshake_grace`` seconds after
its ``rawmode`` reply (they are queued meanwhile, not dropped). Malformed input is counted and
ignored; a client that keeps sending it, floods garbage or does not read its frames is
disconnected. Frames are relayed to every other raw-mode client on the same channel, never back
to the sender.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import socket
import string
import struct
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from servoid.core.errors import UsageError
from servoid.edge.cli import CommandParser, parse_command, usage_failure
from servoid.edge.net import loopback_host

#: Kinds of malformed input the hub counts (see :class:`HubStats`).
MALFORMED_KINDS = ("garbage", "truncated", "overlong", "bad_command", "bad_hex", "bad_id", "oversize_dlc",
                   "bad_length", "bad_channel")
_HEX = frozenset(string.hexdigits)
_MAX_STANDARD_ID = 0x7FF
_MAX_EXTENDED_ID = 0x1FFFFFFF
_MAX_DLC = 8


@dataclass(frozen=True, slots=True)
class HubConfig:
    """How the hub listens and how much abuse it takes.

    Parameters
    ----------
    host : loopback IPv4 address to listen on (anything else is refused).
    port : TCP port; 0 picks a free one.
    channels : channel names clients may ``open``; each is a separate bus.
    max_message : longest accepted ``< … >`` message [bytes].
    max_errors : malformed messages a client may send before it is disconnected.
    max_garbage_bytes : bytes outside messages a client may send before it is disconnected.
    max_write_buffer : bytes queued for a client that does not read before it is disconnected.
    handshake_grace : delay between the ``rawmode`` reply and the first relayed frame [s].
    """

    host: str = "127.0.0.1"
    port: int = 0
    channels: tuple[str, ...] = ("vcan0",)
    max_message: int = 512
    max_errors: int = 64
    max_garbage_bytes: int = 65536
    max_write_buffer: int = 8 * 1024 * 1024
    handshake_grace: float = 0.1


@dataclass(frozen=True, slots=True)
class HubStats:
    """Counters of one hub run. ``malformed`` maps each of :data:`MALFORMED_KINDS` to a count."""

    clients_total: int
    clients_now: int
    frames_in: int
    frames_out: int
    abusive_disconnects: int
    garbage_bytes: int
    malformed: dict[str, int]

    def describe(self) -> str:
        """``key=value`` pairs on one line (what the hub prints when it stops)."""
        head = (f"clients_total={self.clients_total} clients_now={self.clients_now} frames_in={self.frames_in} "
                f"frames_out={self.frames_out} abusive_disconnects={self.abusive_disconnects} "
                f"garbage_bytes={self.garbage_bytes}")
        return " ".join([head, *(f"{k}={self.malformed[k]}" for k in MALFORMED_KINDS)])


@dataclass(frozen=True, slots=True)
class CanFrame:
    """A classic CAN data frame."""

    can_id: int
    extended: bool
    data: bytes


# --- wire format (pure) ----------------------------------------------------------------------

class MessageSplitter:
    """Cuts a byte stream into ``< … >`` messages, whatever the TCP segmentation.

    :meth:`feed` returns ``(kind, payload)`` items: ``("message", bytes_between_brackets)``,
    ``("garbage", run_length)`` for a run of non-blank bytes outside messages (reported when the
    next ``<`` arrives or at :meth:`close`), ``("truncated", b"")`` for a message cut by a new ``<``
    or the end of the stream, ``("overlong", b"")`` for one longer than ``max_message``.
    """

    def __init__(self, max_message: int):
        self._max = max_message
        self._buf = bytearray()
        self._in_message = False
        self._skipping = False
        self._junk = 0
        self.garbage_bytes = 0

    def feed(self, data: bytes) -> list[tuple[str, bytes | int]]:
        out: list[tuple[str, bytes | int]] = []
        self._buf += data
        while self._buf:
            if self._skipping:
                self._skip_overlong()
            elif self._in_message:
                if not self._take_message(out):
                    break
            else:
                self._take_junk(out)
        return out

    def close(self) -> list[tuple[str, bytes | int]]:
        """Items still pending when the stream ends."""
        out: list[tuple[str, bytes | int]] = []
        if self._in_message:
            out.append(("truncated", b""))
        self._flush_junk(out)
        self._buf.clear()
        self._in_message = self._skipping = False
        return out

    def _take_junk(self, out: list) -> None:
        start = self._buf.find(b"<")
        junk = self._buf if start < 0 else self._buf[:start]
        blank = sum(junk.count(c) for c in b" \t\r\n")
        self._junk += len(junk) - blank
        self.garbage_bytes += len(junk) - blank
        if start < 0:
            self._buf.clear()
            return
        del self._buf[:start]
        self._flush_junk(out)
        self._in_message = True

    def _flush_junk(self, out: list) -> None:
        if self._junk:
            out.append(("garbage", self._junk))
            self._junk = 0

    def _take_message(self, out: list) -> bool:
        """Emit the message at the head of the buffer; False when it is still incomplete."""
        end = self._buf.find(b">")
        restart = self._buf.find(b"<", 1)
        if restart >= 0 and (end < 0 or restart < end):
            out.append(("truncated", b""))
            del self._buf[:restart]
            return True
        if end < 0:
            if len(self._buf) > self._max:
                out.append(("overlong", b""))
                self._buf.clear()
                self._in_message, self._skipping = False, True
            return False
        if end + 1 > self._max:
            out.append(("overlong", b""))
        else:
            out.append(("message", bytes(self._buf[1:end])))
        del self._buf[:end + 1]
        self._in_message = False
        return True

    def _skip_overlong(self) -> None:
        """Drop the rest of an overlong message, up to its ``>`` or the next ``<``."""
        end, restart = self._buf.find(b">"), self._buf.find(b"<")
        if restart >= 0 and (end < 0 or restart < end):
            del self._buf[:restart]
            self._skipping = False
        elif end >= 0:
            del self._buf[:end + 1]
            self._skipping = False
        else:
            self._buf.clear()


def _is_hex(token: str, max_digits: int) -> bool:
    return 0 < len(token) <= max_digits and all(c in _HEX for c in token)


def parse_send(tokens: list[str]) -> CanFrame | str:
    """``["send", ID, DLC, b0, …]`` → a frame, or the malformed kind (see :data:`MALFORMED_KINDS`)."""
    if len(tokens) < 3:
        return "truncated"
    can_id, dlc, data = tokens[1], tokens[2], tokens[3:]
    if not (_is_hex(can_id, 8) and _is_hex(dlc, 2) and all(_is_hex(b, 2) for b in data)):
        return "bad_hex"
    extended = len(can_id) == 8
    value = int(can_id, 16)
    if not (len(can_id) <= 3 or extended) or value > (_MAX_EXTENDED_ID if extended else _MAX_STANDARD_ID):
        return "bad_id"
    length = int(dlc, 16)
    if length > _MAX_DLC:
        return "oversize_dlc"
    if len(data) != length:
        return "truncated" if len(data) < length else "bad_length"
    return CanFrame(value, extended, bytes(int(b, 16) for b in data))


def format_frame(frame: CanFrame, timestamp: float) -> bytes:
    """``< frame ID sec.usec HEX >`` as python-can's socketcand client parses it."""
    can_id = f"{frame.can_id:08X}" if frame.extended else f"{frame.can_id:03X}"
    sec, usec = divmod(int(round(timestamp * 1e6)), 1_000_000)
    return f"< frame {can_id} {sec}.{usec:06d} {frame.data.hex().upper()} >".encode("ascii")


# --- the hub ---------------------------------------------------------------------------------

class _Client(asyncio.Protocol):
    """One TCP connection: handshake state, input splitting, queued frames during the grace."""

    def __init__(self, hub: "CanHub"):
        self.hub = hub
        self.transport: asyncio.Transport | None = None
        self.channel: str | None = None
        self.raw = False
        self.live = False
        self.errors = 0
        self.pending: list[bytes] = []
        self.splitter = MessageSplitter(hub.config.max_message)

    def connection_made(self, transport) -> None:
        self.transport = transport
        sock = transport.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.hub.attach(self)
        transport.write(b"< hi >")

    def data_received(self, data: bytes) -> None:
        before = self.splitter.garbage_bytes
        items = self.splitter.feed(data)
        self.hub.count_garbage_bytes(self.splitter.garbage_bytes - before)
        for kind, payload in items:
            if self.transport is None or self.transport.is_closing():
                return
            self.hub.handle(self, kind, payload)
        if self.splitter.garbage_bytes > self.hub.config.max_garbage_bytes:
            self.hub.disconnect_abusive(self)

    def connection_lost(self, exc) -> None:
        for kind, payload in self.splitter.close():
            self.hub.count_malformed(self, kind, enforce=False)
        self.hub.detach(self)

    def reply(self, text: str) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.write(text.encode("ascii"))

    def go_live(self) -> None:
        self.live = True
        for chunk in self.pending:
            self.hub.deliver(self, chunk)
        self.pending.clear()


class CanHub:
    """The relay: counts, handles commands, forwards frames. Runs on an asyncio loop."""

    def __init__(self, config: HubConfig):
        self.config = config
        self._clients: set[_Client] = set()
        self._counts: Counter[str] = Counter()
        self._server: asyncio.base_events.Server | None = None

    async def start(self) -> int:
        """Listen; returns the bound port."""
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(lambda: _Client(self), self.config.host, self.config.port,
                                                reuse_address=True)
        return self._server.sockets[0].getsockname()[1]

    async def stop(self, timeout: float = 2.0) -> None:
        """Close the listener and every connection; waits for their final counts."""
        if self._server is not None:
            self._server.close()
        for client in list(self._clients):
            client.transport.close()
        deadline = time.monotonic() + timeout
        while self._clients and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        if self._server is not None:
            await self._server.wait_closed()

    def stats(self) -> HubStats:
        c = self._counts
        return HubStats(c["clients_total"], len(self._clients), c["frames_in"], c["frames_out"],
                        c["abusive_disconnects"], c["garbage_bytes"], {k: c[k] for k in MALFORMED_KINDS})

    # connection bookkeeping
    def attach(self, client: _Client) -> None:
        self._clients.add(client)
        self._counts["clients_total"] += 1

    def detach(self, client: _Client) -> None:
        self._clients.discard(client)

    def disconnect_abusive(self, client: _Client) -> None:
        transport = client.transport
        if transport is not None and not transport.is_closing():
            self._counts["abusive_disconnects"] += 1
            sock = transport.get_extra_info("socket")
            if sock is not None:
                # Reset instead of a graceful close: a client that does not read would otherwise keep
                # its unsent backlog (and the kernel socket) alive behind a FIN it never receives.
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            transport.abort()

    def count_garbage_bytes(self, n: int) -> None:
        self._counts["garbage_bytes"] += n

    def count_malformed(self, client: _Client, kind: str, *, enforce: bool = True) -> None:
        self._counts[kind] += 1
        client.errors += 1
        if enforce and client.errors > self.config.max_errors:
            self.disconnect_abusive(client)

    # protocol
    def handle(self, client: _Client, kind: str, payload) -> None:
        if kind != "message":
            self.count_malformed(client, kind)
            return
        tokens = payload.decode("ascii", errors="replace").split()
        command = tokens[0] if tokens else ""
        if command == "send" and client.channel is not None:
            self._on_send(client, tokens)
        elif command == "open" and len(tokens) == 2 and client.channel is None:
            self._on_open(client, tokens[1])
        elif command == "rawmode" and len(tokens) == 1 and client.channel is not None and not client.raw:
            client.raw = True
            client.reply("< ok >")
            asyncio.get_running_loop().call_later(self.config.handshake_grace, client.go_live)
        elif command == "echo" and len(tokens) == 1:
            client.reply("< echo >")
        else:
            self.count_malformed(client, "bad_command")
            if not client.raw:
                # A raw-mode python-can client would parse an error reply as a CAN error frame.
                client.reply("< error unsupported command >")

    def _on_open(self, client: _Client, channel: str) -> None:
        if channel in self.config.channels:
            client.channel = channel
            client.reply("< ok >")
        else:
            self.count_malformed(client, "bad_channel")
            client.reply("< error could not open bus >")

    def _on_send(self, client: _Client, tokens: list[str]) -> None:
        frame = parse_send(tokens)
        if isinstance(frame, str):
            self.count_malformed(client, frame)
            return
        self._counts["frames_in"] += 1
        wire = format_frame(frame, time.time())
        for other in list(self._clients):
            if other is client or not other.raw or other.channel != client.channel:
                continue
            if other.live:
                self.deliver(other, wire)
            else:
                other.pending.append(wire)

    def deliver(self, client: _Client, wire: bytes) -> None:
        transport = client.transport
        if transport is None or transport.is_closing():
            return
        transport.write(wire)
        self._counts["frames_out"] += 1
        if transport.get_write_buffer_size() > self.config.max_write_buffer:
            self.disconnect_abusive(client)


# --- command line ----------------------------------------------------------------------------

def _write_port_file(path: Path, port: int) -> None:
    """Write atomically so that a polling reader never sees a partial number."""
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_text(f"{port}\n")
    os.replace(tmp, path)


async def serve(config: HubConfig, *, port_file: Path | None = None, stop: asyncio.Event | None = None,
                out=None) -> HubStats:
    """Run the hub until ``stop`` is set (default: until SIGINT/SIGTERM); returns its counters."""
    loop = asyncio.get_running_loop()
    stop = stop or asyncio.Event()
    out = out or sys.stdout
    handled = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
            handled.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):
            pass  # not the main thread: the caller stops us through ``stop``
    hub = CanHub(config)
    try:
        port = await hub.start()
        print(f"servoid sim canbus: listening on {config.host}:{port} (socketcand protocol; "
              f"channels {', '.join(config.channels)})", file=out, flush=True)
        if port_file is not None:
            _write_port_file(port_file, port)
            print(f"servoid sim canbus: wrote port to {port_file}", file=out, flush=True)
        await stop.wait()
        await hub.stop()
    finally:
        for sig in handled:
            loop.remove_signal_handler(sig)
    stats = hub.stats()
    print(f"servoid sim canbus: stopped; {stats.describe()}", file=out, flush=True)
    return stats


PROG = "servoid sim canbus"


def _parser() -> argparse.ArgumentParser:
    p = CommandParser(prog=PROG,
                                description="CAN hub speaking the socketcand protocol on 127.0.0.1: processes "
                                            "using python-can's socketcand interface share one bus through it.")
    p.add_argument("--host", default="127.0.0.1", help="loopback address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=29536, help="TCP port; 0 picks a free one (default 29536)")
    p.add_argument("--channel", action="append", dest="channels", metavar="NAME",
                   help="channel clients may open; repeat for several separate buses (default vcan0)")
    p.add_argument("--port-file", type=Path, help="write the listening port to this file")
    p.add_argument("--max-errors", type=int, default=HubConfig().max_errors,
                   help="malformed messages tolerated per client before disconnecting it (default %(default)s)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parse_command(_parser(), argv)
    if isinstance(args, int):
        return args
    try:
        host = loopback_host(args.host)
        if not 0 <= args.port <= 65535:
            raise UsageError(f"--port must be in 0..65535, got {args.port}")
        if args.max_errors < 0:
            raise UsageError(f"--max-errors must be >= 0, got {args.max_errors}")
        config = HubConfig(host=host, port=args.port, channels=tuple(args.channels or ["vcan0"]),
                           max_errors=args.max_errors)
        asyncio.run(serve(config, port_file=args.port_file))
    except (UsageError, OSError) as exc:
        return usage_failure(PROG, exc)
    except KeyboardInterrupt:
        pass  # SIGINT before the loop installed its handler
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
