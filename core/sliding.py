"""Exact window correlations over a stream of blocks, and of any subset of a window's blocks.

:class:`~servoid.core.CorrelationAccumulator` only grows. :class:`SlidingCorrelations` keeps a ring of
*pieces*, one per (block, segment), each with the :class:`~servoid.core.correlation.RawSums` of the
pairs inside it and of the pairs that cross into it from the samples just before. A window's
correlations are the sums over its pieces, each maximal run of adjacent pieces of one segment
centred with its own mean — the same numbers as batch :func:`~servoid.core.correlations` on the
window's samples, to rounding.

:meth:`SlidingCorrelations.window` freezes the pieces of a window into :class:`WindowSums`, which
gives the correlations of the whole window or of any subset of its blocks, *exactly* as if the
left-out blocks were gaps (no pair touches a left-out sample). The block resampling of
:mod:`servoid.core.trust` (jackknife, held-out folds) works on these, in the batch CLI and in the
streaming service alike.

Pair convention as in :mod:`servoid.core.correlation`; the pairs crossing a piece boundary (at
most ``reach = max(|lo|, hi)`` per lag) are summed from the ``reach`` rows on either side. Samples are stored minus their
segment's first sample (the segment *shift*) for precision.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import scipy.fft as sfft

from servoid.core.correlation import (CorrelationAccumulator, Correlations, Layout, RawSums, Totals, as_block,
                          check_lags, extended_signals, pair_sums)
from servoid.core.errors import DataShapeError
from servoid.core.signals import Signals

#: Rows a piece gathers before one accumulator push (the push costs more per call than per row).
PENDING_ROWS = 4096


@dataclass(frozen=True, slots=True, eq=False)
class Piece:
    """One segment's samples inside one block, as raw sums (samples minus the segment's ``shift``).

    internal : the pairs with both samples in the piece; cross : the pairs with the later sample in
    the piece and the earlier one in ``pre``; pre : up to ``reach`` rows before the piece in the same
    segment; head : the piece's first ``reach`` rows (rows are ``[r | u | y]``, shifted).
    """

    block: int
    segment: int
    samples: int
    internal: RawSums
    cross: RawSums
    pre: np.ndarray
    head: np.ndarray
    shift: np.ndarray


@dataclass(frozen=True, slots=True, eq=False)
class WindowSums:
    """The pieces of one window, frozen: correlations of the window or of a subset of its blocks.

    Examples
    --------
    >>> import numpy as np
    >>> from servoid.core import Signals, correlations
    >>> rng = np.random.default_rng(0)
    >>> r, u, y = rng.standard_normal((3, 900, 1))
    >>> w = window_sums(Signals(r=r, u=u, y=y, ts=0.01), -3, 5, blocks=3)
    >>> w.blocks
    (0, 1, 2)
    >>> gap = Signals(r=r, u=u, y=y, ts=0.01, segments=np.repeat([0, 1, 2], 300))
    >>> bool(np.allclose(w.correlations(exclude={1}).r_yr,
    ...                  correlations(gap[:300], -3, 5).r_yr * 0 + correlations(
    ...                      Signals(r=np.r_[r[:300], r[600:]], u=np.r_[u[:300], u[600:]], y=np.r_[y[:300], y[600:]],
    ...                              ts=0.01, segments=np.repeat([0, 2], 300)), -3, 5).r_yr))
    True
    """

    pieces: tuple[Piece, ...]
    tau0: int
    tau1: int
    layout: Layout
    ts: float
    _total: tuple | None = field(default=None, repr=False)  # Σ internal + cross over the pieces, if known
    _prefix: tuple | None = field(default=None, init=False, repr=False)  # see _inner_sums
    _whole: list = field(default_factory=list, init=False, repr=False)  # the whole window's correlations, once

    @property
    def lo(self) -> int:
        return min(self.tau0, 0)

    @property
    def hi(self) -> int:
        return max(self.tau1, 0)

    @property
    def reach(self) -> int:
        return max(self.hi, -self.lo)

    @property
    def blocks(self) -> tuple[int, ...]:
        """The distinct block numbers of the window, in time order."""
        seen: list[int] = []
        for p in self.pieces:
            if not seen or seen[-1] != p.block:
                seen.append(p.block)
        return tuple(seen)

    def __reduce__(self):
        """Pickled as a few stacked arrays instead of eight objects per piece: the service hands every window it
        judges to its judge process (docs/resources.md, "Hand-overs"), and the pickling holds the service's
        interpreter lock; ``_prefix`` is left for the judge to make, ``_whole`` travels (the tracked update made it)."""
        p = self.pieces
        if not p:
            return WindowSums, (p, self.tau0, self.tau1, self.layout, self.ts, self._total)
        counts = np.array([(x.block, x.segment, x.samples, len(x.pre), len(x.head)) for x in p], dtype=np.int64)
        arrays = (np.stack([x.internal.pairs for x in p]), np.stack([x.internal.sq for x in p]),
                  np.stack([x.cross.pairs for x in p]), np.stack([x.cross.sq for x in p]),
                  np.concatenate([x.pre for x in p]), np.concatenate([x.head for x in p]),
                  np.stack([x.shift for x in p]))
        return _unpacked, (counts, arrays, self.tau0, self.tau1, self.layout, self.ts, self._total, self._whole)

    def restricted(self, tau0: int, tau1: int) -> "WindowSums":
        """This window at the lags ``[tau0, tau1]`` only (inside its own): the same numbers there — to the bit but
        where a run starts with a piece shorter than the lag reach, :meth:`_run_sums`, to rounding — from arrays
        a fraction of the size. A judgement's replicates read its horizons' lags only (docs/resources.md,
        "Replicates at the lags they are read at")."""
        if tau0 < self.tau0 or tau1 > self.tau1 or tau1 < tau0:
            raise DataShapeError(f"lags [{tau0}, {tau1}] are not inside the window's [{self.tau0}, {self.tau1}]")
        if (tau0, tau1) == (self.tau0, self.tau1):
            return self
        k = slice(min(tau0, 0) - self.lo, max(tau1, 0) - self.lo + 1)
        pieces = tuple(Piece(p.block, p.segment, p.samples, RawSums(p.internal.pairs[k], p.internal.sq),
                             RawSums(p.cross.pairs[k], p.cross.sq), p.pre, p.head, p.shift) for p in self.pieces)
        total = None if self._total is None else (self._total[0][k], self._total[1])
        return WindowSums(pieces, int(tau0), int(tau1), self.layout, self.ts, total)

    def samples_per_block(self) -> dict[int, int]:
        out: dict[int, int] = {}
        for p in self.pieces:
            out[p.block] = out.get(p.block, 0) + p.samples
        return out

    def correlations(self, *, include=None, exclude=None) -> Correlations | None:
        """Exact correlations of the pieces whose block is in ``include`` (default: all) and not in
        ``exclude``; the left-out blocks act as gaps. ``None`` when nothing is left."""
        whole = include is None and exclude is None
        if whole and self._whole:
            return self._whole[0]
        n_lags = self.hi - self.lo + 1
        totals = Totals(n_lags, self.layout, -self.lo)  # one subset: cheaper than the stacked pass (a tracked update)
        for a, b in self._runs(include, exclude):
            run = self.pieces[a:b]
            totals.add_run(self._run_sums(a, b), run[0].shift[self.layout.s_rows], sum(p.samples for p in run))
        out = None
        if totals.samples:
            lags = check_lags(self.tau0, self.tau1)
            out = totals.result(lags, slice(self.tau0 - self.lo, self.tau1 - self.lo + 1), self.ts)
        if whole:
            self._whole.append(out)  # Correlations are read-only: one object serves every caller
        return out

    def correlations_of(self, subsets) -> list[Correlations | None]:
        """:meth:`correlations` of many subsets ``[(include, exclude), …]`` at once: the same numbers (each run's
        raw sums from :meth:`_run_sums`), every run centred and every subset normalised in a few stacked
        operations instead of a dozen small ones per run (a judgement asks for 30-odd: its replicates and folds)."""
        runs = [self._runs(include, exclude) for include, exclude in subsets]
        flat = [ab for r in runs for ab in r]
        if not flat:
            return [None] * len(runs)
        sums = [self._run_sums(a, b) for a, b in flat]
        raw = RawSums(np.stack([s.pairs for s in sums]), np.stack([s.sq for s in sums]))
        shift = np.array([self.pieces[a].shift[self.layout.s_rows] for a, _ in flat])
        samples = np.array([sum(p.samples for p in self.pieces[a:b]) for a, b in flat])
        totals = Totals.of_runs(raw, shift, samples, -self.lo, [len(r) for r in runs], self.layout)
        lags = check_lags(self.tau0, self.tau1)
        return totals.results(lags, slice(self.tau0 - self.lo, self.tau1 - self.lo + 1), self.ts)

    def _runs(self, include, exclude) -> list[tuple[int, int]]:
        """The maximal runs ``(a, b)`` of adjacent kept pieces of one segment (pieces ``a … b−1``)."""
        runs, start = [], None  # start: first piece of the run being gathered
        for i, p in enumerate(self.pieces):
            keep = (include is None or p.block in include) and (exclude is None or p.block not in exclude)
            if start is not None and (not keep or p.segment != self.pieces[start].segment):
                runs.append((start, i))
                start = None
            if keep and start is None:
                start = i
        if start is not None:
            runs.append((start, len(self.pieces)))
        return runs

    def _inner_sums(self) -> tuple[np.ndarray, np.ndarray]:
        """Running sums over the pieces of ``internal + cross`` (``pairs``, ``sq``; index ``k``: pieces up to
        ``k``), made once per window: any run's sums are then one difference, so that the 30-odd subsets a
        judgement needs (replicates, folds) cost what one does."""
        if self._prefix is None:
            pairs = np.stack([p.internal.pairs + p.cross.pairs for p in self.pieces])
            for k in range(1, len(pairs)):  # numpy's cumsum along the pieces: the same sums, 4x slower (strided)
                np.add(pairs[k - 1], pairs[k], out=pairs[k])
            sq = np.cumsum([p.internal.sq + p.cross.sq for p in self.pieces], axis=0)
            object.__setattr__(self, "_prefix", (pairs, sq))
        return self._prefix

    def _run_sums(self, a: int, b: int) -> RawSums:
        """Raw sums of the pairs with both samples inside the run of adjacent pieces ``a … b−1`` of one segment."""
        first = self.pieces[a]
        if b - a == 1:
            return first.internal
        if a == 0 and b == len(self.pieces) and self._total is not None:  # the whole window (a tracked update)
            joined = (self._total[0] - first.internal.pairs - first.cross.pairs,
                      self._total[1] - first.internal.sq - first.cross.sq)
        else:
            pairs, sq = self._inner_sums()
            joined = (pairs[b - 1] - pairs[a], sq[b - 1] - sq[a])
        total = RawSums(first.internal.pairs + joined[0], first.internal.sq + joined[1])
        if len(first.pre) == 0 or len(first.head) >= self.reach:
            return total  # no pair of a later piece reaches back past the run's start
        head = np.vstack([p.head for p in self.pieces[a:b]])[:self.reach]
        # A short first piece: pairs from before the run reach past it into later pieces.
        return total + first.cross - crossing(first.pre, head, self.lo, self.hi, self.layout)


def _unpacked(counts, arrays, tau0, tau1, layout, ts, total, whole) -> WindowSums:
    """:class:`WindowSums` from :meth:`WindowSums.__reduce__`'s arrays (the pieces' arrays are views into them)."""
    pairs, sq, cross_pairs, cross_sq, pre, head, shift = arrays
    pre_at, head_at = np.r_[0, np.cumsum(counts[:, 3])], np.r_[0, np.cumsum(counts[:, 4])]
    pieces = tuple(Piece(int(b), int(s), int(n), RawSums(pairs[k], sq[k]), RawSums(cross_pairs[k], cross_sq[k]),
                         pre[pre_at[k]:pre_at[k + 1]], head[head_at[k]:head_at[k + 1]], shift[k])
                   for k, (b, s, n, _, _) in enumerate(counts))
    out = WindowSums(pieces, tau0, tau1, layout, ts, total)
    out._whole.extend(whole)
    return out


def crossing(before: np.ndarray, after: np.ndarray, lo: int, hi: int, layout: Layout) -> RawSums:
    """Pairs with one sample in ``before`` and the other in ``after`` (contiguous rows ``[r | u | y]``,
    in that order): the pairs of the two together whose later sample is in ``after``, minus ``after``'s own."""
    nb, na = len(before), len(after)
    if nb == 0 or na == 0:
        return RawSums.zeros(hi - lo + 1, layout)
    lags = np.arange(lo, hi + 1, dtype=np.int64)
    s, q = extended_signals(np.vstack([before, after]).T, layout)
    which = layout.needed
    pairs = pair_sums(s, q, lags, nb, None, which=which) - pair_sums(s[:, nb:], q[:, nb:], lags, 0, None, which=which)
    gap = np.abs(lags)
    pairs[:, -1, -1] = np.maximum(nb + na - gap, 0) - np.maximum(nb - gap, 0) - np.maximum(na - gap, 0)
    return RawSums(pairs, np.zeros(layout.n_s))


