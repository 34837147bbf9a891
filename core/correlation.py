"""Cross-correlations of plant input and output with the exogenous signal (docs/method.md §1).

``R_sq(τ) = Σ_pairs s(t+τ) q(t)ᵀ / n(τ)`` over lags ``τ ∈ [τ0, τ1]``, after removing each segment's
mean, where ``n(τ)`` is the number (with forgetting: the weight) of the pairs ``τ`` apart that the
data hold: each lag is normalised by its own pairs, so that records cut into short segments do not
shrink the long lags (docs/method.md §1, docs/trust.md). The sequences kept:

* ``R_ur``, ``R_yr`` — the method's input/output correlations with the excitation;
* ``R_rr``, ``R_yy`` — the autocorrelations of the excitation and the output, which the data
  judgement needs (feedback test: :mod:`servoid.core.judge`).

Two estimators give the same numbers:

* :func:`correlations` — batch, FFT, O(N log N).
* :class:`CorrelationAccumulator` — streaming: blocks of any size, segments separated by gaps,
  optional exponential forgetting. It keeps *raw* additive pair sums per segment and centres them
  exactly when asked, so block boundaries never change the result beyond rounding. The raw sums
  (:class:`RawSums`) are public: the exact sliding windows of :mod:`servoid.core.sliding` add and
  subtract them.

Pair convention: a pair ``(s(t+τ), q(t))`` belongs to the block holding its *later* sample
``max(t, t+τ)``; with forgetting factor ``λ`` it is weighted ``λ^(age of that later sample)``
(the newest sample has weight 1). No pair spans a segment boundary.

Precision: raw sums are taken of the samples minus a per-segment *shift* (its first sample), so
a large operating point (a PWM of 1500 µs, an rpm of 20 000) costs no digits; centring is exact
for any shift.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy import fft as sfft

from servoid.core.errors import DataShapeError
from servoid.core.signals import Signals


@dataclass(frozen=True, slots=True, eq=False)
class Correlations:
    """Correlation sequences of one data window.

    Attributes
    ----------
    lags : (L,) int64 — consecutive lags ``τ0 … τ1`` [samples]
    r_ur : (L, n_u, n_r) float64 — ``R_ur(τ)``
    r_yr : (L, n_y, n_r) float64 — ``R_yr(τ)``
    r_rr : (L, n_r, n_r) float64 — ``R_rr(τ)`` (``R_rr(−τ) = R_rr(τ)ᵀ``)
    r_yy : (L, n_y, n_y) float64 — ``R_yy(τ)``
    pairs : (L,) float64 — weight of the pairs behind each lag (their count without forgetting)
    var_r, var_u, var_y : (n_r,), (n_u,), (n_y,) float64 — zero-lag variances (centred)
    mean_r, mean_u, mean_y : (n_r,), (n_u,), (n_y,) float64 — (weighted) means over the window
    weight : float — effective number of samples ``Σ λ^age`` (= samples without forgetting)
    samples : int — samples seen
    segments : int — contiguous segments that contributed
    ts : float — sample period [s]
    """

    lags: np.ndarray
    r_ur: np.ndarray
    r_yr: np.ndarray
    r_rr: np.ndarray
    r_yy: np.ndarray
    pairs: np.ndarray
    var_r: np.ndarray
    var_u: np.ndarray
    var_y: np.ndarray
    mean_r: np.ndarray
    mean_u: np.ndarray
    mean_y: np.ndarray
    weight: float
    samples: int
    segments: int
    ts: float

    @property
    def tau0(self) -> int:
        return int(self.lags[0])

    @property
    def tau1(self) -> int:
        return int(self.lags[-1])

    @property
    def channels(self) -> tuple[int, int, int]:
        """``(n_r, n_u, n_y)``."""
        return self.r_ur.shape[2], self.r_ur.shape[1], self.r_yr.shape[1]

    def at(self, tau0: int, tau1: int) -> "Correlations":
        """The sub-window ``[tau0, tau1]`` of these lags."""
        if tau0 < self.lags[0] or tau1 > self.lags[-1] or tau1 < tau0:
            raise DataShapeError(
                f"lag window [{tau0}, {tau1}] is not inside [{self.lags[0]}, {self.lags[-1]}]"
            )
        k = slice(tau0 - int(self.lags[0]), tau1 - int(self.lags[0]) + 1)
        return Correlations(self.lags[k], self.r_ur[k], self.r_yr[k], self.r_rr[k], self.r_yy[k], self.pairs[k],
                            self.var_r, self.var_u, self.var_y, self.mean_r, self.mean_u, self.mean_y,
                            self.weight, self.samples, self.segments, self.ts)


def check_lags(tau0: int, tau1: int) -> np.ndarray:
    """The lags ``tau0..tau1`` as int64 (``DataShapeError`` for an empty window)."""
    if tau1 < tau0:
        raise DataShapeError(f"lag window needs tau1 >= tau0, got [{tau0}, {tau1}]")
    return np.arange(int(tau0), int(tau1) + 1, dtype=np.int64)


@dataclass(frozen=True, slots=True)
class Layout:
    """Where ``r``, ``u``, ``y`` sit in a row ``[r | u | y]`` (the wire order) and in the sums.

    Raw sums pair ``s = [u, y, r, 1]`` (leading index) with ``q = [r, y, 1]`` (trailing index).
    """

    n_r: int
    n_u: int
    n_y: int

    @property
    def width(self) -> int:
        return self.n_r + self.n_u + self.n_y

    @property
    def n_s(self) -> int:
        return self.n_u + self.n_y + self.n_r

    @property
    def n_q(self) -> int:
        return self.n_r + self.n_y

    @property
    def s_rows(self) -> np.ndarray:
        """Row indices of ``[u, y, r]`` in ``[r | u | y]`` (read-only)."""
        return _indices(self.n_r, self.n_u, self.n_y)[0]

    @property
    def q_rows(self) -> np.ndarray:
        """Row indices of ``[r, y]`` in ``[r | u | y]`` (read-only)."""
        return _indices(self.n_r, self.n_u, self.n_y)[1]

    @property
    def needed(self) -> tuple[np.ndarray, np.ndarray]:
        """``(s index, q index)`` of the products the sums use: everything with ``r`` or the constant on the
        ``q`` side, ``y·y`` and the constant against ``y``; not ``u·y``, ``r·y`` (unused) nor ``1·1`` (the pair
        counts are set exactly). Read-only."""
        return _indices(self.n_r, self.n_u, self.n_y)[2]


@functools.lru_cache(maxsize=64)
def _indices(n_r: int, n_u: int, n_y: int) -> tuple:
    """:attr:`Layout.s_rows`, :attr:`Layout.q_rows`, :attr:`Layout.needed`, made once per layout (they are on
    the path of every piece of sums)."""
    width, n_s, n_q = n_r + n_u + n_y, n_u + n_y + n_r, n_r + n_y
    s_rows, q_rows = np.r_[n_r:width, 0:n_r], np.r_[0:n_r, n_r + n_u:width]
    s_idx, q_idx = np.meshgrid(np.arange(n_s + 1), np.arange(n_q + 1), indexing="ij")
    s_kind = np.r_[np.zeros(n_u, int), np.ones(n_y, int), np.full(n_r, 2), [3]]  # u y r 1
    q_kind = np.r_[np.full(n_r, 2), np.ones(n_y, int), [3]]  # r y 1
    sk, qk = s_kind[s_idx], q_kind[q_idx]
    keep = ((qk == 2) | ((qk == 3) & (sk != 3)) | ((qk == 1) & ((sk == 1) | (sk == 3))))
    out = (s_rows, q_rows, s_idx[keep], q_idx[keep])
    for a in out:
        a.setflags(write=False)
    return out[0], out[1], (out[2], out[3])


def _xcorr(p_spec: np.ndarray, q_spec: np.ndarray, n: int, lags: np.ndarray, which=None) -> np.ndarray:
    """``c[τ, i, j] = Σ_t p_i(t+τ) q_j(t)`` from spectra ``(n_p, n_freq)``, ``(n_q, n_freq)``; with ``which =
    (i, j)`` index arrays only those products are computed (the others are zero)."""
    if which is None:
        cross = p_spec[:, None, :] * np.conj(q_spec[None, :, :])
        return sfft.irfft(cross, n, axis=-1)[:, :, lags % n].transpose(2, 0, 1)
    i, j = which
    out = np.zeros((len(lags), p_spec.shape[0], q_spec.shape[0]))
    out[:, i, j] = sfft.irfft(p_spec[i] * np.conj(q_spec)[j], n, axis=-1)[:, lags % n].T
    return out


def pair_sums(s: np.ndarray, q: np.ndarray, lags: np.ndarray, hist: int,
               weights: np.ndarray | None, workers: int | None = None, which=None) -> np.ndarray:
    """Sums over pairs whose later sample index is ``>= hist`` of ``w[later] s(t+τ) q(t)ᵀ``.

    Channel-first (contiguous rows make the FFTs several times faster): ``s (n_s, M)``,
    ``q (n_q, M)``; returns ``(L, n_s, n_q)``. ``weights (M,)`` (zero before ``hist``) or ``None``
    for weight 1; ``which``: the products to compute (:attr:`Layout.needed`; default all).
    """
    m = s.shape[1]
    reach = int(max(lags[-1], -lags[0], 0))
    n = sfft.next_fast_len(m + reach, real=True)

    def spec(x):
        return sfft.rfft(x, n, axis=-1, workers=workers)

    if weights is None:
        out = _xcorr(spec(s), spec(q), n, lags, which)
        if hist:
            out -= pair_sums(s[:, :hist], q[:, :hist], lags, 0, None, which=which)
        return out
    later_s = lags >= 0
    out = np.empty((len(lags), s.shape[0], q.shape[0]))
    if later_s.any():
        out[later_s] = _xcorr(spec(weights * s), spec(q), n, lags[later_s], which)
    if (~later_s).any():
        out[~later_s] = _xcorr(spec(s), spec(weights * q), n, lags[~later_s], which)
    return out


def _forgetting_weights(count: int, forgetting: float | None) -> np.ndarray | None:
    if forgetting is None:
        return None
    return forgetting ** np.arange(count - 1, -1, -1, dtype=np.float64)


def _check_forgetting(forgetting: float | None) -> None:
    if forgetting is not None and not 0 < forgetting <= 1:
        raise DataShapeError(f"forgetting must be in (0, 1], got {forgetting}")


def as_block(values) -> np.ndarray:
    """``(B,)`` or ``(B, k)`` → float64 ``(B, k)`` (an empty block stays empty)."""
    arr = np.asarray(values, dtype=np.float64)
    return arr[:, None] if arr.ndim == 1 else arr


def extended_signals(rows: np.ndarray, layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    """Channel-first ``rows (width, B)`` → ``s = [u, y, r, 1]``, ``q = [r, y, 1]``."""
    ones = np.ones((1, rows.shape[1]))
    return np.vstack([rows[layout.s_rows], ones]), np.vstack([rows[layout.q_rows], ones])


@dataclass(frozen=True, slots=True, eq=False)
class RawSums:
    """Raw (uncentred) weighted sums over a set of pairs of one segment; additive over disjoint sets.

    Channels ``s = [u, y, r, 1]`` and ``q = [r, y, 1]`` (constant-one channels last), samples minus the
    segment's ``shift``, lags ``lo … hi`` with ``lo = min(τ0, 0)``, ``hi = max(τ1, 0)``.

    Attributes
    ----------
    pairs : (L, n_s + 1, n_q + 1) float64 — ``Σ w s(t+τ) q(t)ᵀ`` per lag: ``pairs[τ, :-1, -1]`` sums
        ``s``, ``pairs[τ, -1, :-1]`` sums ``q``, ``pairs[τ, -1, -1]`` sums the weights of the pairs
        (at lag 0: the sample sums and the weight)
    sq : (n_s,) float64 — ``Σ w s²`` over the samples
    """

    pairs: np.ndarray
    sq: np.ndarray

    @classmethod
    def zeros(cls, n_lags: int, layout: Layout) -> "RawSums":
        return cls(np.zeros((n_lags, layout.n_s + 1, layout.n_q + 1)), np.zeros(layout.n_s))

    def __add__(self, other: "RawSums") -> "RawSums":
        return RawSums(self.pairs + other.pairs, self.sq + other.sq)

    def __sub__(self, other: "RawSums") -> "RawSums":
        return RawSums(self.pairs - other.pairs, self.sq - other.sq)


def _centred(pairs: np.ndarray, sq: np.ndarray, zero: int) -> tuple[np.ndarray, ...]:
    """Runs' raw sums (stacked: ``pairs (R, L, n_s + 1, n_q + 1)``, ``sq (R, n_s)``), each centred with its own
    mean: ``(c (R, L, n_s, n_q), pair weights (R, L), Σ w s² (R, n_s), Σ w s (R, n_s), weight (R,))``; a run
    without weight adds nothing."""
    weight = pairs[:, zero, -1, -1]
    if not (weight > 0).all():
        pairs, sq, weight = pairs * (weight > 0)[:, None, None, None], sq * (weight > 0)[:, None], weight.clip(0)
    safe = np.where(weight > 0, weight, 1.0)[:, None]
    sum_s, sum_q = pairs[:, zero, :-1, -1], pairs[:, zero, -1, :-1]
    m_s, m_q = sum_s / safe, sum_q / safe
    a_s, a_q, n_tau = pairs[:, :, :-1, -1], pairs[:, :, -1, :-1], pairs[:, :, -1, -1]
    # Σ (s − m_s)(q − m_q)ᵀ over the pairs = Σ s qᵀ − (a_s − n m_s) m_qᵀ − m_s a_qᵀ
    c = pairs[:, :, :-1, :-1] - (a_s - n_tau[:, :, None] * m_s[:, None, :])[:, :, :, None] * m_q[:, None, None, :]
    c -= m_s[:, None, :, None] * a_q[:, :, None, :]
    return c, n_tau, sq - sum_s * m_s, sum_s, weight


class Totals:
    """Centred sums of several runs (segments), each centred with its own mean; → :class:`Correlations`.
    The arrays carry a leading axis: one entry per set of runs (one, or a stack: :meth:`of_runs`)."""

    def __init__(self, n_lags: int, layout: Layout, zero: int, count: int = 1):
        self.layout, self.zero = layout, zero
        self.c = np.zeros((count, n_lags, layout.n_s, layout.n_q))
        self.n = np.zeros((count, n_lags))
        self.sq = np.zeros((count, layout.n_s))
        self.sums = np.zeros((count, layout.n_s))
        self.weight = np.zeros(count)
        self.samples = np.zeros(count, dtype=np.int64)
        self.segments = np.zeros(count, dtype=np.int64)

    def add_run(self, raw: RawSums, shift_s: np.ndarray, samples: int) -> None:
        """Add one run's raw sums (samples minus ``shift_s``, the ``[u, y, r]`` shift)."""
        if raw.pairs[self.zero, -1, -1] <= 0:
            return
        c, n, sq, sum_s, weight = _centred(raw.pairs[None], raw.sq[None], self.zero)
        self.c += c
        self.n += n
        self.sq += sq
        self.sums += sum_s + weight[:, None] * shift_s
        self.weight += weight
        self.samples += int(samples)
        self.segments += 1

    @classmethod
    def of_runs(cls, raw: RawSums, shift_s: np.ndarray, samples: np.ndarray, zero: int, counts: list[int],
                layout: Layout) -> "Totals":
        """A stack of totals, entry ``k`` summing the next ``counts[k]`` of the stacked runs ``raw`` (pairs
        ``(R, L, …)``, shifts ``(R, n_s)``, samples ``(R,)``): the numbers :meth:`add_run` gives, run by run."""
        c, n, sq, sum_s, weight = _centred(raw.pairs, raw.sq, zero)
        out = cls(raw.pairs.shape[1], layout, zero, len(counts))
        has = weight > 0
        counts = np.asarray(counts)
        starts = np.r_[0, np.cumsum(counts)[:-1]]  # the runs are in entry order: each entry sums a contiguous slice
        parts = ((out.c, c), (out.n, n), (out.sq, sq), (out.sums, sum_s + weight[:, None] * shift_s),
                 (out.weight, weight), (out.samples, np.where(has, samples, 0)), (out.segments, has.astype(np.int64)))
        for j in range(int(counts.max(initial=0))):  # run by run, in order: the sums add_run makes, to the last bit
            entries = np.flatnonzero(counts > j)
            for total, part in parts:
                total[entries] += part[starts[entries] + j]
        return out

    def add(self, other: "Totals") -> None:
        self.c += other.c
        self.n += other.n
        self.sq += other.sq
        self.sums += other.sums
        self.weight += other.weight
        self.samples += other.samples
        self.segments += other.segments

    def scale(self, factor: float) -> None:
        self.c *= factor
        self.n *= factor
        self.sq *= factor
        self.sums *= factor
        self.weight *= factor

    def result(self, lags: np.ndarray, out: slice, ts: float) -> Correlations:
        """Normalise per lag; ``out`` selects ``lags`` among the internal lags (a single entry)."""
        return self.results(lags, out, ts, empty=True)[0]

    def results(self, lags: np.ndarray, out: slice, ts: float, empty: bool = False) -> list[Correlations | None]:
        """:meth:`result` of every entry; an entry without samples gives ``None`` unless ``empty``."""
        layout = self.layout
        n = self.n[:, out]
        scale = np.divide(1.0, n, out=np.zeros_like(n), where=n > 0)
        rr = self.c[:, out] * scale[:, :, None, None]
        w = self.weight[:, None]
        var = np.divide(self.sq, w, out=np.zeros_like(self.sq), where=w > 0)
        mean = np.divide(self.sums, w, out=np.zeros_like(self.sums), where=w > 0)
        n_u, n_y, n_r = layout.n_u, layout.n_y, layout.n_r
        su, sy, sr = slice(0, n_u), slice(n_u, n_u + n_y), slice(n_u + n_y, n_u + n_y + n_r)
        qr, qy = slice(0, n_r), slice(n_r, n_r + n_y)
        lags = lags.copy()
        lags.setflags(write=False)
        parts = [rr[:, :, su, qr], rr[:, :, sy, qr], rr[:, :, sr, qr], rr[:, :, sy, qy], n,
                 var[:, sr], var[:, su], var[:, sy], mean[:, sr], mean[:, su], mean[:, sy]]
        parts = [np.ascontiguousarray(a) for a in parts]
        for a in parts:
            a.setflags(write=False)
        return [Correlations(lags, *(a[k] for a in parts), weight=float(self.weight[k]),
                             samples=int(self.samples[k]), segments=int(self.segments[k]), ts=float(ts))
                if empty or self.samples[k] else None for k in range(len(self.weight))]


