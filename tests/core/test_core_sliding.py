"""Exact window correlations: the ring of per-block raw sums against batch ``correlations``, and the
correlations of any subset of a window's blocks against batch correlations with those blocks as gaps."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servoid.core import CorrelationAccumulator, Correlations, RawSums, Signals, SlidingCorrelations, correlations
from servoid.core.correlation import Layout
from servoid.core.errors import DataShapeError
from servoid.core.sliding import crossing, piece_sums, window_sums

TS = 0.01
TAU0, TAU1, N_R, N_U, N_Y = -6, 17, 1, 1, 2  # reach 17
LAGS = np.arange(min(TAU0, 0), max(TAU1, 0) + 1)
ZERO = -LAGS[0]
WIDTH = N_R + N_U + N_Y


def split(rows):
    return rows[:, :N_R], rows[:, N_R:N_R + N_U], rows[:, N_R + N_U:]


LAYOUT = Layout(N_R, N_U, N_Y)


def direct_raw(rows: np.ndarray, weights: np.ndarray | None = None) -> RawSums:
    """The definition: ``Σ w[later] s(t+τ) q(t)ᵀ`` over pairs inside ``rows``, ``s = [u, y, r, 1]``,
    ``q = [r, y, 1]``."""
    m = len(rows)
    w = np.ones(m) if weights is None else weights
    r, u, y = split(rows)
    s = np.hstack([u, y, r, np.ones((m, 1))])
    q = np.hstack([r, y, np.ones((m, 1))])
    pairs = np.zeros((len(LAGS), s.shape[1], q.shape[1]))
    for i, tau in enumerate(LAGS):
        for t in range(max(0, -tau), min(m, m - tau)):
            pairs[i] += w[max(t, t + tau)] * np.outer(s[t + tau], q[t])
    keep = np.zeros(pairs.shape[1:], dtype=bool)
    keep[LAYOUT.needed] = True
    keep[-1, -1] = True  # the pair counts
    return RawSums(np.where(keep, pairs, 0.0), w @ s[:, :-1] ** 2)


def accumulated_raw(rows: np.ndarray, block: int = 7, forgetting: float | None = None) -> RawSums:
    acc = CorrelationAccumulator(TAU0, TAU1, n_r=N_R, n_u=N_U, n_y=N_Y, ts=TS, forgetting=forgetting,
                                 min_block=1, shift=None)
    for k in range(0, len(rows), block):
        acc.push(*split(rows[k:k + block]))
    return acc.raw_sums()


def stream(seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, WIDTH))
    x[:, 1:] += 0.8 * np.roll(x[:, :1], 3, axis=0) + 0.3 * np.cumsum(rng.standard_normal((n, 3)), axis=0) / 10
    return x + np.array([2.0, -1.0, 30.0, 0.5])  # offsets: centring must be exact


@pytest.mark.parametrize("forgetting", [None, 0.97])
@pytest.mark.parametrize("m", [1, 5, 17, 18, 40])
def test_accumulator_raw_sums_equal_the_definition(m, forgetting):
    rows = stream(0, m)
    w = None if forgetting is None else forgetting ** np.arange(m - 1, -1, -1.0)
    got, want = accumulated_raw(rows, forgetting=forgetting), direct_raw(rows, w)
    np.testing.assert_allclose(got.pairs, want.pairs, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(got.sq, want.sq, rtol=1e-12)


def make_window(blocks: int) -> SlidingCorrelations:
    return SlidingCorrelations(TAU0, TAU1, n_r=N_R, n_u=N_U, n_y=N_Y, ts=TS, blocks=blocks)


def check_window(x: np.ndarray, segments: np.ndarray, block_len: int, blocks: int, pushes: list[int]) -> None:
    """Stream ``x`` in pushes (cut further at block/segment changes); compare each block's window."""
    n = len(x)
    block = np.arange(n) // block_len
    window = make_window(blocks)
    i, k = 0, 0
    while i < n:
        j = min(n, i + pushes[k % len(pushes)])
        k += 1
        a = i
        while a < j:
            b = a
            while b < j and block[b] == block[a] and segments[b] == segments[a]:
                b += 1
            window.push(*split(x[a:b]), block=int(block[a]), segment=int(segments[a]))
            a = b
        if j == n or block[j] != block[j - 1]:
            bk = int(block[j - 1])
            got = window.correlations(bk)
            lo = max(0, (bk - blocks + 1) * block_len)
            sig = Signals(r=x[lo:j, :1], u=x[lo:j, 1:2], y=x[lo:j, 2:], ts=TS, segments=segments[lo:j])
            want = correlations(sig, TAU0, TAU1)
            assert (got.samples, got.segments, got.weight) == (want.samples, want.segments, want.weight)
            np.testing.assert_array_equal(got.lags, want.lags)
            np.testing.assert_allclose(got.pairs, want.pairs, rtol=1e-12)
            for name in ("r_ur", "r_yr", "r_rr", "r_yy", "var_r", "var_u", "var_y", "mean_r", "mean_u", "mean_y"):
                np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=1e-9, atol=1e-11,
                                           err_msg=name)
        i = j


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), block_len=st.integers(5, 60), blocks=st.integers(1, 6),
       cuts=st.lists(st.integers(1, 299), max_size=6, unique=True),
       pushes=st.lists(st.integers(1, 90), min_size=1, max_size=5))
