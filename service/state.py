"""The service's state directory: the latest model per actuator, written atomically.

Layout: ``<state_dir>/<vehicle>/<actuator>.json`` (latest model) and ``<actuator>.ok.json`` (latest
model whose status is ``ok``), each one ``servoid.model/1`` object. File names are built only from
names that pass :func:`servoid.core.wire.check_name` (letters, digits, ``_``, ``-``), never from
raw bus input, so nothing can point outside the directory.

Writes go to a temporary file in the same directory, fsynced, then ``os.replace`` and an fsync of
the directory: a reader (or a restart after SIGKILL or a power cut) sees the old file or the new
one, never a torn one. Nothing in the directory is trusted on reading (docs/resources.md, "State
directory"): symbolic links are not followed, only regular files of bounded size and depth are
read, and temporary files of interrupted writes are removed.

A write costs about a millisecond of the caller's time, and the disk's flush now and then far more
(docs/resources.md, "Persisting a fleet"): :meth:`ModelStore.save` writes at once, for what a restart
must serve exactly; :meth:`ModelStore.save_later` leaves a stream's body to a writer thread, at most
one write per stream and ``repeat_period_s``, the latest body winning, never over a newer one.
"""

from __future__ import annotations

import logging
import math
import os
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from servoid.core.errors import DataShapeError, ResourceError
from servoid.core.model import Model
from servoid.core.wire import check_name
from servoid.edge.documents import loads_json, read_text

log = logging.getLogger(__name__)

LATEST_SUFFIX = ".json"
OK_SUFFIX = ".ok.json"


class StateError(ResourceError):
    """The state directory cannot be used (not creatable, not writable)."""


@dataclass(frozen=True, slots=True)
class StoredModel:
    """A model JSON found in the state directory, validated; ``ok_only``: from the ``.ok.json`` file."""

    vehicle: str
    actuator: str
    body: str
    ok_only: bool


def _path(root: Path, vehicle: str, actuator: str, suffix: str) -> Path:
    return root / check_name(vehicle, "vehicle") / f"{check_name(actuator, 'actuator')}{suffix}"


#: Temporary files of a write in progress: ``.<name>.<random>.tmp`` (and its ``.also`` link).
_TMP_PREFIX, _TMP_SUFFIXES = ".", (".tmp", ".tmp.also")


def _open_dir(root: Path, name: str | None = None) -> int:
    """A descriptor of ``root`` (or of its entry ``name``, created if missing), never through a
    symbolic link: ``O_NOFOLLOW`` on the last component."""
    flags = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW
    if name is None:
        return os.open(root, flags)
    root_fd = os.open(root, os.O_RDONLY | os.O_DIRECTORY)
    try:
        try:
            os.mkdir(name, 0o755, dir_fd=root_fd)
        except FileExistsError:
            pass
        return os.open(name, flags, dir_fd=root_fd)
    finally:
        os.close(root_fd)


