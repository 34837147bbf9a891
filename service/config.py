"""``servoid serve`` options: command line over an optional TOML file over defaults.

TOML (``--config FILE.toml``)::

    [serve]                      # any long option, with underscores: window_s, update_s, order, …
    keys = "servoid/fleet-a/**"
    listen = ["tcp/127.0.0.1:7447"]
    window_s = 20.0
    order = "auto"
    template = "auto"            # physical template of every actuator (default: none; docs/physical.md)
    state_dir = "state"

    [limits]                     # optional; what a batch, a stream, the service may cost (docs/resources.md)
    batch_rows = 100000
    stream_bytes = 67108864

    [[actuator]]                 # optional; the mapping file's shape (other keys are ignored)
    vehicle = "uav1"
    name = "roll"
    order = 2                    # per-actuator identification options
    horizon = 16                 # (default: horizon and order chosen from the data)
    template = "integrator-lag"  # a name of servoid.core.physical.TEMPLATES or "auto" (default: [serve]'s)
    fixed = { delay = 0.0 }      # known parameters of the template, held at these values

Listed actuators appear in the recording's layout from the start. An actuator's ``fixed`` belongs to its
template (its own, else the service's); a template or parameter the physics does not know is a
:class:`ConfigError` naming the actuator. A template fit costs 0.8–2.3 s per model on 2 cores
(``auto``: three fits): choose ``update_s`` accordingly (docs/resources.md, "Time").
"""

from __future__ import annotations

import argparse
import math
import os
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from servoid.core.errors import DataShapeError, UsageError
from servoid.core.model import Model
from servoid.core.physical import check_template
from servoid.core.trust import IdentifyOptions
from servoid.core.wire import SAMPLES_KEYS, check_name, shard_keys
from servoid.edge.cli import CommandParser
from servoid.edge.bus import DEFAULT_ENDPOINT
from servoid.edge.documents import DocumentError, loads_json, loads_toml, read_text
from servoid.edge.net import loopback_url, loopback_zenoh_endpoint

from servoid.service.pipeline import JUDGE_EVERY, SEARCHES_PER_S, STRUCTURE_EVERY, Limits, PipelineConfig

DEFAULT_KEYS = "servoid/**"


class ConfigError(UsageError):
    """Options that do not make a usable service (exit status 2, one line on stderr)."""


#: A recording's file is closed, and the recording goes on in the next, once it holds this many MiB: files a viewer
#: can open (it loads a whole file; a fleet records ~6.5 GiB an hour: docs/resources.md, "A recording's memory").
RRD_SEGMENT_MIB = 1024.0


@dataclass(frozen=True, slots=True)
class ServeConfig:
    """Everything ``servoid serve`` needs; built by :func:`from_args`.

    keys : key expression of the sample streams served (only ``…/samples`` keys are taken).
    listen / connect : zenoh endpoints (loopback only here; ``zenoh_config`` for deployments).
    pipeline : windows, update period and identification options.
    rrd / rerun_connect : recording file / viewer URL (``None``: no recording).
    rrd_segment_bytes : the recording goes on in a new file once its file holds this many bytes (``None``: one file).
    state_dir : where the latest models persist (``None``: not persisted).
    service_id : name of the liveliness token ``servoid/@live/service/<id>``.
    queue_size / queue_bytes : batches / payload bytes buffered between zenoh callbacks and the
        worker (overflow is counted as queue drops).
    max_payload_bytes : larger sample payloads are refused before they are queued (counted).
    status_period_s : host-time period of status puts for streams without model updates.
    display_hz : display rate of the recorded signals.
    actuators : ``(vehicle, actuator)`` pairs known in advance (recording layout).
    truths : true models of simulated or bench actuators, keyed by ``(vehicle, actuator)``: drawn in
        the recording beside what is identified (nothing else uses them).
    shard : ``(k, n)``: serve only the vehicles of shard ``k`` of ``n`` (:func:`servoid.core.wire.shard_keys`).
    zenoh_mode : ``peer`` (the embedded hub) or ``client`` (a worker behind a hub or router).
    workers : ``n > 0``: run ``n`` shards as child processes behind a hub in this process
        (:mod:`servoid.service.workers`).
    judge : where judgements run: ``process`` (a lower-priority child process beside the batches, so that
        a structure search never holds up another stream's model; :mod:`servoid.service.judge`) or
        ``inline`` (in the worker, between batches).
    """

    keys: str = DEFAULT_KEYS
    listen: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    connect: tuple[str, ...] = ()
    zenoh_config: Path | None = None
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    rrd: Path | None = None
    rrd_segment_bytes: int | None = int(RRD_SEGMENT_MIB * (1 << 20))
    rerun_connect: str | None = None
    state_dir: Path | None = None
    service_id: str = field(default_factory=lambda: f"serve-{os.getpid()}")
    queue_size: int = 4096
    queue_bytes: int = 256 << 20
    max_payload_bytes: int = 16 << 20
    status_period_s: float = 1.0
    display_hz: float = 100.0
    actuators: tuple[tuple[str, str], ...] = ()
    truths: tuple[tuple[tuple[str, str], Model], ...] = ()
    shard: tuple[int, int] | None = None
    zenoh_mode: str = "peer"
    workers: int = 0
    judge: str = "process"

    @property
    def subscriptions(self) -> tuple[str, ...]:
        """The key expressions subscribed to: ``keys``, or this shard's (then ``keys`` filters them)."""
        return (self.keys,) if self.shard is None else shard_keys(*self.shard)


