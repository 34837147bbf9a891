"""Correlation estimates: batch :func:`correlations` against the definition (direct O(N·L) loop),
and the streaming :class:`CorrelationAccumulator` against the batch, block split by block split.

Definition (docs/method.md §1 and the ``correlation`` module docstring)::

    R_sq(τ) = Σ_pairs w(max(t, t+τ)) s(t+τ) q(t)ᵀ / n(τ),   n(τ) = Σ_pairs w(max(t, t+τ)),   w(k) = λ^(N-1-k)

(1 without forgetting) over the pairs ``τ`` apart inside each segment, with each segment's (weighted)
mean removed: every lag is normalised by its own pairs. ``s ∈ {u, y, r}``, ``q ∈ {r, y}``.
"""

from __future__ import annotations

import functools
import pickle
import warnings

import numpy as np
import pytest
import scipy.signal
from hypothesis import given, settings
from hypothesis import strategies as st

from servoid.core import CorrelationAccumulator, DataShapeError, Signals, correlations

TS = 0.01

# On a failure, Hypothesis's pytest plugin imports libcst to write a patch; that import emits a
# DeprecationWarning (mypy_extensions) which ``filterwarnings = error`` turns into an INTERNALERROR
# hiding the real failure. Importing it here, warnings silenced, keeps failures readable.
with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)
    try:
        import libcst  # noqa: F401
    except ImportError:
        pass


def correlated_data(seed: int, n: int, n_r: int, n_u: int, n_y: int, segment_lengths=None,
                    offset_scale: float = 5.0):
    """``r`` white; ``u`` = filtered ``r`` + noise; ``y`` = filtered ``u`` + noise; per-segment offsets."""
    g = np.random.default_rng(seed)
    r = g.standard_normal((n, n_r))
    mix_u = g.standard_normal((n_r, n_u))
    u = scipy.signal.lfilter([0.5, 0.3], [1.0, -0.6], r @ mix_u, axis=0) + 0.3 * g.standard_normal((n, n_u))
    mix_y = g.standard_normal((n_u, n_y))
    y = scipy.signal.lfilter([0.0, 0.4], [1.0, -0.8], u @ mix_y, axis=0) + 0.3 * g.standard_normal((n, n_y))
    lengths = [n] if segment_lengths is None else list(segment_lengths)
    assert sum(lengths) == n
    seg = np.repeat(np.arange(len(lengths)), lengths)
    # A different constant offset per segment and channel: only per-segment centring removes it.
    for x in (r, u, y):
        x += offset_scale * g.standard_normal((len(lengths), x.shape[1]))[seg]
    return r, u, y, seg


def direct_correlations(r, u, y, seg, lags, forgetting=None):
    """The definition, literally: loops over segments, lags and samples.

    Returns ``r_ur, r_yr, r_rr, r_yy, pairs, var_r, var_u, var_y, weight``.
    """
    n = len(r)
    w = np.ones(n) if forgetting is None else forgetting ** (n - 1 - np.arange(n, dtype=float))
    s_all, q_all = np.hstack([u, y, r]), np.hstack([r, y])
    total = w.sum()
    out = np.zeros((len(lags), s_all.shape[1], q_all.shape[1]))
    pairs = np.zeros(len(lags))
    sq_s = np.zeros(s_all.shape[1])
    for sid in np.unique(seg):
        idx = np.flatnonzero(seg == sid)
        a, b = idx[0], idx[-1] + 1
        ws = w[a:b]
        s = s_all[a:b] - (ws[:, None] * s_all[a:b]).sum(0) / ws.sum()
        q = q_all[a:b] - (ws[:, None] * q_all[a:b]).sum(0) / ws.sum()
        sq_s += (ws[:, None] * s * s).sum(0)
        m = b - a
        for li, tau in enumerate(lags):
            for t in range(m):
                if 0 <= t + tau < m:
                    out[li] += ws[max(t, t + tau)] * np.outer(s[t + tau], q[t])
                    pairs[li] += ws[max(t, t + tau)]
    out /= np.where(pairs > 0, pairs, 1.0)[:, None, None]
    n_u, n_y, n_r = u.shape[1], y.shape[1], r.shape[1]
    su, sy, sr = slice(0, n_u), slice(n_u, n_u + n_y), slice(n_u + n_y, None)
    qr, qy = slice(0, n_r), slice(n_r, None)
    return (out[:, su, qr], out[:, sy, qr], out[:, sr, qr], out[:, sy, qy], pairs,
            sq_s[sr] / total, sq_s[su] / total, sq_s[sy] / total, total)


