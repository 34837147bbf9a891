"""Asynchronous timestamped channels → uniformly sampled blocks on the vehicle's clock.

Pure numerics, used by every driver. Each channel delivers ``(t_us, value)`` pairs at its own rate,
with jitter, duplicates, reordering and gaps; :class:`Aligner` resamples them all onto one grid
``t_k = round(k · 10⁶ / rate_hz)`` µs of *absolute* vehicle time, so that the same run gives the
same samples whether it arrives live, from a log or through another transport.

Rules
-----
* A grid point is emitted once every channel has data past it by ``latency_us`` (the reorder
  window); later-arriving older samples are counted as ``late`` and dropped.
* A grid point is valid when every channel has samples on both sides no further apart than
  ``max_gap_us`` (linear interpolation, or the previous value with ``hold=True``). An invalid point
  is a gap: the next valid point starts a new segment — there is never interpolation across a gap.
* Exact duplicate timestamps keep the first value (counted ``duplicates``).
* :meth:`Aligner.reset` (clock reset, e.g. reboot) flushes what can be emitted and starts a new
  segment on the new clock.

:class:`Unwrapper` turns a wrapping counter (uint32 ``time_boot_ms`` or ``time_usec``) into a
monotonic µs clock and reports resets.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from servoid.core.errors import DataShapeError


#: Timestamps beyond ±2^62 µs (≈ 146 000 years) are counted ``out_of_range`` and dropped.
MAX_TIME_US = 2**62


@dataclass(frozen=True, slots=True, eq=False)
class AlignedBlock:
    """Consecutive valid grid points of one segment: ``t_us (n,)`` uint64, ``values (n, n_channels)``."""

    segment_id: int
    t_us: np.ndarray
    values: np.ndarray


@dataclass(slots=True)
class AlignerCounters:
    received: int = 0
    duplicates: int = 0
    late: int = 0
    non_finite: int = 0
    gaps: int = 0
    resets: int = 0
    resampled: int = 0
    out_of_range: int = 0


@dataclass(frozen=True, slots=True)
class AlignerConfig:
    """``rate_hz`` grid rate; ``max_gap_s`` largest allowed spacing of a channel's samples around a
    grid point; ``latency_s`` reorder window; ``hold`` uses the previous value instead of linear
    interpolation (commands held by a zero-order hold) — one flag for all channels or one per channel."""

    n_channels: int
    rate_hz: float
    max_gap_s: float = 0.1
    latency_s: float = 0.05
    hold: bool | tuple[bool, ...] = False

    def __post_init__(self) -> None:
        if self.n_channels < 1:
            raise DataShapeError(f"n_channels must be >= 1, got {self.n_channels}")
        if not (self.rate_hz > 0 and np.isfinite(self.rate_hz)):
            raise DataShapeError(f"rate_hz must be positive, got {self.rate_hz}")
        if not self.max_gap_s > 0 or self.latency_s < 0:
            raise DataShapeError("max_gap_s must be > 0 and latency_s >= 0")
        if not isinstance(self.hold, bool) and len(self.hold) != self.n_channels:
            raise DataShapeError(f"hold needs one flag per channel ({self.n_channels}), got {len(self.hold)}")

    def holds(self, channel: int) -> bool:
        return self.hold if isinstance(self.hold, bool) else bool(self.hold[channel])


class Aligner:
    """Streaming resampler; see the module docstring. ``push`` raw samples, ``pull`` blocks."""

    def __init__(self, config: AlignerConfig):
        self.config = config
        self._period_us = 1e6 / config.rate_hz
        self._max_gap = config.max_gap_s * 1e6
        self._latency = config.latency_s * 1e6
        self._t: list[np.ndarray] = [np.zeros(0, np.int64) for _ in range(config.n_channels)]
        self._v: list[np.ndarray] = [np.zeros(0) for _ in range(config.n_channels)]
        self._next_k: int | None = None  # first grid index not yet decided
        self._segment = 0
        self._last_valid_k: int | None = None
        self.counters = AlignerCounters()

    # --- input -----------------------------------------------------------------------------
    def push(self, channel: int, t_us, values) -> None:
        """Add samples of one channel (any order; ``t_us`` int µs on the vehicle clock)."""
        if not 0 <= channel < self.config.n_channels:
            raise DataShapeError(f"channel {channel} out of range 0..{self.config.n_channels - 1}")
        t_raw = np.atleast_1d(np.asarray(t_us, dtype=np.float64))
        v = np.atleast_1d(np.asarray(values, dtype=np.float64))
        if t_raw.shape != v.shape:
            raise DataShapeError(f"t_us {t_raw.shape} and values {v.shape} differ")
        self.counters.received += len(t_raw)
        in_range = np.isfinite(t_raw) & (np.abs(t_raw) <= MAX_TIME_US)
        self.counters.out_of_range += int((~in_range).sum())
        if in_range.all():
            t = np.atleast_1d(np.asarray(t_us)).astype(np.int64)
        else:  # slow path: some stamps do not fit int64 at all
            raw = np.atleast_1d(np.asarray(t_us, dtype=object))
            t = np.array([int(x) for x, ok in zip(raw, in_range) if ok], dtype=np.int64)
        v = v[in_range]
        finite = np.isfinite(v)
        self.counters.non_finite += int((~finite).sum())
        t, v = t[finite], v[finite]
        if self._next_k is not None:
            # Samples before the last decided grid point arrived too late to count.
            decided = self._grid_time(self._next_k - 1)
            old = t < decided
            self.counters.late += int(old.sum())
            t, v = t[~old], v[~old]
        if not len(t):
            return
        all_t = np.concatenate([self._t[channel], t])
        all_v = np.concatenate([self._v[channel], v])
        order = np.argsort(all_t, kind="stable")  # stable: the first value of a duplicate wins
        all_t, all_v = all_t[order], all_v[order]
        keep = np.concatenate([[True], np.diff(all_t) != 0])
        self.counters.duplicates += int((~keep).sum())
        self._t[channel], self._v[channel] = all_t[keep], all_v[keep]

    def reset(self) -> list[AlignedBlock]:
        """Clock reset: emit everything decidable now, then start over on a new clock and segment."""
        blocks = self.pull(final=True)
        self._t = [np.zeros(0, np.int64) for _ in self._t]
        self._v = [np.zeros(0) for _ in self._v]
        self._next_k, self._last_valid_k = None, None
        self._segment += 1
        self.counters.resets += 1
        return blocks

    # --- output ----------------------------------------------------------------------------
    def _grid_time(self, k) -> np.ndarray:
        return np.rint(np.asarray(k, dtype=np.float64) * self._period_us).astype(np.int64)

    def pull(self, *, final: bool = False) -> list[AlignedBlock]:
        """Blocks of newly decided grid points. ``final=True`` ignores the reorder window (end of data)."""
        if any(len(t) == 0 for t in self._t):
            return []
        horizon = min(int(t[-1]) for t in self._t) - (0 if final else self._latency)
        start = max(int(t[0]) for t in self._t)
        first_k = int(np.ceil(start / self._period_us - 1e-9))
        k0 = first_k if self._next_k is None else max(self._next_k, first_k)
        k1 = int(np.floor(horizon / self._period_us + 1e-9))
        if k1 < k0:
            return []
        ks = self._candidates(k0, k1)
        grid = self._grid_time(ks)
        values = np.empty((len(ks), self.config.n_channels))
        valid = np.ones(len(ks), bool)
        for ch, (t, v) in enumerate(zip(self._t, self._v)):
            values[:, ch], ok = self._sample(t, v, grid, self.config.holds(ch))
            valid &= ok
        blocks = self._blocks(ks, grid, values, valid)
        self._next_k = k1 + 1
        self._trim(self._grid_time(k1))
        return blocks

    def _candidates(self, k0: int, k1: int) -> np.ndarray:
        """Grid indices in ``[k0, k1]`` that channel 0 can support: inside a sample spacing no wider than
        ``max_gap`` or exactly on a sample. Bounds work and memory by the samples held, not by the time
        span (two samples a year apart must not build a year-long grid)."""
        t = self._t[0].astype(np.float64)
        first = np.ceil(t / self._period_us - 1e-9).astype(np.int64)
        last = np.floor(t / self._period_us + 1e-9).astype(np.int64)
        close = np.diff(t) <= self._max_gap
        on_grid = first == last
        lo = np.concatenate([first[:-1][close], first[on_grid]])
        hi = np.concatenate([last[1:][close], last[on_grid]])
        lo, hi = np.maximum(lo, k0), np.minimum(hi, k1)
        keep = hi >= lo
        lo, hi = lo[keep], hi[keep]
        counts = hi - lo + 1
        if not len(counts):
            return np.zeros(0, np.int64)
        offsets = np.concatenate([[0], np.cumsum(counts[:-1])])
        return np.unique(np.repeat(lo - offsets, counts) + np.arange(int(counts.sum())))

    def _sample(self, t: np.ndarray, v: np.ndarray, grid: np.ndarray, hold: bool) -> tuple[np.ndarray, np.ndarray]:
        right = np.searchsorted(t, grid, side="left")
        exact = (right < len(t)) & (t[np.minimum(right, len(t) - 1)] == grid)
        left = np.clip(right - 1, 0, len(t) - 1)
        r = np.clip(right, 0, len(t) - 1)
        bracket = (right > 0) & (right < len(t)) & ((t[r] - t[left]) <= self._max_gap)
        ok = exact | bracket
        out = np.full(len(grid), np.nan)
        span = np.where(bracket, t[r] - t[left], 1)
        if hold:
            interp = v[left]
        else:
            w = (grid - t[left]) / span
            interp = v[left] + w * (v[r] - v[left])
        out[bracket] = interp[bracket]
        out[exact] = v[np.minimum(right, len(t) - 1)][exact]
        return out, ok

    def _blocks(self, ks, grid, values, valid) -> list[AlignedBlock]:
        blocks = []
        idx = np.flatnonzero(valid)
        if not len(idx):
            if len(ks):
                self._mark_gap()
            return blocks
        # Split valid indices into runs of consecutive grid points.
        breaks = np.flatnonzero(np.diff(ks[idx]) > 1) + 1
        for run in np.split(idx, breaks):
            k_first = int(ks[run[0]])
            if self._last_valid_k is not None and k_first != self._last_valid_k + 1:
                self._mark_gap()
            blocks.append(AlignedBlock(self._segment, grid[run].astype(np.uint64), values[run]))
            self._last_valid_k = int(ks[run[-1]])
            self.counters.resampled += len(run)
        if not valid[-1]:
            self._mark_gap()
        return blocks

    def _mark_gap(self) -> None:
        if self._last_valid_k is not None:
            self._segment += 1
            self.counters.gaps += 1
            self._last_valid_k = None

    def _trim(self, decided_us: int) -> None:
        """Keep, per channel, the last sample at or before the decided time and everything after."""
        for ch, t in enumerate(self._t):
            cut = max(int(np.searchsorted(t, decided_us, side="right")) - 1, 0)
            self._t[ch], self._v[ch] = t[cut:], self._v[ch][cut:]


@dataclass(slots=True)
class Unwrapper:
    """Wrapping counter → monotonic µs. ``modulus`` in counter ticks, ``tick_us`` µs per tick.

    A backward step larger than ``reset_fraction`` of the modulus is a wrap; a smaller one is a
    reset (reboot) unless it is within ``jitter_ticks`` (reordering), in which case the value is
    unwrapped against the current epoch.
    """

    modulus: int = 2**32
    tick_us: int = 1000
    reset_fraction: float = 0.5
    jitter_ticks: int = 0
    _offset: int = 0
    _last: int | None = None
    resets: int = field(default=0)

    def __call__(self, raw: int) -> tuple[int, bool]:
        """``(t_us, reset)`` for one raw counter value."""
        raw = int(raw) % self.modulus
        reset = False
        if self._last is not None:
            step = raw - self._last
            if step < -self.reset_fraction * self.modulus:
                self._offset += self.modulus
            elif step < -self.jitter_ticks:
                self._offset = 0
                self.resets += 1
                reset = True
            elif step < 0:
                return (self._offset + raw) * self.tick_us, False
        self._last = raw
        return (self._offset + raw) * self.tick_us, reset
