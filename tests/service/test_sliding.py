"""The service's sliding window: core's exact window (tests/core/test_sliding.py) on the vehicle clock."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servoid.core import Signals, correlations
from servoid.core.windows import LagWindow, SlidingWindow

TS = 0.01
LW = LagWindow(-6, 17, n_r=1, n_u=1, n_y=2, ts=TS)  # reach 17
WIDTH = 4


def stream(seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, WIDTH))
    x[:, 1:] += 0.8 * np.roll(x[:, :1], 3, axis=0) + 0.3 * np.cumsum(rng.standard_normal((n, 3)), axis=0) / 10
    return x + np.array([2.0, -1.0, 30.0, 0.5])


def check_window(x: np.ndarray, segments: np.ndarray, block_len: int, blocks: int, pushes: list[int]) -> None:
    """Stream ``x`` in pushes (cut further at block/segment changes); compare each block's snapshot."""
    n = len(x)
    t_us = 10_000 * np.arange(n)
    block = np.arange(n) // block_len
    window = SlidingWindow(LW, blocks)
    i, k = 0, 0
    while i < n:
        j = min(n, i + pushes[k % len(pushes)])
        k += 1
        a = i
        while a < j:
            b = a
            while b < j and block[b] == block[a] and segments[b] == segments[a]:
                b += 1
            window.push(x[a:b], t_us[a:b], int(block[a]), int(segments[a]))
            a = b
        if j == n or block[j] != block[j - 1]:
            bk = int(block[j - 1])
            snap = window.snapshot(bk)
            lo = max(0, (bk - blocks + 1) * block_len)
            sig = Signals(r=x[lo:j, :1], u=x[lo:j, 1:2], y=x[lo:j, 2:], ts=TS, segments=segments[lo:j])
            want = correlations(sig, LW.tau0, LW.tau1)
            got = snap.window.correlations()
            assert (got.samples, got.segments) == (want.samples, want.segments)
            assert (snap.samples, snap.segments, snap.effective_samples) == (want.samples, want.segments,
                                                                             float(want.samples))
            assert (snap.start_us, snap.end_us) == (t_us[lo], t_us[j - 1])
            for name in ("r_ur", "r_yr", "r_rr", "r_yy", "pairs", "var_r", "var_u", "var_y", "mean_r", "mean_u",
                         "mean_y"):
                np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=1e-9, atol=1e-11,
                                           err_msg=name)
        i = j


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), block_len=st.integers(5, 60), blocks=st.integers(1, 6),
       cuts=st.lists(st.integers(1, 299), max_size=6, unique=True),
       pushes=st.lists(st.integers(1, 90), min_size=1, max_size=5))
def test_sliding_window_snapshots_equal_batch_on_the_window(seed, block_len, blocks, cuts, pushes):
    n = 300
    segments = np.zeros(n, dtype=int)
    for c in sorted(cuts):
        segments[c:] += 1
    check_window(stream(seed, n), segments, block_len, blocks, pushes)


def test_reset_forgets_everything():
    window = SlidingWindow(LW, 3)
    x = stream(1, 50)
    window.push(x, 10_000 * np.arange(50), 0, 1)
    window.reset()
    assert window.snapshot(0) is None


def test_blocks_must_be_positive():
    with pytest.raises(ValueError, match="blocks"):
        SlidingWindow(LW, 0)