def atomic_write(path: Path, text: str, *, also: Path | None = None) -> None:
    """Write ``text`` to ``path`` (and the same bytes to ``also``, a sibling) through a temporary
    sibling and ``os.replace``, fsyncing the file and then the directory, so that after a crash or a
    power cut the file is the old one or the new one. ``also`` gets a hard link of the temporary
    file, not a second write. The parent directory is entered without following a symbolic link."""
    dir_fd = _open_dir(path.parent.parent, path.parent.name)
    tmp = f"{_TMP_PREFIX}{path.name}.{secrets.token_hex(6)}{_TMP_SUFFIXES[0]}"
    extra = None
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644, dir_fd=dir_fd)
        try:
            os.fchmod(fd, 0o644)  # whatever the umask: state files are meant to be read by tools
            data = text.encode("utf-8")
            while data:
                data = data[os.write(fd, data):]
            os.fsync(fd)
        finally:
            os.close(fd)
        if also is not None:
            extra = f"{tmp}.also"
            os.link(tmp, extra, src_dir_fd=dir_fd, dst_dir_fd=dir_fd, follow_symlinks=False)
            os.replace(extra, also.name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
            extra = None
        os.replace(tmp, path.name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
        tmp = None
        os.fsync(dir_fd)
    except BaseException:
        for leftover in (tmp, extra):
            if leftover is not None:
                try:
                    os.unlink(leftover, dir_fd=dir_fd)
                except OSError:
                    pass
        raise
    finally:
        os.close(dir_fd)


#: Seconds between two deferred writes of one stream (:meth:`ModelStore.save_later`), and how often the writer looks.
REPEAT_PERIOD_S = 5.0
WRITER_TICK_S = 0.25


class ModelStore:
    """Latest models per actuator on disk.

    Parameters
    ----------
    root : the state directory (created if missing).
    repeat_period_s : at most one deferred write per stream in this time (:meth:`save_later`).
    on_error : called with the ``OSError`` of a deferred write (in the writer thread).

    Raises
    ------
    StateError — the directory cannot be created or written.
    """

    def __init__(self, root: Path, *, repeat_period_s: float = REPEAT_PERIOD_S,
                 on_error: Callable[[OSError], None] | None = None):
        self.root = Path(root)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            probe = self.root / f".probe-{os.getpid()}"
            probe.write_text("")
            probe.unlink()
        except OSError as exc:
            raise StateError(f"state dir {self.root} is not writable: {exc.strerror or exc}") from None
        self.write_errors = 0
        self.deferred_writes = 0  # written by the writer thread
        self.repeat_period_s, self._on_error = float(repeat_period_s), on_error
        self._pending: dict[tuple[str, str], tuple[str, bool, float, int]] = {}  # → body, ok, due, sequence
        self._sequence = 0  # of every save and save_later, under _pending_lock
        self._written: dict[tuple[str, str], int] = {}  # the sequence of what is on disk, under _write_lock
        self._pending_lock, self._write_lock = threading.Lock(), threading.Lock()
        self._stop = threading.Event()
        self._writer: threading.Thread | None = None

    def save(self, vehicle: str, actuator: str, body: str, *, ok: bool) -> None:
        """Store ``body`` (model JSON) as the latest model, and as the latest ok one if ``ok``, now (a deferred
        body of the stream is dropped: this one is newer).

        Raises ``OSError`` on a failed write (counted in ``write_errors``).
        """
        stream = (check_name(vehicle, "vehicle"), check_name(actuator, "actuator"))
        with self._pending_lock:
            self._sequence += 1
            sequence = self._sequence
            self._pending.pop(stream, None)
        self._write(stream, body, ok, sequence)

    def save_later(self, vehicle: str, actuator: str, body: str, *, ok: bool) -> None:
        """:meth:`save`, by the writer thread within ``repeat_period_s`` of the stream's first deferred body since
        its last write; a later body of the stream replaces the one waiting."""
        stream = (check_name(vehicle, "vehicle"), check_name(actuator, "actuator"))
        with self._pending_lock:
            self._sequence += 1
            waiting = self._pending.get(stream)
            due = waiting[2] if waiting is not None else time.monotonic() + self.repeat_period_s
            self._pending[stream] = (body, ok, due, self._sequence)
        if self._writer is None:
            self._writer = threading.Thread(target=self._write_due, name="servoid-state", daemon=True)
            self._writer.start()

    def close(self) -> None:
        """Write every deferred body now and stop the writer thread (a clean stop loses none)."""
        self._stop.set()
        if self._writer is not None:
            self._writer.join()
        self._write_pending(math.inf)

    def _write_due(self) -> None:
        while not self._stop.wait(WRITER_TICK_S):
            self._write_pending(time.monotonic())

    def _write_pending(self, now: float) -> None:
        with self._pending_lock:
            due = [(stream, entry) for stream, entry in self._pending.items() if entry[2] <= now]
            for stream, _ in due:
                del self._pending[stream]
        for stream, (body, ok, _, sequence) in due:
            try:
                self._write(stream, body, ok, sequence)
                self.deferred_writes += 1
            except OSError as exc:
                if self._on_error is not None:
                    self._on_error(exc)

    def _write(self, stream: tuple[str, str], body: str, ok: bool, sequence: int) -> None:
        vehicle, actuator = stream
        with self._write_lock:
            if self._written.get(stream, 0) > sequence:
                return  # a newer body of the stream is on disk already (saved while this one waited)
            try:
                atomic_write(_path(self.root, vehicle, actuator, LATEST_SUFFIX), body,
                             also=_path(self.root, vehicle, actuator, OK_SUFFIX) if ok else None)
            except OSError:
                self.write_errors += 1
                raise
            self._written[stream] = sequence

    def load(self) -> list[StoredModel]:
        """Every valid stored model; anything else is skipped with a warning: symbolic links, files
        that are not regular, too large or too deep, foreign or corrupt JSON. Temporary files left
        by an interrupted write are removed."""
        out = []
        with os.scandir(self.root) as entries:
            vehicles = sorted((e for e in entries if not e.name.startswith(".")), key=lambda e: e.name)
        for entry in vehicles:
            if entry.is_symlink() or not entry.is_dir(follow_symlinks=False):
                log.warning("state: skipping %s: not a directory (symbolic links are not followed)", entry.path)
                continue
            try:
                dir_fd = _open_dir(self.root, entry.name)
            except OSError as exc:
                log.warning("state: skipping %s: %s", entry.path, exc.strerror or exc)
                continue
            try:
                for name in sorted(os.listdir(dir_fd)):
                    if name.startswith(_TMP_PREFIX) and name.endswith(_TMP_SUFFIXES):
                        self._remove_stale(dir_fd, Path(entry.path) / name)
                    elif name.endswith(LATEST_SUFFIX):
                        stored = self._read(entry.name, Path(entry.path) / name, dir_fd)
                        if stored is not None:
                            out.append(stored)
            finally:
                os.close(dir_fd)
        return out

    @staticmethod
    def _remove_stale(dir_fd: int, path: Path) -> None:
        try:
            os.unlink(path.name, dir_fd=dir_fd)
            log.info("state: removed %s, left by an interrupted write", path)
        except OSError as exc:
            log.warning("state: cannot remove %s: %s", path, exc.strerror or exc)

    def _read(self, vehicle: str, path: Path, dir_fd: int) -> StoredModel | None:
        name = path.name
        ok_only = name.endswith(OK_SUFFIX)
        actuator = name[:-len(OK_SUFFIX)] if ok_only else name[:-len(LATEST_SUFFIX)]
        try:
            check_name(vehicle, "vehicle")
            check_name(actuator, "actuator")
            body = read_text(name, "state file", dir_fd=dir_fd, follow_symlinks=False)
            obj = loads_json(body, str(path))
            Model.from_dict(obj)
            if obj.get("vehicle") != vehicle or obj.get("actuator") != actuator:
                raise DataShapeError(f"names inside ({obj.get('vehicle')}/{obj.get('actuator')}) differ from the path")
        except (OSError, ValueError, AttributeError) as exc:
            log.warning("state: skipping %s: %s", path, exc)
            return None
        return StoredModel(vehicle, actuator, body, ok_only)
