"""The windows of one stream on the vehicle clock: exact sliding windows and exponential forgetting.

Built on :class:`~servoid.core.sliding.SlidingCorrelations` (a ring of per-block raw sums; a window's
:class:`~servoid.core.sliding.WindowSums` give the same numbers as the batch CLI on the window's
samples, to rounding, and the block resampling the trust pipeline needs) and, for forgetting,
:class:`~servoid.core.CorrelationAccumulator`. This module adds the stream's lag window, the blocks
of vehicle time and the window's place on the vehicle clock; the service keeps one per stream.

Rows passed in are ``(n, n_r + n_u + n_y)`` float64, columns ``[r | u | y]`` (the wire order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from servoid.core.correlation import CorrelationAccumulator, Correlations
from servoid.core.sliding import SlidingCorrelations, WindowSums


@dataclass(frozen=True, slots=True)
class LagWindow:
    """Lags and channel counts of one stream (``[tau0, tau1]``: the lags identification needs)."""

    tau0: int
    tau1: int
    n_r: int
    n_u: int
    n_y: int
    ts: float


@dataclass(frozen=True, slots=True, eq=False)
class Snapshot:
    """A window's block sums and where it lies on the vehicle clock.

    window : the blocks' sums (judgement, structure, band); point : the correlations the model is
    fitted on when they are not the window's own (forgetting); start_us / end_us : first / last
    sample time [µs]; samples, segments : counts; effective_samples : ``Σ λ^age`` with forgetting
    (= samples without).
    """

    window: WindowSums
    point: Correlations | None
    start_us: int
    end_us: int
    samples: int
    segments: int
    effective_samples: float


#: Pieces a window is cut into at least, for the block resampling of the trust pipeline: update
#: blocks are split into equal sub-blocks of vehicle time when a window holds fewer.
MIN_PIECES = 20


def sub_blocks(window_blocks: int) -> int:
    """Sub-blocks per update block so that a window of ``window_blocks`` holds >= :data:`MIN_PIECES`."""
    return max(1, math.ceil(MIN_PIECES / max(window_blocks, 1)))


def sub_block_of(t_us: np.ndarray, block_us: int, sub: int) -> np.ndarray:
    """Sub-block index of each sample time: ``⌊t · sub / U⌋`` (the update block is that ``// sub``)."""
    return (t_us.astype(np.int64) * sub) // block_us


class SlidingWindow:
    """The last ``blocks`` update blocks of a stream, exact (no forgetting).

    The sums are kept per sub-block (``sub`` per update block of ``block_us`` µs, see :func:`sub_blocks`);
    the window and its eviction go by update blocks.
    """

    def __init__(self, lw: LagWindow, blocks: int, *, block_us: int = 1_000_000, sub: int = 1):
        self.lw, self.blocks, self.block_us, self.sub = lw, int(blocks), int(block_us), int(sub)
        self._sums = SlidingCorrelations(lw.tau0, lw.tau1, n_r=lw.n_r, n_u=lw.n_u, n_y=lw.n_y, ts=lw.ts,
                                         blocks=blocks * self.sub)
        self._times: dict[int, list[int]] = {}  # update block → [first, last] sample time [µs]

    def reset(self) -> None:
        """Forget everything (e.g. after a clock reset)."""
        self._sums.reset()
        self._times = {}

    def push(self, rows: np.ndarray, t_us: np.ndarray, block: int, segment: int) -> None:
        """Append contiguous rows ``(n, width)`` of one segment inside one block, in time order."""
        if len(rows) == 0:
            return
        if self.sub == 1:
            self._sums.push_rows(rows, block=block, segment=segment)
        else:
            pieces = sub_block_of(t_us, self.block_us, self.sub)
            cuts = np.flatnonzero(np.diff(pieces)) + 1
            for a, b in zip([0, *cuts], [*cuts, len(rows)]):
                self._sums.push_rows(rows[a:b], block=int(pieces[a]), segment=segment)
        span = self._times.get(block)
        if span is None:
            self._times[block] = [int(t_us[0]), int(t_us[-1])]
        else:
            span[1] = int(t_us[-1])

    @property
    def pieces_held(self) -> int:
        return self._sums.pieces_held

    @property
    def pieces_in_window(self) -> int:
        """Pieces a window holds when every sub-block is one segment."""
        return self.blocks * self.sub

    @property
    def piece_bytes(self) -> int:
        return self._sums.piece_bytes

    def evict(self, block: int) -> None:
        """Drop what falls out of the window ending at ``block`` without freezing it (no model)."""
        self._sums.evict((block + 1) * self.sub - 1)
        first_block = block - self.blocks + 1
        self._times = {b: span for b, span in self._times.items() if b >= first_block}

    def snapshot(self, block: int) -> Snapshot | None:
        """Close the open piece, evict blocks older than the window ending at ``block``, and freeze it."""
        window = self._sums.window((block + 1) * self.sub - 1)
        first_block = block - self.blocks + 1
        self._times = {b: span for b, span in self._times.items() if b >= first_block}
        if window is None:
            return None
        inside = sorted(b for b in self._times if b <= block)
        corr = window.correlations()
        return Snapshot(window, None, self._times[inside[0]][0], self._times[inside[-1]][1], corr.samples,
                        corr.segments, float(corr.samples))


class ForgettingWindow:
    """Correlations with exponential forgetting ``λ`` per sample (one core accumulator) for the model;
    the last blocks covering the effective memory ``1/(1 − λ)`` samples for its judgement and band."""

    def __init__(self, lw: LagWindow, forgetting: float, update_s: float):
        self.lw, self.forgetting, self.update_s = lw, float(forgetting), float(update_s)
        self._acc = CorrelationAccumulator(lw.tau0, lw.tau1, n_r=lw.n_r, n_u=lw.n_u, n_y=lw.n_y, ts=lw.ts,
                                           forgetting=self.forgetting)
        memory_s = lw.ts / (1.0 - self.forgetting)
        blocks = max(1, math.ceil(memory_s / self.update_s - 1e-9))
        self._recent = SlidingWindow(lw, blocks, block_us=max(int(round(self.update_s * 1e6)), 1),
                                     sub=sub_blocks(blocks))
        self._t_first: int | None = None

    def reset(self) -> None:
        self.__init__(self.lw, self.forgetting, self.update_s)

    @property
    def pieces_held(self) -> int:
        return self._recent.pieces_held

    @property
    def pieces_in_window(self) -> int:
        return self._recent.pieces_in_window

    @property
    def piece_bytes(self) -> int:
        return self._recent.piece_bytes

    def evict(self, block: int) -> None:
        self._recent.evict(block)

    def push(self, rows: np.ndarray, t_us: np.ndarray, block: int, segment: int) -> None:
        if len(rows) == 0:
            return
        self._acc.push_rows(rows, segment_id=segment)
        self._recent.push(rows, t_us, block, segment)
        if self._t_first is None:
            self._t_first = int(t_us[0])

    def snapshot(self, block: int) -> Snapshot | None:
        recent = self._recent.snapshot(block)
        if recent is None or self._t_first is None:
            return None
        full = self._acc.correlations()
        return Snapshot(recent.window, full, self._t_first, recent.end_us, full.samples, full.segments, full.weight)
