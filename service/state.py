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
"""

from __future__ import annotations

import logging
import os
import secrets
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


class ModelStore:
    """Latest models per actuator on disk.

    Parameters
    ----------
    root : the state directory (created if missing).

    Raises
    ------
    StateError — the directory cannot be created or written.
    """

    def __init__(self, root: Path):
        self.root = Path(root)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            probe = self.root / f".probe-{os.getpid()}"
            probe.write_text("")
            probe.unlink()
        except OSError as exc:
            raise StateError(f"state dir {self.root} is not writable: {exc.strerror or exc}") from None
        self.write_errors = 0

    def save(self, vehicle: str, actuator: str, body: str, *, ok: bool) -> None:
        """Store ``body`` (model JSON) as the latest model, and as the latest ok one if ``ok``.

        Raises ``OSError`` on a failed write (counted in ``write_errors``).
        """
        try:
            atomic_write(_path(self.root, vehicle, actuator, LATEST_SUFFIX), body,
                         also=_path(self.root, vehicle, actuator, OK_SUFFIX) if ok else None)
        except OSError:
            self.write_errors += 1
            raise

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
