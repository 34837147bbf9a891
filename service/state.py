"""The service's state directory: the latest model per actuator, written atomically.

Layout: ``<state_dir>/<vehicle>/<actuator>.json`` (latest model) and ``<actuator>.ok.json`` (latest
model whose status is ``ok``), each one ``servoid.model/1`` object. File names are built only from
names that pass :func:`servoid.core.wire.check_name` (letters, digits, ``_``, ``-``), never from
raw bus input, so nothing can point outside the directory.

Writes go to a temporary file in the same directory, then ``os.replace``: a reader (or a restart
after SIGKILL) sees the old file or the new one, never a torn one.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from servoid.core.errors import DataShapeError, ResourceError
from servoid.core.model import Model
from servoid.core.wire import check_name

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


def atomic_write(path: Path, text: str, *, also: Path | None = None) -> None:
    """Write ``text`` to ``path`` (and the same bytes to ``also``) through a temporary sibling and
    ``os.replace``; ``also`` gets a hard link of the temporary file, not a second write."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    extra = None
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; state files are meant to be read by tools
        if also is not None:
            extra = f"{tmp}.also"
            try:
                os.link(tmp, extra)
            except OSError:  # a filesystem without hard links: write the copy
                extra = None
                atomic_write(also, text)
            else:
                os.replace(extra, also)
                extra = None
        os.replace(tmp, path)
    except BaseException:
        for leftover in (tmp, extra):
            if leftover is not None:
                try:
                    os.unlink(leftover)
                except OSError:
                    pass
        raise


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
        """Every valid stored model; unreadable or foreign files are skipped with a warning."""
        out = []
        for vehicle_dir in sorted(p for p in self.root.iterdir() if p.is_dir()):
            for path in sorted(vehicle_dir.glob("*.json")):
                stored = self._read(vehicle_dir.name, path)
                if stored is not None:
                    out.append(stored)
        return out

    def _read(self, vehicle: str, path: Path) -> StoredModel | None:
        name = path.name
        ok_only = name.endswith(OK_SUFFIX)
        actuator = name[:-len(OK_SUFFIX)] if ok_only else name[:-len(LATEST_SUFFIX)]
        try:
            check_name(vehicle, "vehicle")
            check_name(actuator, "actuator")
            body = path.read_text(encoding="utf-8")
            obj = json.loads(body)
            Model.from_dict(obj)
            if obj.get("vehicle") != vehicle or obj.get("actuator") != actuator:
                raise DataShapeError(f"names inside ({obj.get('vehicle')}/{obj.get('actuator')}) differ from the path")
        except (OSError, ValueError) as exc:
            log.warning("state: skipping %s: %s", path, exc)
            return None
        return StoredModel(vehicle, actuator, body, ok_only)