def assert_same_correlations(got, want, *, rtol=1e-9):
    """Equal to rounding, relative to the channels' standard deviations (centring cancels digits)."""
    scale_ur = np.sqrt(np.outer(want.var_u, want.var_r))[None]
    scale_yr = np.sqrt(np.outer(want.var_y, want.var_r))[None]
    np.testing.assert_array_equal(got.lags, want.lags)
    assert np.all(np.abs(got.r_ur - want.r_ur) <= rtol * scale_ur)
    assert np.all(np.abs(got.r_yr - want.r_yr) <= rtol * scale_yr)
    assert np.all(np.abs(got.r_rr - want.r_rr) <= rtol * np.sqrt(np.outer(want.var_r, want.var_r))[None])
    assert np.all(np.abs(got.r_yy - want.r_yy) <= rtol * np.sqrt(np.outer(want.var_y, want.var_y))[None])
    np.testing.assert_allclose(got.pairs, want.pairs, rtol=1e-12)
    for name in ("var_r", "var_u", "var_y"):
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=rtol, atol=0)
    assert got.weight == pytest.approx(want.weight, rel=1e-12)
    assert got.samples == want.samples
    assert got.segments == want.segments


# --- batch against the definition ---------------------------------------------------------------

@pytest.mark.parametrize("forgetting", [None, 0.97])
@pytest.mark.parametrize("channels", [(1, 1, 1), (2, 2, 1), (1, 2, 3)])
def test_batch_matches_direct_definition(forgetting, channels):
    """Three segments (one shorter than the lag reach), lags -9..12, offsets per segment."""
    n_r, n_u, n_y = channels
    r, u, y, seg = correlated_data(1, 80, n_r, n_u, n_y, segment_lengths=[30, 4, 46])
    lags = np.arange(-9, 13)
    got = correlations(Signals(r=r, u=u, y=y, ts=TS, segments=seg), -9, 12, forgetting=forgetting)
    r_ur, r_yr, r_rr, r_yy, pairs, var_r, var_u, var_y, weight = direct_correlations(r, u, y, seg, lags, forgetting)
    np.testing.assert_array_equal(got.lags, lags)
    np.testing.assert_allclose(got.pairs, pairs, rtol=1e-12)
    for name, want in (("r_ur", r_ur), ("r_yr", r_yr), ("r_rr", r_rr), ("r_yy", r_yy)):
        np.testing.assert_allclose(getattr(got, name), want, rtol=1e-10, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(got.var_r, var_r, rtol=1e-12)
    np.testing.assert_allclose(got.var_u, var_u, rtol=1e-12)
    np.testing.assert_allclose(got.var_y, var_y, rtol=1e-12)
    assert got.weight == pytest.approx(weight, rel=1e-12)
    assert (got.samples, got.segments, got.ts) == (80, 3, TS)
    assert got.r_ur.shape == (len(lags), n_u, n_r) and got.r_yr.shape == (len(lags), n_y, n_r)


def test_batch_never_pairs_across_segments():
    """Same samples, one segment vs. two: only lags that cross the cut may differ, and a
    segment boundary is exactly a hard gap (equals correlating the halves separately)."""
    r, u, y, _ = correlated_data(2, 200, 1, 1, 1, offset_scale=0.0)
    seg = np.repeat([0, 1], [120, 80])
    split = correlations(Signals(r=r, u=u, y=y, ts=TS, segments=seg), -5, 5)
    parts = [correlations(Signals(r=r[a:b], u=u[a:b], y=y[a:b], ts=TS), -5, 5) for a, b in ((0, 120), (120, 200))]
    pooled = sum(p.r_yr * p.pairs[:, None, None] for p in parts) / sum(p.pairs for p in parts)[:, None, None]
    np.testing.assert_allclose(split.r_yr, pooled, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(split.pairs, 200 - 2 * np.abs(np.arange(-5, 6)))
    whole = correlations(Signals(r=r, u=u, y=y, ts=TS), -5, 5)
    assert not np.allclose(whole.r_yr, split.r_yr, rtol=1e-6)


def test_batch_zero_lag_is_the_covariance():
    r, u, y, _ = correlated_data(3, 500, 2, 1, 1)
    c = correlations(Signals(r=r, u=u, y=y, ts=TS), -2, 2)
    cov = np.cov(np.hstack([u, r]).T, bias=True)
    np.testing.assert_allclose(c.r_ur[2], cov[:1, 1:], rtol=1e-10)
    np.testing.assert_allclose(c.var_r, np.diag(cov)[1:], rtol=1e-12)


def test_sub_window_equals_direct_window():
    r, u, y, seg = correlated_data(4, 300, 1, 1, 1, segment_lengths=[100, 200])
    sig = Signals(r=r, u=u, y=y, ts=TS, segments=seg)
    wide = correlations(sig, -10, 20)
    narrow = correlations(sig, -3, 7)
    sub = wide.at(-3, 7)
    np.testing.assert_array_equal(sub.lags, narrow.lags)
    np.testing.assert_allclose(sub.r_yr, narrow.r_yr, rtol=1e-12, atol=1e-14)
    with pytest.raises(DataShapeError, match="not inside"):
        wide.at(-11, 0)


# --- streaming against batch -------------------------------------------------------------------

CONFIGS = [
    # (tau0, tau1, n_r, n_u, n_y, segment lengths)
    (-6, 9, 1, 1, 1, (250, 7, 343)),
    (-10, 39, 2, 2, 2, (300, 300)),
    (-4, 4, 3, 2, 1, (600,)),
    (2, 6, 1, 2, 1, (200, 150, 250)),     # window without lag 0
    (-8, -3, 2, 1, 1, (90, 510)),          # negative lags only
]


@functools.lru_cache(maxsize=None)
def _config_data(k: int):
    tau0, tau1, n_r, n_u, n_y, lengths = CONFIGS[k]
    r, u, y, seg = correlated_data(100 + k, sum(lengths), n_r, n_u, n_y, segment_lengths=lengths)
    for a in (r, u, y, seg):
        a.setflags(write=False)
    return r, u, y, seg


def _stream(k, cuts, forgetting, use_segment_id, min_block=1):
    """Push config ``k``'s data in blocks split at ``cuts`` and at every segment boundary.

    ``min_block=1`` processes every push at once (each cut is a real block boundary); larger
    values let the accumulator buffer pushes, which must not change the result either.
    """
    tau0, tau1, n_r, n_u, n_y, _ = CONFIGS[k]
    r, u, y, seg = _config_data(k)
    edges = sorted(set(cuts) | set((np.flatnonzero(np.diff(seg)) + 1).tolist()) | {0, len(r)})
    acc = CorrelationAccumulator(tau0, tau1, n_r=n_r, n_u=n_u, n_y=n_y, ts=TS, forgetting=forgetting,
                                 min_block=min_block)
    previous = seg[0]
    for a, b in zip(edges[:-1], edges[1:]):
        if use_segment_id:
            acc.push(r[a:b], u[a:b], y[a:b], segment_id=int(seg[a]))
        else:
            if seg[a] != previous:
                acc.new_segment()
                previous = seg[a]
            acc.push(r[a:b], u[a:b], y[a:b])
    return acc


def _batch(k, forgetting):
    tau0, tau1, *_ = CONFIGS[k]
    r, u, y, seg = _config_data(k)
    return correlations(Signals(r=r, u=u, y=y, ts=TS, segments=seg), tau0, tau1, forgetting=forgetting)


@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(k=st.integers(0, len(CONFIGS) - 1),
       cuts=st.sets(st.integers(1, 599), max_size=40),
       forgetting=st.sampled_from([None, 0.9995, 0.99]),
       use_segment_id=st.booleans(),
       min_block=st.sampled_from([1, 1, 16, 4096]))
def test_stream_equals_batch_for_any_block_split(k, cuts, forgetting, use_segment_id, min_block):
    got = _stream(k, cuts, forgetting, use_segment_id, min_block).correlations()
    assert_same_correlations(got, _batch(k, forgetting))


@pytest.mark.parametrize("forgetting", [None, 0.9995])
@pytest.mark.parametrize("k", range(len(CONFIGS)))
def test_stream_single_huge_block_and_size_one_blocks(k, forgetting):
    """One block per segment vs. one sample per push (processed one by one, or buffered by the
    default ``min_block``): all equal the batch."""
    n = len(_config_data(k)[0])
    want = _batch(k, forgetting)
    assert_same_correlations(_stream(k, [], forgetting, True).correlations(), want)
    assert_same_correlations(_stream(k, range(1, n), forgetting, False).correlations(), want)
    assert_same_correlations(_stream(k, range(1, n), forgetting, True, min_block=4096).correlations(), want)


def test_stream_forgetting_weight_is_geometric_sum():
    k, lam = 1, 0.99
    acc = _stream(k, range(0, 600, 37), lam, True)
    assert acc.samples == 600
    c = acc.correlations()
    assert c.weight == pytest.approx((1 - lam ** 600) / (1 - lam), rel=1e-12)
    assert c.samples == 600 and c.segments == 2


def test_stream_forgetting_discounts_old_data():
    """With forgetting, data long past count (almost) nothing: the estimate after a regime
    change equals the batch estimate over the recent samples only."""
    r1, u1, y1, _ = correlated_data(7, 3000, 1, 1, 1, offset_scale=0.0)
    r2, u2, y2, _ = correlated_data(8, 3000, 1, 1, 1, offset_scale=0.0)
    lam = 0.99  # time constant 100 samples: 3000 samples ago weighs 1e-13
    acc = CorrelationAccumulator(-3, 3, n_r=1, n_u=1, n_y=1, ts=TS, forgetting=lam)
    acc.push(r1, u1, y1)
    acc.push(r2, u2, y2)
    recent = correlations(Signals(r=r2, u=u2, y=y2, ts=TS), -3, 3, forgetting=lam)
    np.testing.assert_allclose(acc.correlations().r_yr, recent.r_yr, rtol=1e-8, atol=1e-10)
    plain = correlations(Signals(r=np.vstack([r1, r2]), u=np.vstack([u1, u2]), y=np.vstack([y1, y2]), ts=TS), -3, 3)
    assert not np.allclose(plain.r_yr, recent.r_yr, rtol=0.05)


def test_stream_repeated_segment_id_continues_the_segment():
    """Pushing twice with the same ``segment_id`` is one contiguous segment; a new id is a gap."""
    r, u, y, _ = correlated_data(9, 400, 1, 1, 1)
    acc = CorrelationAccumulator(-5, 5, n_r=1, n_u=1, n_y=1, ts=TS)
    acc.push(r[:150], u[:150], y[:150], segment_id=3)
    acc.push(r[150:], u[150:], y[150:], segment_id=3)
    assert_same_correlations(acc.correlations(), correlations(Signals(r=r, u=u, y=y, ts=TS), -5, 5))
    acc2 = CorrelationAccumulator(-5, 5, n_r=1, n_u=1, n_y=1, ts=TS)
    acc2.push(r[:150], u[:150], y[:150], segment_id=3)
    acc2.push(r[150:], u[150:], y[150:], segment_id=4)
    seg = np.repeat([3, 4], [150, 250])
    assert_same_correlations(acc2.correlations(), correlations(Signals(r=r, u=u, y=y, ts=TS, segments=seg), -5, 5))


def test_stream_zero_lag_window_values():
    """Window [0, 0] (reach 0, nothing carried across blocks): values equal the batch."""
    r, u, y, seg = correlated_data(11, 600, 1, 2, 1, segment_lengths=[100, 200, 300])
    acc = CorrelationAccumulator(0, 0, n_r=1, n_u=2, n_y=1, ts=TS, min_block=1)
    for a in range(0, 600, 50):
        acc.push(r[a:a + 50], u[a:a + 50], y[a:a + 50], segment_id=int(seg[a]))
    got = acc.correlations()
    want = correlations(Signals(r=r, u=u, y=y, ts=TS, segments=seg), 0, 0)
    np.testing.assert_allclose(got.r_ur, want.r_ur, rtol=1e-10)
    np.testing.assert_allclose(got.r_yr, want.r_yr, rtol=1e-10)
    assert got.weight == want.weight == 600


def test_stream_zero_lag_window_counts_segments():
    r, u, y, seg = correlated_data(11, 600, 1, 1, 1, segment_lengths=[100, 200, 300])
    acc = CorrelationAccumulator(0, 0, n_r=1, n_u=1, n_y=1, ts=TS, min_block=1)
    for a in range(0, 600, 50):
        acc.push(r[a:a + 50], u[a:a + 50], y[a:a + 50], segment_id=int(seg[a]))
    assert acc.correlations().segments == 3


def _state_size(window, n: int, min_block: int = 1) -> int:
    """Pickled size of an accumulator fed ``n`` samples in blocks of 500 (buffers flushed)."""
    acc = CorrelationAccumulator(*window, n_r=1, n_u=1, n_y=1, ts=TS, min_block=min_block)
    x = np.random.default_rng(0).standard_normal((n, 1))
    for a in range(0, n, 500):
        acc.push(x[a:a + 500], x[a:a + 500], x[a:a + 500])
    acc.correlations()  # flushes any buffered block
    return len(pickle.dumps(acc))


@pytest.mark.parametrize("window", [(-4, 6), (1, 3), (-5, -1), (0, 0)])
@pytest.mark.parametrize("min_block", [1, 4096])
def test_stream_state_does_not_grow_with_samples(window, min_block):
    """O(L) state: the pickled accumulator has the same size after 1 000 and 20 000 samples.

    (Regression: the lag window [0, 0] used to keep its whole history, ``s_ext[-0:]``.)
    """
    assert _state_size(window, 1_000, min_block) == _state_size(window, 20_000, min_block)


def test_stream_empty_block_is_a_no_op():
    r, u, y, _ = correlated_data(10, 300, 1, 1, 1)
    acc = CorrelationAccumulator(-3, 3, n_r=1, n_u=1, n_y=1, ts=TS)
    acc.push(r[:100], u[:100], y[:100])
    acc.push(r[100:100], u[100:100], y[100:100])
    acc.push(r[100:], u[100:], y[100:])
    assert_same_correlations(acc.correlations(), correlations(Signals(r=r, u=u, y=y, ts=TS), -3, 3))


def test_stream_rejects_malformed_blocks():
    acc = CorrelationAccumulator(-3, 3, n_r=1, n_u=2, n_y=1, ts=TS)
    ok = np.zeros((5, 1)), np.zeros((5, 2)), np.zeros((5, 1))
    with pytest.raises(DataShapeError, match="block lengths differ"):
        acc.push(ok[0][:4], ok[1], ok[2])
    with pytest.raises(DataShapeError, match=r"expected \(1, 2, 1\)"):
        acc.push(ok[0], ok[0], ok[2])
    bad = ok[2].copy()
    bad[3] = np.nan
    with pytest.raises(DataShapeError, match="NaN or infinite"):
        acc.push(ok[0], ok[1], bad)
    assert acc.samples == 0  # nothing was half-added
    with pytest.raises(DataShapeError, match="forgetting must be in"):
        CorrelationAccumulator(-3, 3, n_r=1, n_u=1, n_y=1, ts=TS, forgetting=1.5)
    with pytest.raises(DataShapeError, match="channel counts"):
        CorrelationAccumulator(-3, 3, n_r=0, n_u=1, n_y=1, ts=TS)
    with pytest.raises(DataShapeError, match="tau1 >= tau0"):
        CorrelationAccumulator(3, -3, n_r=1, n_u=1, n_y=1, ts=TS)


@pytest.mark.parametrize("offset", [1e3, 1e6, 1e7, 1e9])
def test_large_operating_points_cost_no_precision(offset):
    """A servo angle of 1500 µs, an rpm of 20 000: the streaming sums are taken about each segment's
    first sample, so the estimate stays exact to rounding of the *signal*, not of the offset
    (before the shift, R_yr was 0.5 % off at 1e6 and 36 % at 1e7)."""
    r, u, y, seg = correlated_data(11, 6000, 1, 1, 1, segment_lengths=[2500, 3500], offset_scale=0.0)
    r, u, y = r + 0.5 * offset, u - offset, y + offset
    acc = CorrelationAccumulator(-20, 60, n_r=1, n_u=1, n_y=1, ts=TS)
    edges = sorted({*range(0, 6000, 700), 2500, 6000})  # blocks never span the segment change
    for a, b in zip(edges[:-1], edges[1:]):
        acc.push(r[a:b], u[a:b], y[a:b], segment_id=int(seg[a]))
    exact = correlations(Signals(r=r - 0.5 * offset, u=u + offset, y=y - offset, ts=TS, segments=seg), -20, 60)
    got = acc.correlations()
    rel = np.abs(got.r_yr - exact.r_yr).max() / np.abs(exact.r_yr).max()
    assert rel < 1e-9, rel
    np.testing.assert_allclose(got.mean_y, exact.mean_y + offset, rtol=1e-12)