def test_sliding_window_equals_batch_on_the_window(seed, block_len, blocks, cuts, pushes):
    """Blocks shorter and longer than the lag reach, short segments, any push sizes."""
    n = 300
    segments = np.zeros(n, dtype=int)
    for c in sorted(cuts):
        segments[c:] += 1
    check_window(stream(seed, n), segments, block_len, blocks, pushes)


def test_long_blocks_feed_the_accumulator_in_chunks():
    """More than ``PENDING_ROWS`` samples in one piece."""
    check_window(stream(4, 12_000), np.zeros(12_000, dtype=int), 5_000, 2, [1_500])


def test_reset_forgets_everything():
    window = make_window(3)
    x = stream(1, 50)
    window.push(*split(x), block=0, segment=1)
    window.reset()
    assert window.correlations(0) is None


def test_blocks_must_be_positive():
    with pytest.raises(ValueError, match="blocks"):
        make_window(0)


@pytest.mark.parametrize("nb, na", [(1, 1), (3, 17), (17, 17), (17, 4), (10, 2)])
def test_crossing_sums_are_the_pairs_between_two_runs(nb, na):
    rows = stream(2, nb + na)
    want = direct_raw(rows) - direct_raw(rows[:nb]) - direct_raw(rows[nb:])
    got = crossing(rows[:nb], rows[nb:], int(LAGS[0]), int(LAGS[-1]), LAYOUT)
    np.testing.assert_allclose(got.pairs, want.pairs, rtol=1e-9, atol=1e-9)
    assert np.abs(got.pairs[ZERO]).max() < 1e-9 and not got.sq.any()


