"""The simultaneous band's multiplier (core/resample.py): the quantile of the largest studentised deviation over
seeded multivariate-t draws, computed in slices of draws that stay in cache."""

import numpy as np
import pytest

from servoid.core.resample import DRAW_SLICE_VALUES, SIMULATION_DRAWS, _draw_weights, simultaneous_multiplier


def _whole(deviations: np.ndarray, level: float) -> float:
    """The definition at once: every draw against every component in one product."""
    k = len(deviations)
    sd = np.sqrt((k - 1) / k * np.sum(deviations * deviations, axis=0))
    keep = sd > 0
    draws = _draw_weights(k, 20181) @ (deviations[:, keep] / sd[keep])
    return float(np.quantile(np.max(np.abs(draws), axis=1), level))


@pytest.mark.parametrize("k, m", [(20, 8), (20, 120), (17, 2 * DRAW_SLICE_VALUES // SIMULATION_DRAWS + 3), (5, 900)])
def test_the_sliced_multiplier_is_the_whole_product_s(k, m):
    rng = np.random.default_rng(k * 1000 + m)
    dev = rng.standard_normal((k, m)) * rng.exponential(1.0, m)
    dev -= dev.mean(axis=0)
    dev[:, ::7] = 0.0  # components without spread are left out
    for level in (0.95, 0.999):
        assert simultaneous_multiplier(dev, level) == _whole(dev, level)


def test_the_multiplier_covers_one_gaussian_component_at_its_level():
    """With one component the band is the Student-t quantile (K - 1 degrees of freedom), to the draws' error."""
    rng = np.random.default_rng(3)
    dev = rng.standard_normal((20, 1))
    dev -= dev.mean(axis=0)
    assert simultaneous_multiplier(dev, 0.95) == pytest.approx(2.093, abs=0.12)  # t(19), two-sided 95 %
    assert simultaneous_multiplier(np.zeros((20, 3)), 0.95) == float("inf")
