"""Block resampling of a window's correlation sums: groups, delete-one replicates, held-out folds.

The correlation sums are additive over time blocks (:class:`~servoid.core.sliding.WindowSums` gives
the exact correlations of any subset of a window's blocks, the left-out blocks acting as gaps). Blocks
are merged into *groups* long compared with the lag window (docs/trust.md); a
replicate leaves one group out (delete-one jackknife), a fold holds a run of adjacent groups out.

The jackknife covariance of any statistic ``θ`` (a vector) is ``(K−1)/K Σ_i (θ_(i) − θ̄)(θ_(i) − θ̄)ᵀ``.
:func:`simultaneous_multiplier` turns it into a band that covers the whole vector at once: the
quantile of ``max_k |e_k| / sd_k`` over draws ``e`` from a multivariate t with that covariance and
``K − 1`` degrees of freedom (seeded: the same data give the same band).
"""

from __future__ import annotations

import functools

from dataclasses import dataclass, field

import numpy as np

from servoid.core.correlation import Correlations
from servoid.core.sliding import WindowSums

#: Draws of the simultaneous-band simulation (seeded).
SIMULATION_DRAWS = 2000
#: Values of one slice of :func:`simultaneous_multiplier`'s draws (256 KiB).
DRAW_SLICE_VALUES = 32768


def group_blocks(samples: list[tuple[int, int]], min_samples: int, max_groups: int) -> tuple[frozenset[int], ...]:
    """Consecutive blocks ``[(block, samples), …]`` merged greedily into groups of ``>= min_samples``
    samples (a short remainder joins the last group), then coarsened to at most ``max_groups``."""
    total = sum(n for _, n in samples)
    target = max(min_samples, -(-total // max(max_groups, 1)))
    groups: list[list[int]] = []
    count = 0
    for block, n in samples:
        if not groups or count >= target:
            groups.append([])
            count = 0
        groups[-1].append(block)
        count += n
    if len(groups) > 1 and count < target:
        groups[-2].extend(groups.pop())
    return tuple(frozenset(g) for g in groups)


@dataclass(frozen=True, slots=True, eq=False)
class Resampling:
    """The groups of one window and the correlations of its replicates and folds (cached)."""

    window: WindowSums
    groups: tuple[frozenset[int], ...]
    folds: int
    full: Correlations
    replicate_lags: tuple[int, int] | None = None  # the lags replicates are made at (default: the window's)
    _cache: dict = field(default_factory=dict, repr=False)

    @classmethod
    def of(cls, window: WindowSums, groups: tuple[frozenset[int], ...], folds: int,
           replicate_lags: tuple[int, int] | None = None) -> "Resampling":
        full = window.correlations()
        return cls(window, groups, max(2, min(folds, len(groups))), full, replicate_lags)

    @property
    def size(self) -> int:
        return len(self.groups)

    def replicate(self, i: int) -> Correlations | None:
        """The window without group ``i``, at :attr:`replicate_lags` (all replicates are made at the first call, in
        one stacked pass)."""
        if "replicates" not in self._cache:
            window = self.window if self.replicate_lags is None else self.window.restricted(*self.replicate_lags)
            self._cache["replicates"] = window.correlations_of([(None, g) for g in self.groups])
        return self._cache["replicates"][i]

    def fold(self, k: int) -> tuple[Correlations | None, Correlations | None]:
        """``(training, held-out)`` correlations of fold ``k`` (a run of adjacent groups held out; all folds are
        made at the first call)."""
        if "folds" not in self._cache:
            held = [frozenset().union(*(self.groups[g] for g in self.fold_groups(f))) for f in range(self.folds)]
            both = self.window.correlations_of([s for h in held for s in ((None, h), (h, None))])
            self._cache["folds"] = list(zip(both[::2], both[1::2]))
        return self._cache["folds"][k]

    def fold_groups(self, k: int) -> range:
        edges = np.linspace(0, self.size, self.folds + 1).round().astype(int)
        return range(edges[k], edges[k + 1])


def jackknife(replicates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(deviations (K, …), standard deviation (…))`` of delete-one replicates ``(K, …)``."""
    k = len(replicates)
    dev = replicates - replicates.mean(axis=0)
    return dev, np.sqrt((k - 1) / k * np.sum(dev * dev, axis=0))


@functools.lru_cache(maxsize=64)
def _draw_weights(k: int, seed: int) -> np.ndarray:
    """``(SIMULATION_DRAWS, k)`` Student-scaled normal weights of :func:`simultaneous_multiplier`: the same
    for every call with ``k`` replicates (seeded), so drawn once."""
    rng = np.random.default_rng(seed)
    weights = rng.standard_normal((SIMULATION_DRAWS, k)) * np.sqrt((k - 1) / k)
    scale = np.sqrt((k - 1) / rng.chisquare(k - 1, size=(SIMULATION_DRAWS, 1)))
    out = weights * scale
    out.setflags(write=False)
    return out


def simultaneous_multiplier(deviations: np.ndarray, level: float, *, seed: int = 20181) -> float:
    """Multiplier ``c`` such that ``|θ − θ̂| <= c·sd`` holds for all components at once with probability
    ``level`` (module docstring). ``deviations (K, M)`` are jackknife deviations."""
    k, m = deviations.shape
    sd = np.sqrt((k - 1) / k * np.sum(deviations * deviations, axis=0))
    keep = sd > 0
    if k < 3 or not keep.any():
        return float("inf")
    z = deviations[:, keep] / sd[keep]
    weights = _draw_weights(k, seed)
    worst = np.empty(len(weights))
    # In slices of draws that stay in cache: the whole (draws, M) product is megabytes, and on fresh memory making,
    # taking the absolute value of and reducing it cost up to 3x the product itself (docs/resources.md, "The model's
    # JSON and the band's multiplier"). The same numbers: each draw's row is the same dot products.
    step = max(1, DRAW_SLICE_VALUES // z.shape[1])
    for lo in range(0, len(weights), step):
        draws = weights[lo:lo + step] @ z
        np.max(np.abs(draws, out=draws), axis=1, out=worst[lo:lo + step])
    return float(np.quantile(worst, level))
