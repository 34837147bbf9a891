"""Reading closed-loop data files (CSV with a header row, NPZ) into :class:`~servoid.core.Signals`.

Every problem becomes a :class:`DataFileError` with one line naming the file, column and row.
"""

from __future__ import annotations

import csv
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from servoid.core import DataShapeError, Signals
from servoid.core.errors import DataFileError

#: A step in ``t`` larger than this many sample periods starts a new segment (a gap).
GAP_FACTOR = 1.5
#: Steps in ``t`` may deviate this much (relative) from the median before the file is "not uniform".
JITTER_TOLERANCE = 0.05
#: The most an ``.npz`` may decompress to, all members together [bytes] (counted while reading the
#: members themselves: a zip's size fields are claims; 146 kB of deflated zeros can unpack to 7 GB).
MAX_NPZ_BYTES = 1 << 30


@dataclass(frozen=True, slots=True, eq=False)
class Columns:
    """Named columns of a data file, each ``(n_samples,)`` float64."""

    path: Path
    data: dict[str, np.ndarray]

    def pick(self, names: list[str], role: str) -> np.ndarray:
        missing = [n for n in names if n not in self.data]
        if missing:
            raise DataFileError(
                f"{self.path}: column(s) {', '.join(missing)} for {role} not found; "
                f"available: {', '.join(self.data) or '(none)'}"
            )
        return np.column_stack([self.data[n] for n in names])


def read_columns(path: str | Path) -> Columns:
    """Read ``.csv`` (header row of names) or ``.npz`` (arrays by name)."""
    p = Path(path)
    if not p.is_file():
        raise DataFileError(f"{p}: no such file")
    suffix = p.suffix.lower()
    if suffix == ".csv":
        return Columns(p, _read_csv(p))
    if suffix == ".npz":
        return Columns(p, _read_npz(p))
    raise DataFileError(f"{p}: unsupported file type {suffix or '(none)'}; use .csv, .npz or .tlog with --mapping")


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    try:
        with path.open(newline="") as fh:
            rows = csv.reader(fh)
            header = next(rows, None)
            if not header:
                raise DataFileError(f"{path}: empty file (a header row of column names is required)")
            names = [h.strip() for h in header]
            if len(set(names)) != len(names) or any(not n for n in names):
                raise DataFileError(f"{path}: header has empty or duplicate column names: {names}")
            values: list[list[float]] = [[] for _ in names]
            for line_no, row in enumerate(rows, start=2):
                if not row or all(not cell.strip() for cell in row):
                    continue
                if len(row) != len(names):
                    raise DataFileError(f"{path}:{line_no}: {len(row)} cells, header has {len(names)}")
                for col, cell in enumerate(row):
                    try:
                        values[col].append(float(cell))
                    except ValueError:
                        raise DataFileError(
                            f"{path}:{line_no}: column {names[col]!r} has a non-numeric cell {cell.strip()[:40]!r}"
                        ) from None
    except UnicodeDecodeError:
        raise DataFileError(f"{path}: not a text CSV file") from None
    except csv.Error as exc:  # e.g. a cell over the csv module's 128 KiB field limit
        raise DataFileError(f"{path}: not a readable CSV file ({exc})") from None
    return {n: np.asarray(v, dtype=np.float64) for n, v in zip(names, values)}


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with path.open("rb") as fh, np.load(fh, allow_pickle=False) as npz:  # fh: closed even when not a zip
            out = {}
            budget = MAX_NPZ_BYTES
            for name in npz.files:
                budget -= _check_npy_size(npz.zip, name, path, budget)
                arr = npz[name]
                if arr.dtype.kind not in "biuf":
                    raise DataFileError(f"{path}: array {name!r} is not numeric (dtype {arr.dtype})")
                arr = np.asarray(arr, dtype=np.float64)
                if arr.ndim == 2 and arr.shape[1] == 1:
                    arr = arr[:, 0]
                if arr.ndim == 2:
                    for k in range(arr.shape[1]):
                        out[f"{name}{k + 1}"] = arr[:, k]
                elif arr.ndim == 1:
                    out[name] = arr
                else:
                    raise DataFileError(f"{path}: array {name!r} has shape {arr.shape}; expected 1-D or 2-D")
            return out
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        if isinstance(exc, DataFileError):
            raise
        raise DataFileError(f"{path}: not a readable .npz file ({exc})") from None