#: Where judgements run (:attr:`ServeConfig.judge`), the default first.
JUDGES = ("process", "inline")


def parser() -> argparse.ArgumentParser:
    p = CommandParser(prog="servoid serve", description="Identification service on zenoh: sample batches in, "
                      "models out (put + queryable), status, rerun recording.",
                      allow_abbrev=False)  # --workers rewrites the options of its shards by their full names
    p.add_argument("--config", type=Path, metavar="FILE.toml", help="TOML options ([serve], [[actuator]])")
    p.add_argument("--keys", metavar="KEYEXPR", help=f"sample streams to serve [{DEFAULT_KEYS}]")
    p.add_argument("--listen", "--zenoh-listen", dest="listen", action="append", metavar="EP",
                   help=f"zenoh endpoint to listen on (repeatable) [{DEFAULT_ENDPOINT}]")
    p.add_argument("--connect", "--zenoh-connect", dest="connect", action="append", metavar="EP",
                   help="zenoh endpoint to connect to, e.g. a router (repeatable)")
    p.add_argument("--zenoh-config", type=Path, metavar="FILE", help="standard zenoh JSON5 config")
    p.add_argument("--window-s", type=float, metavar="S", help="sliding window [s of vehicle time] [20]")
    p.add_argument("--update-s", type=float, metavar="S", help="re-identify every S s of vehicle time [1]")
    p.add_argument("--forgetting", type=float, metavar="L", help="forgetting factor per sample, instead of a window")
    p.add_argument("--order", metavar="N|auto", help="model order [auto]")
    p.add_argument("--horizon", type=int, metavar="F", help="Hankel block rows f [chosen from the data]")
    p.add_argument("--template", metavar="NAME|auto",
                   help="physical template fitted to every model (delay, time constants, gains with 95 %% "
                   "intervals), or auto; servoid templates lists them [none]")
    p.add_argument("--rrd", type=Path, metavar="FILE", help="save the rerun recording to FILE.rrd")
    p.add_argument("--rrd-segment-mib", type=float, metavar="MIB", help="go on in FILE.part-0001.rrd, … once the "
                   "recording's file holds MIB (0: one file) "
                   f"[{RRD_SEGMENT_MIB:g}]")
    p.add_argument("--rerun-connect", metavar="URL", help="stream the recording to a viewer, "
                   "e.g. rerun+http://127.0.0.1:9876/proxy")
    p.add_argument("--state-dir", type=Path, metavar="DIR", help="persist the latest models in DIR, reload at start")
    p.add_argument("--id", dest="service_id", metavar="NAME", help="service id (liveliness token) [serve-<pid>]")
    p.add_argument("--queue", dest="queue_size", type=int, metavar="N", help="batch queue length [4096]")
    p.add_argument("--queue-mib", type=float, metavar="MIB", help="payload bytes the queue may hold [256]")
    p.add_argument("--max-streams", type=int, metavar="N", help="streams served at most [4096]")
    p.add_argument("--max-memory-mib", type=float, metavar="MIB",
                   help="correlation sums all streams may hold together [4096]")
    p.add_argument("--max-stream-mib", type=float, metavar="MIB", help="correlation sums one stream may hold [64]")
    p.add_argument("--max-payload-mib", type=float, metavar="MIB", help="largest sample payload taken [16]")
    p.add_argument("--display-hz", type=float, metavar="HZ", help="display rate of recorded signals [100]")
    p.add_argument("--truth", action="append", type=Path, metavar="FILE.json",
                   help="true model (servoid.model/1 with vehicle and actuator) to draw in the recording; repeatable")
    p.add_argument("--judge-every", type=int, metavar="N",
                   help="judge a stream every N updates (at least once per window), track or carry its model "
                   "in between [20]")
    p.add_argument("--structure-every", type=int, metavar="N", help="search horizon and order at least every N "
                   f"updates (and when a model stops being ok) [{STRUCTURE_EVERY}]")
    p.add_argument("--searches-per-s", type=float, metavar="R",
                   help="structure searches per second for all streams together [2]")
    p.add_argument("--workers", type=int, metavar="N", help="run N shards as processes behind a hub listening "
                   "here (one per core); each has its own state (DIR/shard-K) and recording (FILE-shard-K.rrd)")
    p.add_argument("--shard", metavar="K/N", help="serve only shard K of N of the vehicles (by the last character "
                   "of their name): run one per machine or core behind a router")
    p.add_argument("--zenoh-mode", choices=("peer", "client"),
                   help="session mode: peer (the embedded hub, default) or client (behind a hub or router)")
    p.add_argument("--judge", choices=JUDGES, help="where judgements and structure searches run: process (a "
                   "lower-priority child process, default: no search holds up another stream's model) or inline")
    return p


