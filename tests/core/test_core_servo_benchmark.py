"""Closed-loop consistency on the servo benchmark of docs/method.md (the issue's headline acceptance test).

Every dataset (8 seeds x N in {5e3, 2e4, 8e4}) is simulated once per module and every model is
identified once; the tests below only read the shared results.

The plain fit (``trust=None``) at the benchmark structure of docs/method.md (order 2, horizon f = 10): the
consistency of the method itself, seeds 0..7. Measured:

=========  ====================  ==========================
N          corr median FR error  moesp median (min .. max)
=========  ====================  ==========================
5 000      0.204                 1.22 (1.18 .. 1.25)
20 000     0.132                 1.21 (1.20 .. 1.24)
80 000     0.071                 1.22 (1.21 .. 1.22)
=========  ====================  ==========================

(docs/method.md §9: 0.21 / 0.13 / 0.06; SIPPY MOESP ~1.1.)
"""

from __future__ import annotations

import numpy as np
import pytest

from servoid.core import frequency_response_error, identify, pole_summary
from servoid.core.identify import correlation_fit
from servoid.sim import plant, simulate_closed_loop

SEEDS = range(8)
SIZES = (5_000, 20_000, 80_000)


@pytest.fixture(scope="module")
def spec():
    return plant("servo")


@pytest.fixture(scope="module")
def data(spec):
    """``{N: [Signals per seed]}``, each simulated once with ``default_rng(seed)``."""
    return {n: [simulate_closed_loop(spec, n, np.random.default_rng(s)).signals for s in SEEDS] for n in SIZES}


@pytest.fixture(scope="module")
def corr_models(data):
    return {n: [identify(sig, order=2, horizon=10, trust=None) for sig in sigs] for n, sigs in data.items()}


@pytest.fixture(scope="module")
def moesp_models(data):
    """PO-MOESP on the very same data (~2 s for all 24 records)."""
    return {n: [identify(sig, order=2, method="moesp") for sig in sigs] for n, sigs in data.items()}


def _errors(models, truth):
    return {n: np.array([frequency_response_error(m, truth) for m in ms]) for n, ms in models.items()}


def test_correlation_method_is_consistent_in_closed_loop(corr_models, spec):
    """Median FR error over 8 seeds falls with N and is <= 0.08 at N = 8e4.

    Measured medians 0.204 -> 0.132 -> 0.071 (ratio 5e3/8e4 = 2.9; 1/sqrt(N) would give 4).
    """
    assert all(m.ok for ms in corr_models.values() for m in ms)
    err = _errors(corr_models, spec.truth)
    med = [float(np.median(err[n])) for n in SIZES]
    assert med[0] > med[1] > med[2], med
    assert med[2] <= 0.08, med
    # The decrease is substantial, not rounding: at least a factor 2 over a 16x longer record.
    assert med[0] / med[2] >= 2.0, med


def test_open_loop_moesp_stays_biased_on_the_same_data(moesp_models, corr_models, spec):
    """MOESP on raw closed-loop data: error > 0.5 for every seed and N, and not falling.

    Measured medians 1.22 / 1.21 / 1.22 (every single fit in 1.18 .. 1.25): the bias does not
    shrink with N, while the correlation method on the same records reaches 0.07.
    """
    err = _errors(moesp_models, spec.truth)
    for n in SIZES:
        assert np.all(err[n] > 0.5), (n, err[n])
    med = {n: float(np.median(err[n])) for n in SIZES}
    assert med[80_000] >= 0.8 * med[5_000], med  # not decreasing by more than 20 %
    corr = _errors(corr_models, spec.truth)
    assert np.all(corr[80_000] < err[80_000] / 4), (corr[80_000], err[80_000])


def test_estimated_d_on_a_strictly_proper_plant_stays_near_zero(data, spec):
    """``estimate_d=True`` on the (strictly proper) servo: |D| small, FR error as with D = 0.

    Measured at N = 8e4: D in -0.0065 .. 0.0092, median FR error 0.075 (vs 0.071 with D = 0).
    """
    models = [identify(sig, order=2, estimate_d=True) for sig in data[80_000]]
    d = np.array([m.d[0, 0] for m in models])
    assert np.all(np.abs(d) <= 0.03), d
    err = np.array([frequency_response_error(m, spec.truth) for m in models])
    assert np.median(err) <= 0.10, err


def test_correlation_fit_on_held_out_data(data, spec):
    """Correlation fit (docs/method.md §6) on the second half of each N = 8e4 record.

    Identified (plain fit, f = 10) on the first half (4e4 samples). Measured: corr model median 88.4 % (min 82.5 %),
    the *true* model scores 87.9 % median on the same held-out halves (the held-out correlations
    are themselves noisy), so the identified model is as good as the truth (median gap 0.9
    points, worst seed 5.3 points below); the MOESP model scores median -8.8 % (all <= -5.5 %).
    """
    fits, truth_fits, moesp_fits = [], [], []
    for sig in data[80_000]:
        est, val = sig.split(0.5)
        model = identify(est, order=2, horizon=10, trust=None)
        fits.append(correlation_fit(model, val))
        truth = spec.truth.with_(info={"tau0": model.info["tau0"], "tau1": model.info["tau1"]})
        truth_fits.append(correlation_fit(truth, val))
        moesp_fits.append(correlation_fit(identify(est, order=2, method="moesp"), val))
    fits, truth_fits = np.array(fits), np.array(truth_fits)
    assert np.median(fits) >= 85.0, fits
    assert np.all(fits >= 78.0), fits
    assert np.median(truth_fits - fits) <= 3.0, truth_fits - fits
    assert np.all(np.array(moesp_fits) <= 20.0), moesp_fits
    assert np.median(fits) - np.median(moesp_fits) >= 50.0


def test_identified_servo_pole_summary(corr_models):
    """The report's pole summary of the N = 8e4 models: 8 Hz / 0.3 recovered.

    Measured: natural frequency 7.83 .. 8.29 Hz (median 8.00), damping 0.265 .. 0.319 (median 0.293).
    """
    summaries = [pole_summary(m) for m in corr_models[80_000]]
    assert all(len(s) == 1 for s in summaries)  # one complex pair
    wn = np.array([s[0].natural_frequency_hz for s in summaries])
    zeta = np.array([s[0].damping for s in summaries])
    assert abs(np.median(wn) - 8.0) <= 0.15 and np.all(np.abs(wn - 8.0) <= 0.5), wn
    assert abs(np.median(zeta) - 0.3) <= 0.02 and np.all(np.abs(zeta - 0.3) <= 0.06), zeta
