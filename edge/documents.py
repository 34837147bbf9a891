"""Bounded readers for the small documents servoid is handed: mapping and service TOML, truth and
state JSON (docs/resources.md, "Files").

Each read is bounded before anything is parsed: the file must be a regular file (a FIFO or a
device would block or never end), at most ``max_bytes`` long, and, for the state directory, not a
symbolic link (``O_NOFOLLOW``). Each parse is bounded in nesting depth: Python's JSON and TOML
parsers recurse once per level, and a file of a few kB of brackets would otherwise end in a
``RecursionError`` traceback instead of a one-line error.
"""

from __future__ import annotations

import json
import os
import stat
import tomllib
from pathlib import Path
from typing import Any

from servoid.core.errors import DataFileError

#: Nesting deeper than this is refused (servoid's own documents nest at most 6 levels).
MAX_DEPTH = 32
#: The largest document read [bytes] (servoid's largest, a model JSON with its band, is ~100 kB).
MAX_DOCUMENT_BYTES = 4 << 20


class DocumentError(DataFileError):
    """A document that is not a regular file, too large, too deep, or not valid JSON/TOML."""


def read_text(path: str | Path, what: str, *, max_bytes: int = MAX_DOCUMENT_BYTES, dir_fd: int | None = None,
              follow_symlinks: bool = True) -> str:
    """The text of a regular file of at most ``max_bytes``; ``dir_fd`` opens ``path`` relative to a
    directory descriptor, ``follow_symlinks=False`` refuses a symbolic link."""
    flags = os.O_RDONLY | os.O_NONBLOCK | (0 if follow_symlinks else os.O_NOFOLLOW)
    try:
        fd = os.open(path, flags, dir_fd=dir_fd)
    except OSError as exc:
        raise DocumentError(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise DocumentError(f"{what} {path}: not a regular file")
        if info.st_size > max_bytes:
            raise DocumentError(f"{what} {path}: {info.st_size} bytes, more than the {max_bytes} allowed")
        data = os.read(fd, max_bytes + 1)
        if len(data) > max_bytes:  # grew since fstat
            raise DocumentError(f"{what} {path}: more than the {max_bytes} bytes allowed")
    except OSError as exc:
        raise DocumentError(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DocumentError(f"{what} {path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def check_depth(doc: Any, what: str, max_depth: int = MAX_DEPTH) -> Any:
    """``doc`` unchanged if its containers nest at most ``max_depth`` levels (iterative walk)."""
    stack = [(doc, 1)]
    while stack:
        item, depth = stack.pop()
        children = item.values() if isinstance(item, dict) else item if isinstance(item, list) else ()
        for child in children:
            if isinstance(child, (dict, list)):
                if depth + 1 > max_depth:
                    raise DocumentError(f"{what}: nested deeper than {max_depth} levels")
                stack.append((child, depth + 1))
    return doc


def loads_json(text: str, what: str, *, max_depth: int = MAX_DEPTH) -> Any:
    try:
        doc = json.loads(text)
    except RecursionError:
        raise DocumentError(f"{what}: nested deeper than {max_depth} levels") from None
    except ValueError as exc:
        raise DocumentError(f"{what}: not valid JSON ({exc})") from None
    return check_depth(doc, what, max_depth)


def loads_toml(text: str, what: str, *, max_depth: int = MAX_DEPTH) -> dict[str, Any]:
    try:
        doc = tomllib.loads(text)
    except RecursionError:
        raise DocumentError(f"{what}: nested deeper than {max_depth} levels") from None
    except ValueError as exc:  # TOMLDecodeError, or an integer literal too long to convert
        raise DocumentError(f"{what}: not valid TOML ({exc})") from None
    return check_depth(doc, what, max_depth)