def _shard(value: Any) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        k, n = (int(x) for x in str(value).split("/"))
        shard_keys(k, n)
    except (ValueError, DataShapeError):
        raise ConfigError(f"--shard must be K/N with 0 <= K < N <= 64, got {_short(value)}") from None
    return k, n


def _order(value: Any) -> int | str:
    if value == "auto":
        return "auto"
    if isinstance(value, str) and value.strip().isdigit():
        value = int(value)
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ConfigError(f"order must be a positive integer or 'auto', got {value!r}")
    return value


def _short(value: Any, limit: int = 60) -> str:
    """``repr(value)``, shortened: an error message echoes the file without growing with it."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}… ({len(text)} characters)"


def _template(value: Any) -> str | None:
    if value is None:
        return None
    try:
        check_template(value)
    except DataShapeError as exc:
        raise ConfigError(str(exc)) from None
    return value


def _fixed(value: Any) -> tuple[tuple[str, float], ...]:
    """``fixed = { delay = 0.0 }`` as ``((name, value), …)`` (the template checks the names)."""
    if not isinstance(value, dict):
        raise ConfigError(f"fixed must be a table of parameter = number, e.g. {{ delay = 0.0 }}, got {_short(value)}")
    out = []
    for name, number in value.items():
        if len(name) > 64:
            raise ConfigError(f"fixed {_short(name, 40)} is no parameter name (too long)")
        if isinstance(number, bool) or not isinstance(number, (int, float)) or not math.isfinite(number):
            raise ConfigError(f"fixed {name} must be a finite number, got {_short(number)}")
        out.append((str(name), float(number)))
    return tuple(out)


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        return loads_toml(read_text(path, "--config"), str(path))
    except DocumentError as exc:
        raise ConfigError(str(exc)) from None


_FILE_KEYS = {"keys", "listen", "connect", "zenoh_config", "window_s", "update_s", "forgetting", "order", "horizon",
              "template", "rrd", "rrd_segment_mib", "rerun_connect", "state_dir", "service_id", "id", "queue_size",
              "display_hz", "truth",
              "queue_mib", "max_streams", "max_memory_mib", "max_stream_mib", "max_payload_mib",
              "judge_every", "structure_every", "searches_per_s", "workers", "shard", "zenoh_mode", "judge"}


def _file_options(doc: dict[str, Any], path: Path) -> dict[str, Any]:
    serve = doc.get("serve", {})
    if not isinstance(serve, dict):
        raise ConfigError(f"{path}: [serve] must be a table")
    unknown = sorted(set(serve) - _FILE_KEYS)
    if unknown:
        raise ConfigError(f"{path}: unknown [serve] option(s): {', '.join(unknown)}")
    out = dict(serve)
    if "id" in out:
        out["service_id"] = out.pop("id")
    for name in ("listen", "connect", "truth"):
        if isinstance(out.get(name), str):
            out[name] = [out[name]]
    if "truth" in out:
        out["truth"] = [p if Path(str(p)).is_absolute() else path.parent / str(p) for p in out["truth"]]
    for name in ("zenoh_config", "rrd", "state_dir"):
        if name in out:
            out[name] = (path.parent / str(out[name])) if not Path(str(out[name])).is_absolute() else Path(out[name])
    return out


def _actuators(doc: dict[str, Any], path: Path, base: IdentifyOptions) -> tuple[list, list]:
    names, overrides = [], []
    entries = doc.get("actuator", [])
    if not isinstance(entries, list):
        raise ConfigError(f"{path}: [[actuator]] must be an array of tables")
    for i, entry in enumerate(entries):
        where = f"{path}: actuator #{i + 1}"
        try:
            vehicle = check_name(entry.get("vehicle"), "vehicle")
            name = check_name(entry.get("name"), "name")
        except (DataShapeError, AttributeError) as exc:
            raise ConfigError(f"{where}: {exc}") from None
        names.append((vehicle, name))
        if {"order", "horizon", "template", "fixed"} & set(entry):
            where = f"{where} ({vehicle}/{name})"
            try:
                horizon = entry.get("horizon", base.horizon)
                template = _template(entry["template"]) if "template" in entry else base.template
                fixed = _fixed(entry["fixed"]) if "fixed" in entry else (
                    () if "template" in entry else base.fixed_params)
                if fixed and template is None:
                    raise ConfigError("fixed needs a template (template = \"…\" here or in [serve])")
                cfg = replace(base, order=_order(entry.get("order", base.order)),
                              horizon=None if horizon in (None, "auto") else int(horizon),
                              template=template, fixed_params=fixed)
            except (DataShapeError, TypeError, ValueError) as exc:  # ConfigError is a ValueError
                raise ConfigError(f"{where}: {exc}") from None
            overrides.append((vehicle, name, cfg))
    return names, overrides


def _check_keys(keys: str) -> str:
    import zenoh

    try:
        expr = zenoh.KeyExpr(keys)
    except Exception as exc:  # zenoh raises ZError for malformed expressions
        raise ConfigError(f"--keys {keys!r} is not a key expression ({exc})") from None
    if not expr.intersects(zenoh.KeyExpr(SAMPLES_KEYS)):
        raise ConfigError(f"--keys {keys!r} matches no sample stream ({SAMPLES_KEYS})")
    return str(expr)


def _truths(paths) -> tuple[tuple[tuple[str, str], Model], ...]:
    out = []
    for path in paths or ():
        try:
            obj = loads_json(read_text(path, "--truth"), f"--truth {path}")
        except DocumentError as exc:
            raise ConfigError(str(exc)) from None
        try:
            model = Model.from_dict(obj)
            key = (check_name(obj.get("vehicle"), "vehicle"), check_name(obj.get("actuator"), "actuator"))
        except (ValueError, DataShapeError, AttributeError) as exc:  # schema or names
            raise ConfigError(f"--truth {path}: not a servoid.model/1 object with vehicle and actuator "
                              f"({exc})") from None
        out.append((key, model))
    return tuple(out)


def _mib(value, what: str) -> int:
    """MiB from a flag or the file, as bytes (finite, positive, at most 1 TiB)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (0 < value <= 1 << 20):
        raise ConfigError(f"--{what.replace('_', '-')} must be a number of MiB in (0, 1048576], got {value!r}")
    return int(value * (1 << 20))