def _check_npy_size(archive: zipfile.ZipFile, name: str, path: Path, budget: int) -> int:
    """The bytes a member really decompresses to (read through once, at most ``budget``), after
    refusing a header that claims more data than that (before numpy allocates it)."""
    member = name if name in archive.namelist() else f"{name}.npy"
    with archive.open(member) as fh:
        version = np.lib.format.read_magic(fh)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _fortran, dtype = read_header(fh)
        header = total = fh.tell()
        while chunk := fh.read(1 << 20):
            total += len(chunk)
            if total > budget:
                raise DataFileError(f"{path}: decompresses to more than {MAX_NPZ_BYTES >> 20} MiB "
                                    f"(at array {name!r})")
    held = total - header
    # A dimension larger than the data (or 4096 for empty arrays) is a hostile header, e.g. (0, 10**12).
    if math.prod(shape) * dtype.itemsize > held or any(d > max(held, 4096) for d in shape):
        raise DataFileError(f"{path}: array {name!r} claims shape {shape} ({dtype}) but holds less data")
    return total


def sample_period(t: np.ndarray, path: Path) -> tuple[float, np.ndarray]:
    """``ts`` from a time column ``t`` [s] and a segment id per sample (gaps start new segments)."""
    if len(t) < 2:
        raise DataFileError(f"{path}: column 't' needs at least 2 samples to give the sample period")
    if not np.isfinite(t).all():
        raise DataFileError(f"{path}: column 't' contains NaN or infinite values")
    dt = np.diff(t)
    if (dt <= 0).any():
        k = int(np.argmax(dt <= 0))
        raise DataFileError(f"{path}: column 't' does not increase at row {k + 3} ({t[k]} -> {t[k + 1]})")
    ts = float(np.median(dt))
    gap = dt > GAP_FACTOR * ts
    regular = dt[~gap]
    if np.abs(regular - ts).max(initial=0.0) > JITTER_TOLERANCE * ts:
        raise DataFileError(
            f"{path}: column 't' is not uniformly sampled (steps {regular.min():.6g}..{regular.max():.6g} s); "
            "resample it or pass --ts"
        )
    return supported_period(regular), np.concatenate([[0], np.cumsum(gap)])


def supported_period(steps: np.ndarray) -> float:
    """The mean of uniform time steps, rounded to the digits their spread supports.

    A ``t`` column written as ``k * 0.005`` reads back with steps like ``0.004999999999999005``
    (rounding in the file and in the subtraction); reporting that as the sample period would claim
    twelve digits the data do not carry. The spread of the steps (at least 1e-12 relative) says
    how many significant digits are real (never fewer than 3).
    """
    mean = float(np.mean(steps))
    spread = max(float(np.abs(steps - mean).max(initial=0.0)) / mean, 1e-12)
    digits = max(3, int(math.floor(-math.log10(spread))))
    return float(f"{mean:.{digits}g}")


def load_signals(path: str | Path, *, r: list[str], u: list[str], y: list[str],
                 ts: float | None = None) -> Signals:
    """Signals from a CSV/NPZ file; ``ts`` from ``--ts`` or the column ``t``."""
    cols = read_columns(path)
    arrays = {role: cols.pick(names, role) for role, names in (("r", r), ("u", u), ("y", y))}
    segments = None
    if ts is None:
        if "t" not in cols.data:
            raise DataFileError(f"{cols.path}: no column 't'; pass the sample period with --ts SECONDS")
        ts, segments = sample_period(cols.data["t"], cols.path)
    elif not (math.isfinite(ts) and ts > 0):
        raise DataFileError(f"--ts must be a positive number of seconds, got {ts}")
    try:
        return Signals(r=arrays["r"], u=arrays["u"], y=arrays["y"], ts=ts, segments=segments)
    except DataShapeError as exc:
        raise DataFileError(f"{cols.path}: {exc}") from None


def write_csv(path: str | Path, columns: dict[str, np.ndarray]) -> None:
    """Write equal-length columns with a header row (full float precision)."""
    names = list(columns)
    table = np.column_stack([np.asarray(columns[n], dtype=np.float64) for n in names])
    np.savetxt(path, table, delimiter=",", header=",".join(names), comments="", fmt="%.17g")