def correlations(signals: Signals, tau0: int, tau1: int, *, forgetting: float | None = None,
                 workers: int | None = None) -> Correlations:
    """Batch estimate over lags ``[tau0, tau1]`` (FFT, per-segment means removed, per-lag normalisation).

    With ``forgetting`` λ, sample ``k`` of ``N`` (segments concatenated) weighs ``λ^(N-1-k)`` on the
    later sample of each pair, exactly as :class:`CorrelationAccumulator` does. ``workers`` is
    passed to ``scipy.fft`` (``-1``: all cores; default one).
    """
    _check_forgetting(forgetting)
    out_lags = check_lags(tau0, tau1)
    lo, hi = min(int(tau0), 0), max(int(tau1), 0)
    lags = np.arange(lo, hi + 1, dtype=np.int64)
    layout = Layout(signals.r.shape[1], signals.u.shape[1], signals.y.shape[1])
    w_all = _forgetting_weights(signals.n_samples, forgetting)
    rows_all = np.vstack([signals.r.T, signals.u.T, signals.y.T])  # channel-first [r | u | y]
    totals = Totals(len(lags), layout, -lo)
    bounds = signals.segment_bounds()
    for start, stop in bounds:
        rows = rows_all[:, start:stop]
        w = None if w_all is None else w_all[start:stop]
        wsum = float(stop - start) if w is None else float(w.sum())
        if wsum == 0:
            continue
        shift = (rows.sum(axis=1) if w is None else rows @ w) / wsum  # the exact mean: centring is trivial
        s, q = extended_signals(rows - shift[:, None], layout)
        pairs = pair_sums(s, q, lags, 0, w, workers=workers, which=layout.needed)
        pairs[:, -1, -1] = _pair_weights(stop - start, lags, w)
        sq = np.einsum("ik,ik->i", s[:-1], s[:-1]) if w is None else np.einsum("k,ik,ik->i", w, s[:-1], s[:-1])
        totals.add_run(RawSums(pairs, sq), shift[layout.s_rows], stop - start)
    totals.segments[:] = len(bounds)
    return totals.result(out_lags, slice(int(tau0) - lo, int(tau1) - lo + 1), signals.ts)