@pytest.mark.parametrize("nb, m", [(0, 30), (17, 30), (17, 5), (3, 1), (9, 17), (0, 1)])
def test_a_closed_piece_sums_its_own_pairs_and_those_reaching_back_into_the_rows_before(nb, m):
    """The stacked close of a piece: internal = the pairs inside it, cross = the pairs from ``pre`` into its head."""
    rows = stream(3, nb + m)
    internal, cross = piece_sums(rows[:nb], rows[nb:], int(LAGS[0]), int(LAGS[-1]), LAYOUT)
    want = direct_raw(rows[nb:])
    np.testing.assert_allclose(internal.pairs, want.pairs, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(internal.sq, want.sq, rtol=1e-12)
    head = rows[nb:nb + max(-LAGS[0], LAGS[-1])]
    np.testing.assert_allclose(cross.pairs, (direct_raw(np.vstack([rows[:nb], head])) - direct_raw(rows[:nb])
                                             - direct_raw(head)).pairs, rtol=1e-9, atol=1e-9)
    assert not cross.sq.any()


def batch_without(x: np.ndarray, segments: np.ndarray, edges: np.ndarray, keep: set[int]) -> Correlations:
    """Batch correlations of the kept blocks, each run of kept blocks of one segment a segment of its own."""
    block = np.searchsorted(edges, np.arange(len(x)), side="right") - 1
    kept = np.isin(block, sorted(keep))
    run = np.cumsum(np.r_[True, (np.diff(kept.astype(int)) != 0) | (np.diff(segments) != 0)])
    return correlations(Signals(r=x[kept, :1], u=x[kept, 1:2], y=x[kept, 2:], ts=TS, segments=run[kept]), TAU0, TAU1)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), blocks=st.integers(2, 12), cuts=st.lists(st.integers(1, 399), max_size=4),
       drop=st.sets(st.integers(0, 11), min_size=1, max_size=4))
def test_any_subset_of_blocks_equals_batch_with_gaps(seed, blocks, cuts, drop):
    """Left-out blocks are exact gaps: no pair touches a left-out sample (blocks shorter than the reach included)."""
    n = 400
    x = stream(seed, n)
    segments = np.zeros(n, dtype=int)
    for c in sorted(set(cuts)):
        segments[c:] += 1
    sig = Signals(r=x[:, :1], u=x[:, 1:2], y=x[:, 2:], ts=TS, segments=segments)
    window = window_sums(sig, TAU0, TAU1, blocks=blocks)
    edges = np.linspace(0, n, blocks + 1).round().astype(int)
    drop = {d for d in drop if d < blocks}
    keep = set(range(blocks)) - drop
    for got, want in ((window.correlations(exclude=drop), batch_without(x, segments, edges, keep) if keep else None),
                      (window.correlations(include=drop), batch_without(x, segments, edges, drop) if drop else None)):
        if want is None:
            assert got is None
            continue
        assert (got.samples, got.segments) == (want.samples, want.segments)
        np.testing.assert_allclose(got.pairs, want.pairs, rtol=1e-12)
        for name in ("r_ur", "r_yr", "r_rr", "r_yy", "mean_y", "var_u"):
            np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=1e-9, atol=1e-11, err_msg=name)


def segmented_window(seed: int, blocks: int, cuts: list[int], n: int = 400):
    """The window sums of a seeded stream of ``n`` samples in ``blocks`` blocks, a new segment at each cut."""
    x = stream(seed, n)
    segments = np.zeros(n, dtype=int)
    for c in sorted(set(cuts)):
        segments[c:] += 1
    return window_sums(Signals(r=x[:, :1], u=x[:, 1:2], y=x[:, 2:], ts=TS, segments=segments), TAU0, TAU1,
                       blocks=blocks)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), blocks=st.integers(2, 12), cuts=st.lists(st.integers(1, 399), max_size=4),
       drops=st.lists(st.sets(st.integers(0, 11), max_size=4), min_size=1, max_size=6))
def test_many_subsets_at_once_are_those_subsets_one_by_one(seed, blocks, cuts, drops):
    """``correlations_of`` (a judgement's replicates and folds in one stacked pass) gives exactly the numbers of
    ``correlations`` subset by subset: segments, short pieces, empty and whole subsets included."""
    window = segmented_window(seed, blocks, cuts)
    subsets = [s for d in drops for s in ((None, frozenset(d)), (frozenset(d), None))] + [(None, None)]
    for (include, exclude), got in zip(subsets, window.correlations_of(subsets), strict=True):
        want = window.correlations(include=include, exclude=exclude)
        if want is None:
            assert got is None
            continue
        assert (got.samples, got.segments, got.weight) == (want.samples, want.segments, want.weight)
        for name in ("lags", "r_ur", "r_yr", "r_rr", "r_yy", "pairs", "var_r", "var_u", "var_y", "mean_r", "mean_u",
                     "mean_y"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), blocks=st.integers(2, 12), cuts=st.lists(st.integers(1, 399), max_size=4),
       drop=st.sets(st.integers(0, 11), max_size=4), whole=st.booleans())
