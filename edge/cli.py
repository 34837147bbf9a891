"""Command-line plumbing shared by every ``servoid`` subcommand.

The CLI contract (docs/contracts.md): bad arguments or input exit with status 2 and **one** line on
stderr, never a usage block or a traceback; long-running commands stop cleanly on SIGINT/SIGTERM
with status 0; a closed stdout (``… | head``) ends a command with status 1 and one line.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from typing import TypeVar

from servoid.core.errors import UsageError

USAGE_STATUS = 2
T = TypeVar("T")


class CommandParser(argparse.ArgumentParser):
    """argparse that raises :class:`UsageError` instead of printing a usage block and exiting.

    The command's ``main`` turns it into its one-line message with :func:`usage_failure`; ``--help``
    still prints and exits 0 as usual.
    """

    def error(self, message: str):
        raise UsageError(message)


def usage_failure(prog: str, exc: BaseException | str) -> int:
    """Print ``PROG: error: MESSAGE`` (one line) on stderr and return the usage exit status."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    print(f"{prog}: error: {text}", file=sys.stderr)
    return USAGE_STATUS


def configure(prog: str, build: Callable[[list[str] | None], T], argv: list[str] | None) -> T | int:
    """``build(argv)`` (a parser, or a config's ``from_args``), or the exit status to return instead:
    2 after a one-line :class:`UsageError`, 0 after ``--help``."""
    try:
        return build(argv)
    except UsageError as exc:
        return usage_failure(prog, exc)
    except SystemExit as exc:  # --help printed its text
        return int(exc.code or 0)


def parse_command(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace | int:
    """The parsed arguments, or the exit status to return: 2 after a one-line error, 0 after ``--help``."""
    return configure(parser.prog, parser.parse_args, argv)


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event | Callable[[], None]) -> Iterator[None]:
    """Within the block SIGINT and SIGTERM request a stop; the previous handlers come back after.

    ``stop`` is an Event to set or a function to call, once, by a thread of its own: a handler that set
    the Event itself would take the Event's lock, which the interrupted main thread may hold (in
    ``stop.wait``, or in the handler of an earlier signal: a killed hub's shards hung so, in nested
    handlers), and wait for it forever. The handler only writes a byte to a pipe. Signals can only be
    handled on the main thread: elsewhere (a command run from a test's worker thread) this does nothing.
    """
    request = stop.set if isinstance(stop, threading.Event) else stop
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    wake_r, wake_w = os.pipe()

    def relay() -> None:
        if os.read(wake_r, 1):  # b"": the block ended without a signal
            request()

    relay_thread = threading.Thread(target=relay, name="stop-on-signal", daemon=True)
    relay_thread.start()
    previous = {signum: signal.signal(signum, lambda *_: os.write(wake_w, b"\0"))
                for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        os.close(wake_w)
        relay_thread.join(timeout=5.0)
        os.close(wake_r)


def silence_broken_stdout() -> None:
    """Point a broken stdout at /dev/null, so that the interpreter's last flush cannot fail again."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)
