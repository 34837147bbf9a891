"""Excitation signals (all take a ``numpy.random.Generator`` or are deterministic)."""

from __future__ import annotations

import numpy as np
import scipy.signal


def filtered_white_noise(rng: np.random.Generator, n: int, *, cutoff: float = 0.8, order: int = 4,
                         std: float = 1.0, channels: int = 1) -> np.ndarray:
    """Unit white noise through a Butterworth low-pass at ``cutoff``·Nyquist (the paper's choice).

    Returns ``(n, channels)``. ``cutoff >= 1`` gives plain white noise.
    """
    w = rng.standard_normal((n, channels)) * std
    if cutoff >= 1:
        return w
    b, a = scipy.signal.butter(order, cutoff)
    return scipy.signal.lfilter(b, a, w, axis=0)


def prbs(rng: np.random.Generator, n: int, *, hold: int = 1, amplitude: float = 1.0,
         channels: int = 1) -> np.ndarray:
    """Random binary ±``amplitude`` sequence, each level held for ``hold`` samples; ``(n, channels)``."""
    levels = rng.integers(0, 2, size=(-(-n // hold), channels)) * 2.0 - 1.0
    return amplitude * np.repeat(levels, hold, axis=0)[:n]


def log_chirp(n: int, ts: float, *, f_start_hz: float, f_stop_hz: float, amplitude: float = 1.0,
              fade_s: float = 0.0) -> np.ndarray:
    """Logarithmic sine sweep ``f_start → f_stop`` over ``n`` samples (ArduPilot SystemID style); ``(n, 1)``.

    ``fade_s`` ramps the amplitude in and out over that many seconds.
    """
    t = np.arange(n) * ts
    duration = max(n * ts, ts)
    k = np.log(f_stop_hz / f_start_hz) / duration
    phase = 2 * np.pi * f_start_hz * (np.exp(k * t) - 1) / k
    env = np.ones(n)
    if fade_s > 0:
        ramp = np.clip(np.minimum(t, duration - t) / fade_s, 0, 1)
        env = 0.5 - 0.5 * np.cos(np.pi * ramp)
    return (amplitude * env * np.sin(phase))[:, None]


def square_wave(n: int, ts: float, *, period_s: float, amplitude: float = 1.0) -> np.ndarray:
    """Square wave ±``amplitude`` (PX4-autotune style); ``(n, 1)``."""
    t = np.arange(n) * ts
    return amplitude * np.where((t % period_s) < period_s / 2, 1.0, -1.0)[:, None]


# --- streaming sources: the same signals, block by block, for sample-by-sample simulation -----------


class PeriodicExcitation:
    """Repeats one period ``profile (period, channels)`` forever; :meth:`take` continues where it stopped."""

    def __init__(self, profile: np.ndarray) -> None:
        self.profile = np.array(profile, dtype=float).reshape(len(profile), -1)
        if len(self.profile) == 0:
            raise ValueError("an excitation period needs at least one sample")
        self._pos = 0

    @property
    def channels(self) -> int:
        return self.profile.shape[1]

    def take(self, n: int) -> np.ndarray:
        """The next ``n`` samples, ``(n, channels)``."""
        idx = (self._pos + np.arange(n)) % len(self.profile)
        self._pos = (self._pos + n) % len(self.profile)
        return self.profile[idx]


class FilteredNoiseExcitation:
    """:func:`filtered_white_noise` as an endless stream (the filter state carries across blocks)."""

    def __init__(self, rng: np.random.Generator, *, cutoff: float = 0.8, order: int = 4, std: float = 1.0,
                 channels: int = 1) -> None:
        self._rng, self._std, self.channels = rng, std, channels
        self._filter = None if cutoff >= 1 else scipy.signal.butter(order, cutoff)
        self._zi = None if self._filter is None else np.zeros((max(map(len, self._filter)) - 1, channels))

    def take(self, n: int) -> np.ndarray:
        """The next ``n`` samples, ``(n, channels)``."""
        w = self._rng.standard_normal((n, self.channels)) * self._std
        if self._filter is None:
            return w
        out, self._zi = scipy.signal.lfilter(*self._filter, w, axis=0, zi=self._zi)
        return out


def stagger(profile: np.ndarray, channels: int) -> np.ndarray:
    """One-channel period ``(n, 1)`` copied to ``channels`` columns, each shifted by ``n/channels``.

    Periodic signals are the same on every channel otherwise; shifted copies keep a MIMO loop's
    references from being identical (ArduPilot sweeps one axis at a time for the same reason).
    """
    n = len(profile)
    return np.hstack([np.roll(profile[:, :1], c * n // channels, axis=0) for c in range(channels)])