def _segment_bytes(value) -> int | None:
    return None if value == 0 and not isinstance(value, bool) else _mib(value, "rrd_segment_mib")


def _limits(doc: dict[str, Any], path: Path | None, opts: dict[str, Any]) -> Limits:
    table = doc.get("limits", {})
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: [limits] must be a table")
    known = {f.name for f in fields(Limits)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise ConfigError(f"{path}: unknown [limits] option(s): {', '.join(unknown)} "
                          f"(known: {', '.join(sorted(known))})")
    values = dict(table)
    if opts.get("max_memory_mib") is not None:
        values["total_bytes"] = _mib(opts["max_memory_mib"], "max_memory_mib")
    if opts.get("max_stream_mib") is not None:
        values["stream_bytes"] = _mib(opts["max_stream_mib"], "max_stream_mib")
    try:
        return Limits(**values)
    except (DataShapeError, TypeError) as exc:
        raise ConfigError(f"{path or '[limits]'}: {exc}") from None


def _positive(name: str, value: float | None) -> None:
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"--{name.replace('_', '-')} must be a positive number, got {_short(value)}")
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"--{name.replace('_', '-')} must be positive, got {value}")


def from_args(argv: list[str] | None = None) -> ServeConfig:
    """Parse the command line (and ``--config``) into a validated :class:`ServeConfig`.

    Raises
    ------
    ConfigError — bad options, with one line saying which and why.
    """
    args = vars(parser().parse_args(argv))
    doc: dict[str, Any] = {}
    if args["config"] is not None:
        doc = _read_toml(args["config"])
        file_opts = _file_options(doc, args["config"])
    else:
        file_opts = {}
    if args.get("shard") is not None:
        file_opts.pop("workers", None)  # a shard started by --workers (or by hand) runs no workers of its own
    if args.get("workers") is not None:
        file_opts.pop("shard", None)  # the command line wins over the file
    opts = {**file_opts, **{k: v for k, v in args.items() if v is not None and k != "config"}}
    for name in ("judge_every", "structure_every", "workers"):
        value = opts.get(name)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ConfigError(f"--{name.replace('_', '-')} must be a positive integer, got {_short(value)}")
    for name in ("window_s", "update_s", "display_hz", "horizon", "queue_size", "max_streams", "searches_per_s"):
        _positive(name, opts.get(name))
    if opts.get("workers") is not None and opts.get("shard") is not None:
        raise ConfigError("--workers and --shard exclude each other: --workers starts its own shards")
    if opts.get("zenoh_mode", "peer") not in ("peer", "client"):
        raise ConfigError(f"zenoh_mode must be peer or client, got {_short(opts['zenoh_mode'])}")
    if opts.get("judge", JUDGES[0]) not in JUDGES:
        raise ConfigError(f"judge must be {' or '.join(JUDGES)}, got {_short(opts['judge'])}")
    try:
        horizon = opts.get("horizon")
        ident = IdentifyOptions(order=_order(opts.get("order", "auto")),
                                horizon=None if horizon in (None, "auto") else int(horizon),
                                template=_template(opts.get("template")))
    except DataShapeError as exc:
        raise ConfigError(str(exc)) from None
    names, overrides = _actuators(doc, args["config"], ident) if doc else ([], [])
    forgetting = opts.get("forgetting")
    if forgetting is not None and "window_s" in opts:
        raise ConfigError("--window-s and --forgetting exclude each other: choose a sliding window or forgetting")
    try:
        pipeline = PipelineConfig(window_s=None if forgetting is not None else float(opts.get("window_s", 20.0)),
                                  update_s=float(opts.get("update_s", 1.0)), forgetting=forgetting,
                                  identification=ident, overrides=tuple(overrides),
                                  max_streams=int(opts.get("max_streams", 4096)),
                                  judge_every=int(opts.get("judge_every", JUDGE_EVERY)),
                                  structure_every=int(opts.get("structure_every", STRUCTURE_EVERY)),
                                  searches_per_s=float(opts.get("searches_per_s", SEARCHES_PER_S)),
                                  limits=_limits(doc, args["config"], opts))
    except DataShapeError as exc:
        raise ConfigError(str(exc)) from None
    try:
        listen = tuple(loopback_zenoh_endpoint(e) for e in opts.get("listen", [] if opts.get("zenoh_config") else
                                                           [DEFAULT_ENDPOINT]))
        connect = tuple(loopback_zenoh_endpoint(e) for e in opts.get("connect", []))
    except UsageError as exc:
        raise ConfigError(str(exc)) from None
    service_id = opts.get("service_id", f"serve-{os.getpid()}")
    try:
        check_name(str(service_id), "--id")
    except DataShapeError as exc:
        raise ConfigError(str(exc)) from None
    url = opts.get("rerun_connect")
    return ServeConfig(
        keys=_check_keys(str(opts.get("keys", DEFAULT_KEYS))), listen=listen, connect=connect,
        zenoh_config=opts.get("zenoh_config"), pipeline=pipeline,
        rrd=opts.get("rrd"), rrd_segment_bytes=_segment_bytes(opts.get("rrd_segment_mib", RRD_SEGMENT_MIB)),
        rerun_connect=None if url is None else loopback_url(url, '--rerun-connect'),
        state_dir=opts.get("state_dir"), service_id=str(service_id),
        queue_size=int(opts.get("queue_size", 4096)), display_hz=float(opts.get("display_hz", 100.0)),
        queue_bytes=_mib(opts.get("queue_mib", 256), "queue_mib"),
        max_payload_bytes=_mib(opts.get("max_payload_mib", 16), "max_payload_mib"),
        actuators=tuple(names), truths=_truths(opts.get("truth")), shard=_shard(opts.get("shard")),
        zenoh_mode=str(opts.get("zenoh_mode", "peer")), workers=int(opts.get("workers") or 0),
        judge=str(opts.get("judge", JUDGES[0])),
    )
