"""Excitation generators: spectra, levels, holds, sweep frequencies."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from servoid.sim.plants.excitation import filtered_white_noise, log_chirp, prbs, square_wave


def psd(x: np.ndarray):
    """Welch PSD with frequency in units of Nyquist (fs = 2): unit white noise has PSD 1."""
    return scipy.signal.welch(x, fs=2.0, nperseg=1024, axis=0)


def test_filtered_white_noise_spectrum_cuts_off_above_0_8_nyquist():
    """4th-order Butterworth at 0.8 Nyquist: flat passband, -3 dB at 0.8, >= 25 dB down above 0.9."""
    x = filtered_white_noise(np.random.default_rng(0), 2 ** 18)
    f, p = psd(x[:, 0])
    assert np.mean(p[(f > 0.05) & (f < 0.6)]) == pytest.approx(1.0, rel=0.05)
    assert np.mean(p[np.abs(f - 0.8) < 0.01]) == pytest.approx(0.5, rel=0.15)
    assert np.max(p[f >= 0.9]) < 0.01
    assert np.max(p[f >= 0.95]) < 1e-4


def test_filtered_white_noise_std_channels_and_white_option():
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    x = filtered_white_noise(rng_a, 50_000, std=2.0, channels=3)
    assert x.shape == (50_000, 3)
    f, p = psd(x)
    assert np.mean(p[(f > 0.05) & (f < 0.6)], axis=0) == pytest.approx([4.0] * 3, rel=0.05)
    c = np.corrcoef(x.T)
    assert np.max(np.abs(c - np.eye(3))) < 0.03  # independent channels
    # cutoff >= 1 is the white noise itself, sample for sample.
    np.testing.assert_array_equal(filtered_white_noise(rng_b, 1_000, cutoff=1.0, std=2.0),
                                  2.0 * np.random.default_rng(3).standard_normal((1_000, 1)))


def test_filtered_white_noise_other_cutoff():
    x = filtered_white_noise(np.random.default_rng(1), 2 ** 17, cutoff=0.3)
    f, p = psd(x[:, 0])
    assert np.mean(p[f < 0.2]) == pytest.approx(1.0, rel=0.1)
    assert np.max(p[f > 0.5]) < 0.01


@pytest.mark.parametrize("hold", [1, 3, 7])
def test_prbs_levels_and_hold(hold):
    n, amp = 7_003, 0.3
    x = prbs(np.random.default_rng(5), n, hold=hold, amplitude=amp, channels=2)
    assert x.shape == (n, 2)
    assert set(np.unique(x)) == {-amp, amp}
    full = (n // hold) * hold
    blocks = x[:full].reshape(-1, hold, 2)
    assert np.all(blocks == blocks[:, :1, :])  # constant within each hold
    assert np.all(x[full:] == x[full:full + 1])  # the partial last hold too
    changes = np.flatnonzero(np.any(np.diff(x, axis=0) != 0, axis=1)) + 1
    assert np.all(changes % hold == 0)  # level changes only at hold boundaries
    for ch in range(2):
        assert abs(np.mean(x[:, ch] > 0) - 0.5) < 0.05
        levels = blocks[:, 0, ch]
        assert abs(np.corrcoef(levels[1:], levels[:-1])[0, 1]) < 0.1  # independent levels
    assert abs(np.corrcoef(x[:, 0], x[:, 1])[0, 1]) < 0.1


def _crossings(x: np.ndarray, ts: float) -> np.ndarray:
    """Times of sign changes, linearly interpolated."""
    k = np.flatnonzero(np.signbit(x[:-1]) != np.signbit(x[1:]))
    return (k + x[k] / (x[k] - x[k + 1])) * ts


@pytest.mark.parametrize("f_start, f_stop", [(1.0, 40.0), (0.5, 10.0)])
def test_log_chirp_instantaneous_frequency(f_start, f_stop):
    """Frequency from zero crossings follows f_start·(f_stop/f_start)^(t/T); a log-linear fit
    extrapolates to f_start at t = 0 and f_stop at t = T (within 1 %)."""
    ts, n = 1e-4, 200_000  # T = 20 s
    x = log_chirp(n, ts, f_start_hz=f_start, f_stop_hz=f_stop, amplitude=2.0)[:, 0]
    assert x.shape == (n,)
    assert np.max(np.abs(x)) <= 2.0 and np.max(np.abs(x)) > 1.99
    t = _crossings(x, ts)
    t = t[t > 1e-6]  # the sweep starts at a zero
    mid, freq = 0.5 * (t[1:] + t[:-1]), 0.5 / np.diff(t)
    duration = n * ts
    want = f_start * (f_stop / f_start) ** (mid / duration)
    np.testing.assert_allclose(freq, want, rtol=0.01)
    slope, intercept = np.polyfit(mid, np.log(freq), 1)
    assert np.exp(intercept) == pytest.approx(f_start, rel=0.01)
    assert np.exp(intercept + slope * duration) == pytest.approx(f_stop, rel=0.01)


def test_log_chirp_fade():
    ts, n = 1e-3, 10_000
    x = log_chirp(n, ts, f_start_hz=2.0, f_stop_hz=20.0, fade_s=1.0)[:, 0]
    plain = log_chirp(n, ts, f_start_hz=2.0, f_stop_hz=20.0)[:, 0]
    assert abs(x[0]) < 1e-12 and np.max(np.abs(x[-20:])) < 0.01
    np.testing.assert_allclose(x[2_000:8_000], plain[2_000:8_000], rtol=0, atol=1e-12)  # full amplitude inside
    assert np.max(np.abs(x[:500])) < 0.6  # still ramping up in the first half second


def test_square_wave():
    ts, period = 0.001, 0.1
    x = square_wave(1_000, ts, period_s=period, amplitude=0.7)[:, 0]
    assert set(np.unique(x)) == {-0.7, 0.7}
    assert x[0] == 0.7
    per = x.reshape(10, 100)
    assert np.all(np.abs(np.sum(per > 0, axis=1) - 50) <= 1)
    changes = np.flatnonzero(np.diff(x) != 0) + 1
    assert len(changes) == 19
