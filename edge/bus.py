"""Zenoh session configuration shared by drivers, service and clients.

Every config built here, from flags or from a user's JSON5 file, has the role's mode, explicit
endpoints (never a wildcard address) and multicast scouting **off** (zenoh's defaults are the
opposite: scouting on, peers listening on every interface). The embedded default: ``servoid serve`` listens on
``tcp/127.0.0.1:7447``; drivers and clients connect to it in client mode.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
from pathlib import Path

import zenoh

from servoid.core.errors import UsageError
from servoid.edge.net import is_loopback, loopback_zenoh_endpoint

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

#: zenoh's threads in a servoid process that nobody connects to (a client: ``serve --workers``' shards, drivers),
#: unless the environment's ``ZENOH_RUNTIME`` names others: its receive, transmit, accept and network runtimes handed
#: over to the application runtime, one worker thread for all. Receiving 500 streams' batches costs a core of its own
#: 28 % instead of 35 % with zenoh's default threads (two receive workers and one each for the others), 20–21 %
#: instead of 24–26 % when each vehicle's batches come together (docs/resources.md, "zenoh's threads").
ZENOH_RUNTIME = "(rx: (handover: app), acc: (handover: app), tx: (handover: app), net: (handover: app))"
#: A session that listens (``servoid serve``'s): the same, with receiving on a thread of its own. Whoever connects
#: to it may subscribe to what others put through it (a recorder of the samples), and forwarding on the one thread
#: stalls: 500 streams so left the drivers 3.8–9.7 s behind and up to 99 % of the batches undelivered in 6 of 6 runs,
#: with a receive thread in none of 4. Transmit on its own thread forwarded as well, but a saturated one-core
#: service then put 2 of 6 levels' models 0.6–0.7 s late at p99, where receive on its own did not in 4 and the one
#: thread did not in 6 (docs/resources.md, "A peer that forwards").
LISTENER_RUNTIME = "(tx: (handover: app), acc: (handover: app), net: (handover: app))"
#: A router's (``servoid serve --workers``' hub): zenoh's own threads. A router forwards every batch, and on one
#: thread it stalls: 500 streams through a one-thread router, BLOCK puts, left the drivers 3.7–9.4 s behind and
#: batches undelivered in 3 of 4 runs, through the same router on zenoh's threads 0 of 4 (docs/resources.md,
#: "Vehicle bundles").
ROUTER_RUNTIME = "()"
#: What :func:`open_session` gave zenoh in this process: ``(value, whose)``, whose = "user" or "servoid".
_in_force: tuple[str, str] | None = None


class BusConfigError(UsageError):
    """A zenoh endpoint or config file that servoid will not use."""


def make_config(*, mode: str = "client", connect: list[str] | tuple[str, ...] = (),
                listen: list[str] | tuple[str, ...] = (), config_file: str | Path | None = None) -> zenoh.Config:
    """A zenoh config for a session of the role ``mode``: from ``config_file`` (JSON5) if given,
    endpoints overridden by ``connect``/``listen``.

    Whatever the file says, the result has the role's mode, scouting off, no wildcard address
    (``0.0.0.0``, ``[::]``: every interface), and explicit endpoints: a peer with none listens on
    :data:`DEFAULT_ENDPOINT`, a client with none connects to it. A listening port ``0`` is resolved
    to a free loopback port here, so that what is printed is what the session listens on.
    """
    if config_file is not None:
        try:
            config = zenoh.Config.from_file(str(config_file))
        except Exception as exc:  # zenoh raises ZError with the parser's message
            raise BusConfigError(f"{config_file}: not a usable zenoh config ({exc})") from None
    else:
        config = zenoh.Config()
    where = f"{config_file}: " if config_file is not None else ""
    connect = [loopback_zenoh_endpoint(e) for e in connect] or _file_endpoints(config, "connect", mode, where)
    listen = [loopback_zenoh_endpoint(e) for e in listen] or _file_endpoints(config, "listen", mode, where)
    if mode == "client":
        listen = []  # a client never accepts connections
    if not connect and not listen:
        connect, listen = ([DEFAULT_ENDPOINT], []) if mode == "client" else ([], [DEFAULT_ENDPOINT])
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("listen/endpoints", json.dumps([_resolve_port(e) for e in listen]))
    config.insert_json5("connect/endpoints", json.dumps(connect))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    if json.loads(config.get_json("scouting/multicast/enabled")) is not False:
        raise BusConfigError("could not disable zenoh multicast scouting")
    return config


def open_session(config: zenoh.Config) -> zenoh.Session:
    """``zenoh.open(config)`` with :data:`ZENOH_RUNTIME`'s threads (a session that listens: :data:`LISTENER_RUNTIME`'s,
    a router: :data:`ROUTER_RUNTIME`'s) unless the environment sets its own. zenoh reads the variable once, when the
    process's first session opens; servoid's choice is in the environment for that moment only, so that processes
    started from this one (a hub's shards) make their own."""
    global _in_force
    user = os.environ.get("ZENOH_RUNTIME")
    if user is not None or _in_force is not None:
        _in_force = _in_force or (user, "user")
        return zenoh.open(config)
    chosen = (ROUTER_RUNTIME if json.loads(config.get_json("mode")) == "router"
              else LISTENER_RUNTIME if endpoints(config, "listen") else ZENOH_RUNTIME)
    os.environ["ZENOH_RUNTIME"] = chosen
    try:
        session = zenoh.open(config)
    finally:
        del os.environ["ZENOH_RUNTIME"]
    _in_force = (chosen, "servoid")
    return session


def threads_said() -> str:
    """What a start-up line says of zenoh's threads in this process (after :func:`open_session`)."""
    value, whose = _in_force or (None, "user")
    if whose == "user":
        return f"zenoh threads ZENOH_RUNTIME={value!r}"
    return {ZENOH_RUNTIME: "zenoh on one thread", LISTENER_RUNTIME: "zenoh on one thread and one to receive"}.get(
        value, "zenoh on its own threads (a router)")


def endpoints(config: zenoh.Config, what: str) -> list[str]:
    """The ``listen`` or ``connect`` endpoints of a config built by :func:`make_config`."""
    return [str(e) for e in json.loads(config.get_json(f"{what}/endpoints")) or []]


_ENDPOINT = re.compile(r"^(?P<proto>[a-z0-9]+)/(?P<host>\[[^\]]*\]|[^:/\[]*):(?P<port>\d+)(?P<rest>[?#].*)?$")
_WILDCARDS = {"", "0.0.0.0", "[::]", "[0:0:0:0:0:0:0:0]", "*"}


def _file_endpoints(config: zenoh.Config, what: str, mode: str, where: str) -> list[str]:
    """The file's endpoints for this role (the plain list, or the per-mode ``{"peer": [...]}`` form)."""
    value = json.loads(config.get_json(f"{what}/endpoints") or "[]")
    if value == json.loads(zenoh.Config().get_json(f"{what}/endpoints") or "[]"):
        return []  # zenoh's own default (a peer on every interface), not endpoints the user named
    if isinstance(value, dict):
        value = value.get(mode, [])
    if not isinstance(value, list) or not all(isinstance(e, str) for e in value):
        raise BusConfigError(f"{where}{what}/endpoints must be a list of endpoint strings")
    for endpoint in value:
        match = _ENDPOINT.match(endpoint)
        if match is None:
            raise BusConfigError(f"{where}{what} endpoint {endpoint!r} is not PROTO/HOST:PORT")
        if match["host"] in _WILDCARDS:
            raise BusConfigError(f"{where}{what} endpoint {endpoint!r} names every interface; name one address "
                                 "(tcp/127.0.0.1:7447 on this machine)")
    return value


def _resolve_port(endpoint: str) -> str:
    """``tcp/127.0.0.1:0`` → ``tcp/127.0.0.1:<a free port>`` (loopback only; other hosts must name a port)."""
    match = _ENDPOINT.match(endpoint)
    if match is None or match["port"] != "0":
        return endpoint
    host = match["host"].strip("[]")
    if not is_loopback(host):
        raise BusConfigError(f"listen endpoint {endpoint!r}: name a port (0 is resolved on loopback only)")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    kind = socket.SOCK_DGRAM if match["proto"] in ("udp", "quic") else socket.SOCK_STREAM
    with socket.socket(family, kind) as probe:
        probe.bind(("127.0.0.1" if host == "localhost" else host, 0))
        port = probe.getsockname()[1]
    return f"{match['proto']}/{match['host']}:{port}{match['rest'] or ''}"


def add_bus_arguments(parser: argparse.ArgumentParser, *, listen_default: str | None = None,
                      connect_default: str | None = DEFAULT_ENDPOINT, short_flags: bool = False) -> None:
    """``--zenoh-connect EP`` (repeatable), ``--zenoh-listen EP``, ``--zenoh-config FILE``.

    ``short_flags`` adds ``--connect``/``--listen`` as the same options (the spelling of ``servoid
    serve``), for commands where ``--connect`` does not already name another link (a MAVLink one).
    """
    group = parser.add_argument_group("zenoh bus")
    group.add_argument("--zenoh-connect", *(["--connect"] if short_flags else []), dest="zenoh_connect",
                       action="append", default=None, metavar="EP",
                       help=f"endpoint to connect to (repeatable) [{connect_default}]")
    group.add_argument("--zenoh-listen", *(["--listen"] if short_flags else []), dest="zenoh_listen",
                       action="append", default=None, metavar="EP",
                       help=f"endpoint to listen on (repeatable) [{listen_default or 'none'}]")
    group.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                       help="standard zenoh JSON5 config (routers, TLS, access control)")
    parser.set_defaults(_bus_defaults=(connect_default, listen_default))


def config_from_args(args: argparse.Namespace, *, mode: str = "client") -> zenoh.Config:
    connect_default, listen_default = args._bus_defaults
    connect = args.zenoh_connect or ([] if args.zenoh_config or not connect_default else [connect_default])
    listen = args.zenoh_listen or ([] if args.zenoh_config or not listen_default else [listen_default])
    return make_config(mode=mode, connect=connect, listen=listen, config_file=args.zenoh_config)