def test_a_window_handed_to_another_process_gives_the_same_numbers(seed, blocks, cuts, drop, whole):
    """A window pickled (as the service hands it to its judge process: stacked arrays, not its pieces one by one)
    gives every subset's correlations to the bit, short pieces and segments included."""
    import pickle

    window = segmented_window(seed, blocks, cuts)
    if whole:
        window.correlations()  # cached on the window as a tracked update leaves it
    copy = pickle.loads(pickle.dumps(window))
    assert [(p.block, p.segment, p.samples) for p in copy.pieces] == [(p.block, p.segment, p.samples)
                                                                     for p in window.pieces]
    subsets = [(None, frozenset(drop)), (frozenset(drop), None), (None, None)]
    for got, want in zip(copy.correlations_of(subsets), window.correlations_of(subsets), strict=True):
        if want is None:
            assert got is None
            continue
        for name in ("r_ur", "r_yr", "r_rr", "r_yy", "pairs", "var_u", "mean_y"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    np.testing.assert_array_equal(copy.correlations().pairs, window.correlations().pairs)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), blocks=st.integers(2, 12), cuts=st.lists(st.integers(1, 399), max_size=4),
       drop=st.sets(st.integers(0, 11), max_size=4), lags=st.tuples(st.integers(TAU0, 0), st.integers(0, TAU1)))
def test_a_window_at_fewer_lags_gives_the_same_numbers_at_those_lags(seed, blocks, cuts, drop, lags):
    """``restricted`` (a judgement's replicates at the lags they are read at): every subset's correlations at its
    lags are those of the whole window's lag window cut there — to the bit where no run starts with a piece
    shorter than the reach, to rounding where one does (the pairs reaching past it are summed again)."""
    window = segmented_window(seed, blocks, cuts)
    small = window.restricted(*lags)
    assert (small.tau0, small.tau1) == lags and small.blocks == window.blocks
    subsets = [(None, frozenset(drop)), (frozenset(drop), None), (None, None)]
    for got, want in zip(small.correlations_of(subsets), window.correlations_of(subsets), strict=True):
        if want is None:
            assert got is None
            continue
        want = want.at(*lags)
        np.testing.assert_array_equal(got.lags, want.lags)
        assert (got.samples, got.segments, got.weight) == (want.samples, want.segments, want.weight)
        for name in ("r_ur", "r_yr", "r_rr", "r_yy", "pairs", "var_u", "mean_y"):
            np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=1e-12, atol=1e-13, err_msg=name)
    np.testing.assert_array_equal(small.correlations().r_yr, window.correlations().at(*lags).r_yr)
    assert window.restricted(window.tau0, window.tau1) is window
    with pytest.raises(DataShapeError, match="not inside"):
        window.restricted(TAU0 - 1, TAU1)


@pytest.mark.parametrize("lags", [(-3, 5), (0, 2), (-6, 0)])
def test_a_window_at_fewer_lags_sums_again_the_pairs_reaching_past_a_short_first_piece(lags):
    """A run that starts with a piece shorter than the reach, the rows before it left out: the pairs from those
    rows into the run's later pieces are taken away again, from the restricted window's own edge rows."""
    x = stream(5, 400)
    sig = Signals(r=x[:, :1], u=x[:, 1:2], y=x[:, 2:], ts=TS)
    window = window_sums(sig, TAU0, TAU1, edges=[0, 100, 103, 200, 400])  # block 1: 3 samples, inside a segment
    got = window.restricted(*lags).correlations(exclude={0})
    want = window.correlations(exclude={0}).at(*lags)
    np.testing.assert_allclose(got.pairs, want.pairs, rtol=1e-12)
    for name in ("r_ur", "r_yr", "r_rr", "r_yy"):
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=1e-10, atol=1e-12, err_msg=name)
