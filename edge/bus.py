"""Zenoh session configuration shared by drivers, service and clients.

Every config built here has explicit endpoints and multicast scouting **off** (zenoh's default is on,
and peers listen on all interfaces by default). The embedded default: ``servoid serve`` listens on
``tcp/127.0.0.1:7447``; drivers and clients connect to it in client mode.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import zenoh

from servoid.core.errors import UsageError
from servoid.edge.net import loopback_zenoh_endpoint

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class BusConfigError(UsageError):
    """A zenoh endpoint or config file that servoid will not use."""


def make_config(*, mode: str = "client", connect: list[str] | tuple[str, ...] = (),
                listen: list[str] | tuple[str, ...] = (), config_file: str | Path | None = None) -> zenoh.Config:
    """A zenoh config: from ``config_file`` (JSON5) if given, endpoints overridden by ``connect``/``listen``."""
    if config_file is not None:
        try:
            config = zenoh.Config.from_file(str(config_file))
        except Exception as exc:  # zenoh raises ZError with the parser's message
            raise BusConfigError(f"{config_file}: not a usable zenoh config ({exc})") from None
    else:
        config = zenoh.Config()
        config.insert_json5("mode", json.dumps(mode))
        config.insert_json5("listen/endpoints", json.dumps([]))
        config.insert_json5("connect/endpoints", json.dumps([]))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps([loopback_zenoh_endpoint(e) for e in connect]))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps([loopback_zenoh_endpoint(e) for e in listen]))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    if json.loads(config.get_json("scouting/multicast/enabled")) is not False:
        raise BusConfigError("could not disable zenoh multicast scouting")
    return config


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
