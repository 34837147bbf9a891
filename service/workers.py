"""``servoid serve --workers N``: N shards of the service behind one zenoh hub on this host.

This process identifies nothing. It opens a zenoh **router** on the service's endpoints (drivers,
``servoid watch`` and ``get`` clients connect to it as to one service) and on a private loopback
port, and starts N child processes ``servoid serve --shard k/N --zenoh-mode client --connect <that
port>``. Each child serves the vehicles of its shard (:func:`servoid.core.wire.shard_keys`: by the
last character of the vehicle's name) with its own service id ``<id>-k``, state ``DIR/shard-k`` and
recording ``FILE-shard-k.rrd``. They meet only on zenoh: batches reach a child through its
subscriptions, a ``get`` on ``servoid/**/model`` is answered by every child's queryable through the
router. The same shards run on several machines behind a zenoh router with ``--shard k/N`` by hand
(docs/architecture.md, "Fleets").

A child that exits on its own is reported and started again (at most once per
:data:`RESTART_S` each). SIGINT/SIGTERM stop the children (SIGTERM, SIGKILL after
:data:`STOP_TIMEOUT_S`), then the hub; the exit status is 0 when every child stopped cleanly.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import zenoh

from servoid.edge.bus import endpoints, make_config, open_session, threads_said
from servoid.edge.process import die_with_parent

from servoid.service.config import ServeConfig

PROG = "servoid serve"
RESTART_S = 5.0
STOP_TIMEOUT_S = 10.0
#: Options a child gets from this process instead of the command line (with a value each).
_REPLACED = {"--workers", "--listen", "--zenoh-listen", "--connect", "--zenoh-connect", "--id", "--state-dir", "--rrd",
             "--shard", "--zenoh-mode"}


def child_argv(argv: list[str], config: ServeConfig, shard: int, hub: str) -> list[str]:
    """The command line of shard ``shard``: the user's options minus those replaced per shard."""
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
            continue
        name = arg.split("=", 1)[0]
        if name in _REPLACED:
            skip = "=" not in arg
            continue
        out.append(arg)
    out += ["--shard", f"{shard}/{config.workers}", "--zenoh-mode", "client", "--connect", hub,
            "--id", f"{config.service_id}-{shard}"]
    if config.state_dir is not None:
        out += ["--state-dir", str(Path(config.state_dir) / f"shard-{shard}")]
    if config.rrd is not None:
        rrd = Path(config.rrd)
        out += ["--rrd", str(rrd.with_name(f"{rrd.stem}-shard-{shard}{rrd.suffix or '.rrd'}"))]
    return [sys.executable, "-m", "servoid.cli", "serve", *out]


@dataclass
class _Child:
    shard: int
    argv: list[str]
    process: subprocess.Popen | None = None
    started: float = 0.0
    ready: bool = False
    restarts: int = 0


class Workers:
    """The hub and its shards (use :func:`run_workers`)."""

    def __init__(self, argv: list[str], config: ServeConfig, out: TextIO, err: TextIO):
        self.config, self.out, self.err = config, out, err
        self.argv = argv
        self.session: zenoh.Session | None = None
        self.children: list[_Child] = []
        self._lock = threading.Lock()
        self._all_ready = threading.Event()

    def _say(self, text: str) -> None:
        with self._lock:
            print(f"{PROG}: {text}", file=self.out, flush=True)

    def open_hub(self) -> str:
        """The router; returns the private endpoint the shards connect to."""
        cfg = self.config
        zconf = make_config(mode="router", listen=[*cfg.listen, "tcp/127.0.0.1:0"], connect=cfg.connect,
                            config_file=cfg.zenoh_config)
        self.session = open_session(zconf)
        listening = endpoints(zconf, "listen")
        self._say(f"hub: zenoh router listening on {', '.join(listening[:-1]) or 'nothing'} for drivers and clients, "
                  f"{listening[-1]} for {cfg.workers} shard(s) (multicast scouting off, {threads_said()})")
        return listening[-1]

    def start(self, hub: str) -> None:
        for k in range(self.config.workers):
            child = _Child(k, child_argv(self.argv, self.config, k, hub))
            self.children.append(child)
            self._spawn(child)

    def _spawn(self, child: _Child) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        child.process = subprocess.Popen(child.argv, stdout=subprocess.PIPE, stderr=None, text=True, env=env,
                                         start_new_session=True,  # the terminal's ^C reaches this process only
                                         preexec_fn=die_with_parent)
        child.started, child.ready = time.monotonic(), False
        threading.Thread(target=self._forward, args=(child, child.process), daemon=True).start()

    def _forward(self, child: _Child, process: subprocess.Popen) -> None:
        """The child's lines, marked with its shard; notes when it is ready."""
        prefix = f"{PROG} [shard {child.shard}/{self.config.workers}]:"
        for line in process.stdout:
            text = line.rstrip("\n")
            if text.startswith(f"{PROG}:"):
                text = prefix + text[len(PROG) + 1:]
            with self._lock:
                print(text, file=self.out, flush=True)
            if not child.ready and "ready (service id" in text:
                child.ready = True
                if all(c.ready for c in self.children) and len(self.children) == self.config.workers:
                    self._all_ready.set()

    def supervise(self, stop: threading.Event, ready: threading.Event | None) -> None:
        announced = False
        while not stop.is_set():
            if not announced and self._all_ready.is_set():
                ids = ", ".join(f"{self.config.service_id}-{c.shard}" for c in self.children)
                self._say(f"ready (service id {self.config.service_id}: {len(self.children)} shards, {ids})")
                announced = True
                if ready is not None:
                    ready.set()
            for child in self.children:
                code = child.process.poll()
                if code is None:
                    continue
                if time.monotonic() - child.started < RESTART_S:
                    continue
                child.restarts += 1
                self._say(f"shard {child.shard} exited with status {code}; starting it again "
                          f"(restart {child.restarts})")
                self._spawn(child)
            stop.wait(0.2)

    def stop(self) -> int:
        """Stop every child, then the hub; 0 when all stopped cleanly."""
        live = [c for c in self.children if c.process is not None and c.process.poll() is None]
        for child in live:
            child.process.send_signal(signal.SIGTERM)
        status = 0
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for child in self.children:
            if child.process is None:
                continue
            try:
                code = child.process.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                child.process.kill()
                code = child.process.wait()
                self._say(f"shard {child.shard} did not stop within {STOP_TIMEOUT_S:g} s: killed")
            status = status or (0 if code == 0 else 1)
        if self.session is not None:
            self.session.close()
            self.session = None
        self._say(f"stopped: {len(self.children)} shard(s)"
                  + (f", {sum(c.restarts for c in self.children)} restart(s)" if any(c.restarts for c in self.children)
                     else ""))
        return status


def run_workers(argv: list[str], config: ServeConfig, stop: threading.Event, *,
                ready: threading.Event | None = None, out: TextIO = sys.stdout, err: TextIO = sys.stderr) -> int:
    """Run the hub and ``config.workers`` shards until ``stop`` is set; returns the exit status."""
    workers = Workers(argv, config, out, err)
    try:
        hub = workers.open_hub()
    except zenoh.ZError as exc:
        print(f"{PROG}: cannot open the zenoh hub: {exc}", file=err, flush=True)
        return 1
    try:
        workers.start(hub)
        workers.supervise(stop, ready)
    finally:
        status = workers.stop()
    return status
