"""Sampled closed-loop signals: the identifier's input.

Array convention (used throughout servoid): a time series is ``float64`` shaped
``(n_samples, n_channels)``; a SISO signal is ``(n, 1)`` and is never squeezed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from servoid.core.errors import DataShapeError


def as_timeseries(values, name: str) -> np.ndarray:
    """Return ``values`` as a read-only ``(n_samples, n_channels)`` float64 array.

    A 1-D input becomes one channel. NaN or infinite entries are rejected, naming the
    array and the first bad sample.
    """
    try:
        arr = np.array(values, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise DataShapeError(f"{name}: not numeric ({exc})") from None
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise DataShapeError(f"{name}: expected shape (n_samples, n_channels), got {arr.shape}")
    if arr.shape[1] == 0:
        raise DataShapeError(f"{name}: has no channels")
    bad = ~np.isfinite(arr)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise DataShapeError(
            f"{name}: {int(bad.sum())} non-finite value(s), first at sample {row} channel {col}"
        )
    arr.setflags(write=False)
    return arr


def as_seconds(value, name: str) -> float:
    """A finite positive number of seconds, or :class:`DataShapeError` naming ``name``."""
    try:
        seconds = float(value)
    except (TypeError, ValueError):
        seconds = float("nan")
    if not (np.isfinite(seconds) and seconds > 0):
        raise DataShapeError(f"{name} must be a positive number of seconds, got {value!r}")
    return seconds


@dataclass(frozen=True, slots=True, eq=False)
class Signals:
    """Closed-loop data of one actuator.

    Parameters
    ----------
    r : (n_samples, n_r) float64
        Exogenous excitation (reference ``r1`` and/or input-additive ``r2``), known and
        independent of the noises.
    u : (n_samples, n_u) float64
        Plant input (actuator command).
    y : (n_samples, n_y) float64
        Plant output (measured feedback).
    ts : float
        Sample period [s], > 0.
    segments : (n_samples,) int64, optional
        Segment id per sample; a change of id marks a gap (no correlation pair spans it).
        Default: one segment.
    """

    r: np.ndarray
    u: np.ndarray
    y: np.ndarray
    ts: float
    segments: np.ndarray | None = field(default=None)

    def __post_init__(self) -> None:
        r, u, y = (as_timeseries(v, name) for v, name in ((self.r, "r"), (self.u, "u"), (self.y, "y")))
        if not (len(r) == len(u) == len(y)):
            raise DataShapeError(
                f"r, u and y must have the same number of samples, got {len(r)}, {len(u)}, {len(y)}"
            )
        ts = as_seconds(self.ts, "ts")
        seg = None
        if self.segments is not None:
            seg = np.array(self.segments, dtype=np.int64).reshape(-1)
            if len(seg) != len(r):
                raise DataShapeError(f"segments must have {len(r)} entries, got {len(seg)}")
            seg.setflags(write=False)
        for name, value in (("r", r), ("u", u), ("y", y), ("ts", ts), ("segments", seg)):
            object.__setattr__(self, name, value)

    @property
    def n_samples(self) -> int:
        return self.r.shape[0]

    def split(self, fraction: float) -> tuple["Signals", "Signals"]:
        """Split into (first ``fraction`` of samples, the rest), e.g. estimation / validation."""
        if not 0 < fraction < 1:
            raise DataShapeError(f"fraction must be in (0, 1), got {fraction}")
        k = int(round(self.n_samples * fraction))
        return self[:k], self[k:]

    def __getitem__(self, index: slice) -> "Signals":
        if not isinstance(index, slice):
            raise TypeError("Signals supports slicing only")
        seg = None if self.segments is None else self.segments[index]
        return Signals(r=self.r[index], u=self.u[index], y=self.y[index], ts=self.ts, segments=seg)

    def segment_bounds(self) -> list[tuple[int, int]]:
        """``[(start, stop), …]`` of the contiguous segments."""
        if self.segments is None or self.n_samples == 0:
            return [(0, self.n_samples)]
        cuts = np.flatnonzero(np.diff(self.segments)) + 1
        edges = [0, *cuts.tolist(), self.n_samples]
        return list(zip(edges[:-1], edges[1:]))