def _pair_weights(count: int, lags: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
    """Exact weight of the pairs at each lag in one segment of ``count`` samples (later sample weighs)."""
    gap = np.abs(lags)
    if weights is None:
        return np.maximum(count - gap, 0).astype(float)
    tail = np.concatenate([np.cumsum(weights[::-1])[::-1], [0.0]])  # tail[k] = Σ_{i>=k} w_i
    return tail[np.minimum(gap, count)]


def combine_correlations(parts) -> Correlations:
    """Correlations of the union of disjoint data windows, from each window's :class:`Correlations`.

    The sums behind the estimates are additive: ``R(τ) = Σ_i n_i(τ) R_i(τ) / Σ_i n_i(τ)`` (``n_i`` = each
    part's pair weights), and the variances and means by the parts' ``weight``; ``samples``,
    ``segments`` and ``weight`` add up. Each part keeps its own centring, so the result equals
    :func:`correlations` of the parts concatenated as separate segments (no pair spans two parts).
    All parts must share lags, channel counts and ``ts``.
    """
    parts = list(parts)
    if not parts:
        raise DataShapeError("combine_correlations needs at least one part")
    first = parts[0]
    for p in parts[1:]:
        if not np.array_equal(p.lags, first.lags) or p.channels != first.channels:
            raise DataShapeError("correlation parts must share lags and channel counts")
        if p.ts != first.ts:
            raise DataShapeError(f"correlation parts have different ts ({p.ts} vs {first.ts})")
    n = sum(p.pairs for p in parts)
    scale = np.divide(1.0, n, out=np.zeros_like(n), where=n > 0)[:, None, None]
    w = np.array([p.weight for p in parts], dtype=float)
    total = float(w.sum())

    def lagged(name):
        return sum(p.pairs[:, None, None] * getattr(p, name) for p in parts) * scale

    def weighted(name):
        return sum(wi * getattr(p, name) for wi, p in zip(w, parts)) / total if total > 0 else getattr(first, name) * 0

    arrays = [first.lags.copy(), lagged("r_ur"), lagged("r_yr"), lagged("r_rr"), lagged("r_yy"), n.astype(float),
              weighted("var_r"), weighted("var_u"), weighted("var_y"),
              weighted("mean_r"), weighted("mean_u"), weighted("mean_y")]
    for a in arrays:
        a.setflags(write=False)
    return Correlations(*arrays, weight=total, samples=sum(p.samples for p in parts),
                        segments=sum(p.segments for p in parts), ts=first.ts)


class _Segment:
    """Raw weighted sums of one contiguous segment (channels ``s = [u, y, r, 1]``, ``q = [r, y, 1]``)."""

    __slots__ = ("pairs", "sq", "tail_s", "tail_q", "shift", "samples")

    def __init__(self, n_lags: int, layout: Layout):
        self.pairs = np.zeros((n_lags, layout.n_s + 1, layout.n_q + 1))
        self.sq = np.zeros(layout.n_s)
        self.tail_s = np.zeros((layout.n_s + 1, 0))  # channel-first history
        self.tail_q = np.zeros((layout.n_q + 1, 0))
        self.shift: np.ndarray | None = None  # (width,) in [r | u | y]
        self.samples = 0

    def scale(self, factor: float) -> None:
        self.pairs *= factor
        self.sq *= factor

    def raw(self) -> RawSums:
        return RawSums(self.pairs.copy(), self.sq.copy())


class CorrelationAccumulator:
    """Streaming correlations over lags ``[tau0, tau1]``; equals :func:`correlations` to rounding.

    Parameters
    ----------
    tau0, tau1 : int — lag window; it always includes lag 0 internally for the segment means.
    n_r, n_u, n_y : int — channel counts.
    ts : float — sample period [s].
    forgetting : float in (0, 1], optional — exponential forgetting factor λ per sample.
    min_block : int — pushes are buffered until this many samples are pending (or until
        :meth:`correlations` / :meth:`new_segment`), so that small pushes cost no more per sample
        than large ones. Buffering never changes the result.
    shift : ``"first"`` (default: each segment's first sample is subtracted before summing, for
        precision) or ``None`` (the caller has shifted the samples; :mod:`servoid.core.sliding`).

    Cost per sample is O(log B) per channel pair for blocks of B samples (FFT of the block plus the
    last ``max(|τ0|, τ1)`` samples kept from the previous block).

    Examples
    --------
    >>> import numpy as np
    >>> from servoid.core import Signals
    >>> rng = np.random.default_rng(0)
    >>> r, u, y = rng.standard_normal((3, 1000, 1))
    >>> acc = CorrelationAccumulator(-3, 5, n_r=1, n_u=1, n_y=1, ts=0.01)
    >>> for k in range(0, 1000, 128):
    ...     acc.push(r[k:k+128], u[k:k+128], y[k:k+128])
    >>> batch = correlations(Signals(r=r, u=u, y=y, ts=0.01), -3, 5)
    >>> bool(np.allclose(acc.correlations().r_yr, batch.r_yr, rtol=1e-10, atol=1e-13))
    True
    """

    def __init__(self, tau0: int, tau1: int, *, n_r: int, n_u: int, n_y: int, ts: float,
                 forgetting: float | None = None, min_block: int = 4096, shift: str | None = "first"):
        _check_forgetting(forgetting)
        if min(n_r, n_u, n_y) < 1:
            raise DataShapeError(f"channel counts must be >= 1, got n_r={n_r}, n_u={n_u}, n_y={n_y}")
        if shift not in ("first", None):
            raise DataShapeError(f"shift must be 'first' or None, got {shift!r}")
        self._lags_out = check_lags(tau0, tau1)
        lo, hi = min(int(tau0), 0), max(int(tau1), 0)
        self._lags = np.arange(lo, hi + 1, dtype=np.int64)
        self._out = slice(int(tau0) - lo, int(tau1) - lo + 1)
        self._zero = -lo
        self._reach = max(hi, -lo)
        self.n_r, self.n_u, self.n_y, self.ts, self.forgetting = n_r, n_u, n_y, float(ts), forgetting
        self.layout = Layout(n_r, n_u, n_y)
        self._needed = self.layout.needed
        self.min_block = int(min_block)
        self._auto_shift = shift == "first"
        self._closed = Totals(len(self._lags), self.layout, self._zero)
        self._current = _Segment(len(self._lags), self.layout)
        self._pending: list[np.ndarray] = []  # (width, B) channel-first blocks [r | u | y]
        self._pending_count = 0
        self._segment_id: int | None = None
        self.samples = 0
        self.segments = 0

    def new_segment(self) -> None:
        """Close the current segment: no pair will span the gap that follows."""
        self._flush()
        seg = self._current
        if seg.samples:
            self._closed.add_run(RawSums(seg.pairs, seg.sq), self._shift_s(seg), seg.samples)
        self._current = _Segment(len(self._lags), self.layout)

    def _shift_s(self, seg: _Segment) -> np.ndarray:
        return np.zeros(self.layout.n_s) if seg.shift is None else seg.shift[self.layout.s_rows]

    def push(self, r, u, y, *, segment_id: int | None = None) -> None:
        """Add a block of samples ``(B, n_r)``, ``(B, n_u)``, ``(B, n_y)``.

        A ``segment_id`` different from the previous block's starts a new segment.
        """
        r, u, y = (as_block(v) for v in (r, u, y))
        if not (len(r) == len(u) == len(y)):
            raise DataShapeError(f"block lengths differ: r {len(r)}, u {len(u)}, y {len(y)}")
        if (r.shape[1], u.shape[1], y.shape[1]) != (self.n_r, self.n_u, self.n_y):
            raise DataShapeError(
                f"block channels (r, u, y) = {(r.shape[1], u.shape[1], y.shape[1])}, "
                f"expected {(self.n_r, self.n_u, self.n_y)}"
            )
        self._push_block(np.vstack([r.T, u.T, y.T]), segment_id)

    def push_rows(self, rows, *, segment_id: int | None = None) -> None:
        """:meth:`push` for rows ``(B, n_r + n_u + n_y)`` in the one layout ``[r | u | y]``."""
        rows = np.asarray(rows, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != self.layout.width:
            raise DataShapeError(f"rows must be (B, {self.layout.width}) [r | u | y], got {rows.shape}")
        self._push_block(rows.T, segment_id)

    def _push_block(self, block: np.ndarray, segment_id: int | None) -> None:
        """``block (width, B)`` channel-first ``[r | u | y]``."""
        if not np.isfinite(block).all():
            raise DataShapeError("block contains NaN or infinite values")
        if segment_id is not None and segment_id != self._segment_id:
            if self._segment_id is not None:
                self.new_segment()
            self._segment_id = segment_id
        if not block.shape[1]:
            return
        seg = self._current
        if seg.shift is None and not self._pending:
            self.segments += 1
            seg.shift = block[:, 0].copy() if self._auto_shift else np.zeros(block.shape[0])
        self._pending.append(block - seg.shift[:, None])
        self._pending_count += block.shape[1]
        self.samples += block.shape[1]
        if self._pending_count >= self.min_block:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        block = self._pending[0] if len(self._pending) == 1 else np.hstack(self._pending)
        self._pending, self._pending_count = [], 0
        b = block.shape[1]
        seg = self._current
        s_new, q_new = extended_signals(block, self.layout)
        s_ext = np.hstack([seg.tail_s, s_new])
        q_ext = np.hstack([seg.tail_q, q_new])
        hist = seg.tail_s.shape[1]
        if self.forgetting is None:
            weights = w_block = None
        else:
            decay = self.forgetting ** b
            seg.scale(decay)
            self._closed.scale(decay)
            w_block = _forgetting_weights(b, self.forgetting)
            weights = np.concatenate([np.zeros(hist), w_block])
        pairs = pair_sums(s_ext, q_ext, self._lags, hist, weights, which=self._needed)
        # The pair counts (weights) are known exactly (and the FFT would leave them rounded).
        gap = np.abs(self._lags)
        if weights is None:
            pairs[:, -1, -1] = np.maximum(seg.samples + b - gap, 0) - np.maximum(seg.samples - gap, 0)
        else:
            pairs[:, -1, -1] = _pair_weights(hist + b, self._lags, weights) - _pair_weights(hist, self._lags,
                                                                                             weights[:hist])
        seg.pairs += pairs
        s0 = s_new[:-1]
        seg.sq += np.einsum("ik,ik->i", s0, s0) if w_block is None else np.einsum("k,ik,ik->i", w_block, s0, s0)
        seg.samples += b
        keep = max(s_ext.shape[1] - self._reach, 0)
        seg.tail_s, seg.tail_q = s_ext[:, keep:], q_ext[:, keep:]

    def raw_sums(self) -> RawSums:
        """Raw sums (copies) of the current segment: the pairs pushed since the last new segment.

        Over the internal lags ``[min(tau0, 0), max(tau1, 0)]``, samples minus the segment's shift;
        with forgetting, weighted as now.
        """
        self._flush()
        return self._current.raw()

    def correlations(self) -> Correlations:
        """The current estimate over ``[tau0, tau1]``."""
        self._flush()
        totals = Totals(len(self._lags), self.layout, self._zero)
        totals.add(self._closed)
        seg = self._current
        if seg.samples:
            totals.add_run(RawSums(seg.pairs, seg.sq), self._shift_s(seg), seg.samples)
        totals.samples[:], totals.segments[:] = self.samples, self.segments
        return totals.result(self._lags_out, self._out, self.ts)