@functools.lru_cache(maxsize=64)
def _with_ones(layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``s`` in channel-first ``[r | u | y | 1]``, and where each row of ``q`` is among them (``q``'s
    channels ``[r, y, 1]`` are all in ``s = [u, y, r, 1]``: one transform of ``s`` gives both spectra)."""
    s_rows, q_rows = np.r_[layout.s_rows, layout.width], np.r_[layout.q_rows, layout.width]
    return s_rows, np.array([int(np.flatnonzero(s_rows == q)[0]) for q in q_rows])


def piece_sums(pre: np.ndarray, rows: np.ndarray, lo: int, hi: int, layout: Layout) -> tuple[RawSums, RawSums]:
    """A closed piece's ``internal`` and ``cross`` sums (:class:`Piece`) from two small stacked FFTs: the same
    numbers as an accumulator over ``rows`` and :func:`crossing` of ``pre`` with the piece's head, in fewer
    and shorter transforms (a piece closes once per stream and block: the service's most frequent sum).

    The crossing pairs are the cross terms of ``pre`` and the head placed after it, ``P ⋆ H + H ⋆ P``."""
    reach = max(hi, -lo)
    head = rows[:reach]
    m, nb, na = len(rows), len(pre), len(head)
    lags = np.arange(lo, hi + 1, dtype=np.int64)
    i, j = layout.needed
    s_rows, q_in_s = _with_ones(layout)
    ones = layout.n_s  # the constant channel's row in s order
    n = sfft.next_fast_len(m + reach, real=True)
    own = np.zeros((layout.n_s + 1, n))  # the piece's channels in s order, then the constant
    own[:-1, :m], own[ones, :m] = rows[:, s_rows[:-1]].T, 1.0
    spec = sfft.rfft(own, axis=-1)
    internal = np.zeros((len(lags), layout.n_s + 1, layout.n_q + 1))
    internal[:, i, j] = sfft.irfft(spec[i] * np.conj(spec[q_in_s[j]]), n, axis=-1)[:, lags % n].T
    cross = np.zeros_like(internal)
    if nb:
        n = sfft.next_fast_len(nb + na + reach, real=True)
        parts = np.zeros((2, layout.n_s + 1, n))  # pre, and the head where it follows pre
        parts[0, :-1, :nb], parts[0, ones, :nb] = pre[:, s_rows[:-1]].T, 1.0
        parts[1, :-1, nb:nb + na], parts[1, ones, nb:nb + na] = head[:, s_rows[:-1]].T, 1.0
        spec = sfft.rfft(parts, axis=-1)
        qj = q_in_s[j]
        both = spec[0, i] * np.conj(spec[1, qj]) + spec[1, i] * np.conj(spec[0, qj])
        cross[:, i, j] = sfft.irfft(both, n, axis=-1)[:, lags % n].T
    gap = np.abs(lags)  # the pair counts are known exactly (the FFT would leave them rounded)
    internal[:, -1, -1] = np.maximum(m - gap, 0)
    cross[:, -1, -1] = np.maximum(nb + na - gap, 0) - np.maximum(nb - gap, 0) - np.maximum(na - gap, 0)
    s0 = rows[:, layout.s_rows]
    return RawSums(internal, np.einsum("ki,ki->i", s0, s0)), RawSums(cross, np.zeros(layout.n_s))


class _OpenPiece:
    """The piece being filled: an accumulator, its first rows and the rows before it."""

    __slots__ = ("block", "segment", "acc", "pending", "pending_rows", "head", "pre", "samples", "shift")

    def __init__(self, block: int, segment: int, pre: np.ndarray, width: int, shift: np.ndarray):
        self.block, self.segment, self.pre, self.shift = block, segment, pre, shift
        self.acc: CorrelationAccumulator | None = None  # made when the piece outgrows PENDING_ROWS
        self.pending: list[np.ndarray] = []  # rows not yet in the accumulator (one push per many batches)
        self.pending_rows = 0
        self.head = np.zeros((0, width))
        self.samples = 0


class SlidingCorrelations:
    """Correlations over lags ``[tau0, tau1]`` of the last ``blocks`` blocks of a stream, exact.

    Parameters
    ----------
    tau0, tau1 : int — lag window.
    n_r, n_u, n_y : int — channel counts.
    ts : float — sample period [s].
    blocks : int — window length in blocks (the window ending at block ``b`` holds blocks
        ``b − blocks + 1 … b``). Block numbers are the caller's and must not decrease.

    Memory is bounded: per piece, two raw-sum arrays and ``2·reach`` samples; at most a few pieces
    per block (one per segment that touches it).

    Examples
    --------
    >>> import numpy as np
    >>> from servoid.core import Signals, correlations
    >>> rng = np.random.default_rng(0)
    >>> r, u, y = rng.standard_normal((3, 1000, 1))
    >>> win = SlidingCorrelations(-3, 5, n_r=1, n_u=1, n_y=1, ts=0.01, blocks=2)
    >>> for b in range(10):
    ...     k = slice(100 * b, 100 * b + 100)
    ...     win.push(r[k], u[k], y[k], block=b, segment=0)
    >>> batch = correlations(Signals(r=r[800:], u=u[800:], y=y[800:], ts=0.01), -3, 5)
    >>> bool(np.allclose(win.correlations(9).r_yr, batch.r_yr, rtol=1e-10, atol=1e-13))
    True
    """

    def __init__(self, tau0: int, tau1: int, *, n_r: int, n_u: int, n_y: int, ts: float, blocks: int):
        if blocks < 1:
            raise DataShapeError(f"blocks must be >= 1, got {blocks}")
        check_lags(tau0, tau1)
        self.tau0, self.tau1, self.n_r, self.n_u, self.n_y, self.ts = int(tau0), int(tau1), n_r, n_u, n_y, float(ts)
        self.blocks = int(blocks)
        self.layout = Layout(n_r, n_u, n_y)
        self._lo, self._hi = min(self.tau0, 0), max(self.tau1, 0)
        self._reach = max(self._hi, -self._lo)
        self._width = self.layout.width
        self.reset()

    @property
    def piece_bytes(self) -> int:
        """Memory one closed piece holds [bytes]: its internal and crossing sums and its edge rows."""
        lags = self._hi - self._lo + 1
        sums = 2 * 8 * (lags * (self.layout.n_s + 1) * (self.layout.n_q + 1) + self.layout.n_s)
        return sums + 8 * self._width * (2 * self._reach + 1)

    @property
    def pieces_held(self) -> int:
        """Pieces kept now (closed and open): one per (block, segment) inside the window."""
        return len(self._pieces) + (self._open is not None)

    def reset(self) -> None:
        """Forget everything (e.g. after a clock reset)."""
        self._pieces: list[Piece] = []
        lags = self._hi - self._lo + 1
        self._zero_total = (np.zeros((lags, self.layout.n_s + 1, self.layout.n_q + 1)), np.zeros(self.layout.n_s))
        self._total = self._zero_total  # Σ internal + cross over the pieces (WindowSums._run_sums)
        self._since_rebase = 0
        self._open: _OpenPiece | None = None
        self._tail_segment: int | None = None
        self._shift: np.ndarray | None = None
        self._recent: list[np.ndarray] = []  # the latest segment's last pushes, >= reach rows when possible
        self._recent_rows = 0

    def push(self, r, u, y, *, block: int, segment: int) -> None:
        """Append contiguous samples ``(B, n_r)``, ``(B, n_u)``, ``(B, n_y)`` of one segment inside one block.

        Samples come in time order; a new ``block`` or ``segment`` starts a new piece, and no pair
        spans two different segments.
        """
        rows = np.concatenate((as_block(r), as_block(u), as_block(y)), axis=1)  # [r | u | y]
        self.push_rows(rows, block=block, segment=segment)

    def push_rows(self, rows: np.ndarray, *, block: int, segment: int) -> None:
        """:meth:`push` for rows ``(B, n_r + n_u + n_y)`` in the wire order ``[r | u | y]``."""
        if len(rows) == 0:
            return
        if self._tail_segment != segment:
            self._tail_segment, self._recent, self._recent_rows = None, [], 0
            self._shift = np.array(rows[0], dtype=float)
        rows = rows - self._shift
        piece = self._open
        if piece is None or piece.block != block or piece.segment != segment:
            self.close()
            pre = self._tail(self._reach) if self._tail_segment == segment else np.zeros((0, self._width))
            piece = self._open = _OpenPiece(block, segment, pre, self._width, self._shift)
        piece.pending.append(rows)
        piece.pending_rows += len(rows)
        if piece.pending_rows >= PENDING_ROWS:
            self._feed(piece)
        if len(piece.head) < self._reach:
            piece.head = np.vstack([piece.head, rows[:self._reach - len(piece.head)]])
        piece.samples += len(rows)
        self._tail_segment = segment
        self._recent.append(rows)
        self._recent_rows += len(rows)
        while self._recent_rows - len(self._recent[0]) >= self._reach:
            self._recent_rows -= len(self._recent.pop(0))

    def _feed(self, piece: _OpenPiece) -> None:
        """Push the pending rows into the piece's accumulator (a long piece's; a short one is summed at once
        when it closes, :func:`piece_sums`)."""
        if piece.pending:
            if piece.acc is None:
                piece.acc = CorrelationAccumulator(self._lo, self._hi, n_r=self.n_r, n_u=self.n_u, n_y=self.n_y,
                                                   ts=self.ts, shift=None)
            piece.acc.push_rows(piece.pending[0] if len(piece.pending) == 1 else np.vstack(piece.pending))
            piece.pending, piece.pending_rows = [], 0

    def _tail(self, count: int) -> np.ndarray:
        """The latest segment's last ``count`` rows (fewer if it is shorter)."""
        if not self._recent:
            return np.zeros((0, self._width))
        rows = self._recent[0] if len(self._recent) == 1 else np.vstack(self._recent)
        self._recent, self._recent_rows = [rows], len(rows)
        return rows[max(len(rows) - count, 0):]

    def close(self) -> None:
        """Turn the open piece into raw sums (at block ends; idempotent; :meth:`window` calls it)."""
        piece, self._open = self._open, None
        if piece is None:
            return
        if piece.acc is None:
            rows = piece.pending[0] if len(piece.pending) == 1 else np.vstack(piece.pending)
            internal, cross = piece_sums(piece.pre, rows, self._lo, self._hi, self.layout)
        else:
            self._feed(piece)
            internal = piece.acc.raw_sums()
            cross = crossing(piece.pre, piece.head, self._lo, self._hi, self.layout)
        self._pieces.append(Piece(piece.block, piece.segment, piece.samples, internal, cross, piece.pre, piece.head,
                                  piece.shift))
        if self._since_rebase < self.blocks:
            self._total = (self._total[0] + internal.pairs + cross.pairs, self._total[1] + internal.sq + cross.sq)
            self._since_rebase += 1
        else:  # summed afresh now and then, so that rounding never builds up over the pieces added and dropped
            self._rebase()

    def _rebase(self) -> None:
        self._total = (sum((p.internal.pairs + p.cross.pairs for p in self._pieces), self._zero_total[0]),
                       sum((p.internal.sq + p.cross.sq for p in self._pieces), self._zero_total[1]))
        self._since_rebase = 0

    def evict(self, block: int) -> None:
        """Close the open piece and drop the blocks older than the window ending at ``block``."""
        self.close()
        first_block = block - self.blocks + 1
        drop = next((k for k, p in enumerate(self._pieces) if p.block >= first_block), len(self._pieces))
        if drop:
            for p in self._pieces[:drop]:
                self._total = (self._total[0] - p.internal.pairs - p.cross.pairs, self._total[1] - p.internal.sq)
            del self._pieces[:drop]

    def window(self, block: int) -> WindowSums | None:
        """Close the open piece, evict blocks older than the window ending at ``block``, and freeze
        the window's pieces. ``None`` when the window holds no samples."""
        self.evict(block)
        count = next((k for k, p in enumerate(self._pieces) if p.block > block), len(self._pieces))
        if not count:
            return None
        total = self._total if count == len(self._pieces) else None
        return WindowSums(tuple(self._pieces[:count]), self.tau0, self.tau1, self.layout, self.ts, total)

    def correlations(self, block: int) -> Correlations | None:
        """The correlations of the window ending at ``block`` (``None`` when it holds no samples)."""
        window = self.window(block)
        return None if window is None else window.correlations()


def block_edges(signals: Signals, blocks: int) -> np.ndarray:
    """Sample indices cutting ``signals`` into ``blocks`` contiguous blocks of nearly equal length."""
    if not isinstance(blocks, (int, np.integer)) or blocks < 1:
        raise DataShapeError(f"blocks must be a positive integer, got {blocks!r}")
    return np.linspace(0, signals.n_samples, int(blocks) + 1).round().astype(int)


def window_sums(signals: Signals, tau0: int, tau1: int, *, blocks: int = 1, edges=None) -> WindowSums:
    """The :class:`WindowSums` of a whole record cut into ``blocks`` equal blocks (or at ``edges``).

    Segments (``signals.segments``) are kept: no pair spans a gap.
    """
    edges = block_edges(signals, blocks) if edges is None else np.asarray(edges, dtype=int)
    n_r, n_u, n_y = signals.r.shape[1], signals.u.shape[1], signals.y.shape[1]
    sliding = SlidingCorrelations(tau0, tau1, n_r=n_r, n_u=n_u, n_y=n_y, ts=signals.ts, blocks=len(edges) - 1)
    rows = np.hstack([signals.r, signals.u, signals.y])
    seg = np.zeros(signals.n_samples, dtype=np.int64) if signals.segments is None else signals.segments
    for b, (start, stop) in enumerate(zip(edges[:-1], edges[1:])):
        if stop <= start:
            continue
        cuts = np.flatnonzero(np.diff(seg[start:stop])) + 1 + start
        for a, z in zip([start, *cuts], [*cuts, stop]):
            sliding.push_rows(rows[a:z], block=b, segment=int(seg[a]))
    window = sliding.window(len(edges) - 2)
    if window is None:
        raise DataShapeError("no samples")
    return window
