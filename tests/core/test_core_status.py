"""Weak data give a status, never an exception; malformed input raises ``DataShapeError``.

The plain fit (``trust=None``) keeps its own checks; the trusted default judges more (its failure
classes: tests/core/test_trust.py). Excitation statistic measured on the servo benchmark (20 seeds
per N, window [-10, 39]): ``max|ρ_ur|·√N / 6`` (>= 1 means "r reaches u") is >= 1.51 on real
closed-loop data already at N = 300 (>= 7 at N = 5e3), and <= 0.65 for u, y independent of r at
every N from 300 to 8e4.
"""

from __future__ import annotations

import numpy as np
import pytest

from servoid.core import (CorrelationAccumulator, DataShapeError, Model, Signals, frequency_response_error, identify,
                          identify_correlations)
from servoid.core.subspace import MIN_SAMPLES_PER_LAG, CorrConfig
from servoid.sim import plant, simulate_closed_loop

def servo_signals(n: int, seed: int) -> Signals:
    return simulate_closed_loop(plant("servo"), n, np.random.default_rng(seed)).signals


@pytest.mark.parametrize("n_u, n_y", [(1, 1), (2, 2), (1, 3)])
def test_failed_model_keeps_channel_counts(n_u, n_y):
    """Regression: ``Model.failed`` used to lose n_u/n_y (empty matrices reshaped to (0, 0))."""
    m = Model.failed("insufficient_data", "too short", ts=0.01, n_u=n_u, n_y=n_y, method="corr")
    assert (m.order, m.n_u, m.n_y, m.ok) == (0, n_u, n_y, False)
    assert m.message == "too short"
    back = Model.from_json(m.to_json())
    assert (back.status, back.message, back.n_u, back.n_y) == ("insufficient_data", "too short", n_u, n_y)


# --- statuses ------------------------------------------------------------------------------------

@pytest.mark.parametrize("level", [0.0, 2.5])
def test_constant_r_is_insufficient_excitation(level):
    sig = servo_signals(5_000, 0)
    m = identify(Signals(r=np.full_like(sig.r, level), u=sig.u, y=sig.y, ts=sig.ts), order=2)
    assert m.status == "insufficient_excitation"
    assert "r[0] is constant" in m.message
    assert m.order == 0 and not m.ok


def test_constant_u_is_insufficient_excitation():
    sig = servo_signals(5_000, 0)
    m = identify(Signals(r=sig.r, u=np.ones_like(sig.u), y=sig.y, ts=sig.ts), order=2)
    assert m.status == "insufficient_excitation"
    assert "u[0] is constant" in m.message


@pytest.mark.parametrize("n", [300, 2_000])
def test_plain_fit_has_no_false_excitation_alarm(n):
    """8 seeds: the excitation statistic passes real closed-loop data (>= 1.51 at N = 300)."""
    for seed in range(8):
        m = identify(servo_signals(n, seed), order=2, trust=None)
        assert m.status == "ok", (n, seed, m.message)


def test_trusted_default_is_ok_on_a_well_excited_record():
    """A gate that refuses everything is as useless as one that refuses nothing: 80 000 samples of the
    servo benchmark are ``ok`` on 7 of 8 seeds (seed 2: the held-out data cannot tell order 2 from
    order 7, the band spans both, ±9.6 dB: ``uncertain``, honestly), each ok model within 0.21 of
    the truth."""
    statuses = []
    for seed in range(8):
        m = identify(servo_signals(80_000, seed))
        statuses.append(m.status)
        if m.ok:
            assert frequency_response_error(m, plant("servo").truth) < 0.25, seed
    assert statuses.count("ok") >= 7, statuses


@pytest.mark.parametrize("n", [200, 300])
def test_a_few_hundred_samples_are_never_ok(n):
    """Corrected: 200-300 samples of a servo were ``ok`` (FR error up to 3); too few to judge now."""
    for seed in range(4):
        m = identify(servo_signals(n, seed), order=2)
        assert m.status == "insufficient_data", (n, seed, m.status)
        assert "too few to judge" in m.message


@pytest.mark.parametrize("n", [300, 2_000, 20_000])
def test_r_not_reaching_u_is_insufficient_excitation(n):
    """8 seeds: r from an unrelated run (u, y independent of r) is never accepted as ``ok``
    (statistic <= 0.65 where 1 is the threshold)."""
    for seed in range(8):
        sig = servo_signals(n, seed)
        unrelated = servo_signals(n, 1000 + seed).r
        m = identify(Signals(r=unrelated, u=sig.u, y=sig.y, ts=sig.ts), order=2)
        assert m.status == "insufficient_excitation", (n, seed, m.status)
        assert "r does not reach u" in m.message


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_y_mapped_to_the_same_signal_as_u_is_never_ok(seed):
    """A mis-mapped sensor (y = u, or a static gain of it): no dynamics are left once the input's
    part is projected out; this was ``ok`` with an order-1 model (and, on r = u = y, a traceback
    from a singular least squares)."""
    sig = servo_signals(20_000, seed)
    for y in (sig.u, 2.5 * sig.u):
        m = identify(Signals(r=sig.r, u=sig.u, y=y, ts=sig.ts))
        assert m.status == "ill_conditioned" and "no dynamics" in m.message, (seed, m.status, m.message)
    square = np.sign(np.sin(np.arange(2000) * 0.015))[:, None]
    m = identify(Signals(r=square, u=square, y=square, ts=0.005))
    assert not m.ok


@pytest.mark.parametrize("horizon", [10, 15])
def test_plain_fit_too_few_samples_boundary(horizon):
    """Plain fit: ``MIN_SAMPLES_PER_LAG`` x window length is where it refuses to compute at all (200
    samples for f = 10); exactly the limit computes a model, one sample less does not."""
    tau0, tau1 = CorrConfig(horizon=horizon).lag_window(1, 1, 1)
    needed = MIN_SAMPLES_PER_LAG * (tau1 - tau0 + 1)
    assert horizon != 10 or needed == 200
    assert identify(servo_signals(needed, 0), order=2, horizon=horizon, trust=None).order == 2
    m = identify(servo_signals(needed - 1, 0), order=2, horizon=horizon, trust=None)
    assert m.status == "insufficient_data"
    assert f"need at least {needed}" in m.message


def test_short_effective_memory_is_insufficient_data():
    """5 000 samples through an accumulator with λ = 0.99 weigh only ~100 samples (< 200)."""
    sig = servo_signals(5_000, 0)
    config = CorrConfig(order=2)
    tau0, tau1 = config.lag_window(1, 1, 1)
    acc = CorrelationAccumulator(tau0, tau1, n_r=1, n_u=1, n_y=1, ts=sig.ts, forgetting=0.99)
    acc.push(sig.r, sig.u, sig.y)
    m = identify_correlations(acc.correlations(), config)
    assert m.status == "insufficient_data"
    # Without forgetting the same record is fine.
    acc = CorrelationAccumulator(tau0, tau1, n_r=1, n_u=1, n_y=1, ts=sig.ts)
    acc.push(sig.r, sig.u, sig.y)
    assert identify_correlations(acc.correlations(), config).ok


def test_moesp_too_few_samples_is_insufficient_data():
    m = identify(servo_signals(50, 0), order=2, method="moesp")
    assert m.status == "insufficient_data"


# --- malformed input -----------------------------------------------------------------------------

def _with(values, index, bad):
    out = np.array(values, dtype=float, copy=True)
    out[index] = bad
    return out


@pytest.fixture(scope="module")
def good():
    return servo_signals(1_000, 0)


@pytest.mark.parametrize("channel, bad, match", [
    ("r", np.nan, r"r: 1 non-finite value\(s\), first at sample 7 channel 0"),
    ("u", np.inf, r"u: 1 non-finite value\(s\), first at sample 7 channel 0"),
    ("y", -np.inf, r"y: 1 non-finite value\(s\), first at sample 7 channel 0"),
])
def test_non_finite_samples_raise(good, channel, bad, match):
    arrays = {"r": good.r, "u": good.u, "y": good.y}
    arrays[channel] = _with(arrays[channel], 7, bad)
    with pytest.raises(DataShapeError, match=match):
        Signals(**arrays, ts=good.ts)


def test_mismatched_lengths_raise(good):
    with pytest.raises(DataShapeError, match="same number of samples, got 1000, 999, 1000"):
        Signals(r=good.r, u=good.u[:-1], y=good.y, ts=good.ts)


@pytest.mark.parametrize("values", [["a", "b", "c"], [1 + 2j, 0j, 1j], [{}, {}, {}]])
def test_non_numeric_raises(values):
    with pytest.raises(DataShapeError, match="r: not numeric"):
        Signals(r=values, u=[1.0, 2.0, 3.0], y=[1.0, 2.0, 3.0], ts=0.01)


@pytest.mark.parametrize("shape, match", [((3, 1, 1), "expected shape"), ((3, 0), "has no channels")])
def test_bad_array_shape_raises(shape, match):
    with pytest.raises(DataShapeError, match=match):
        Signals(r=np.zeros(shape), u=np.zeros((3, 1)), y=np.zeros((3, 1)), ts=0.01)


@pytest.mark.parametrize("ts", [0.0, -0.005, np.nan, np.inf])
def test_bad_ts_raises(good, ts):
    with pytest.raises(DataShapeError, match="ts must be a positive number of seconds"):
        Signals(r=good.r, u=good.u, y=good.y, ts=ts)


@pytest.mark.parametrize("ts", ["fast", None, [0.005]])
def test_non_numeric_ts_raises_data_shape_error(ts):
    with pytest.raises(DataShapeError, match="ts must be a positive number of seconds"):
        Signals(r=[1.0, 2.0], u=[1.0, 2.0], y=[1.0, 2.0], ts=ts)


def test_bad_segments_raise(good):
    with pytest.raises(DataShapeError, match="segments must have 1000 entries, got 999"):
        Signals(r=good.r, u=good.u, y=good.y, ts=good.ts, segments=np.zeros(999))


@pytest.mark.parametrize("tau0", [0, 3, -1, -8])
def test_lag_window_must_start_at_a_negative_lag(good, tau0):
    with pytest.raises(DataShapeError, match=r"tau0 must be <= -\(horizon-1\) = -9"):
        identify(good, order=2, horizon=10, tau0=tau0, trust=None)


def test_lag_window_boundary_is_accepted(good):
    assert identify(good, order=2, horizon=10, tau0=-9, trust=None).ok
    assert identify(good, order=2, horizon=10, tau0=-14, trust=None).ok


def test_plain_fit_options_are_refused_with_the_trusted_default(good):
    with pytest.raises(DataShapeError, match="plain fit"):
        identify(good, order=2, horizon=10, tau0=-12)


@pytest.mark.parametrize("order, match", [(10, r"order \(10\) must be smaller than horizon \(10\)"),
                                          (12, "must be smaller than horizon"),
                                          (0, "order must be a positive integer or 'auto'"),
                                          ("three", "order must be a positive integer or 'auto'")])
def test_bad_order_raises(good, order, match):
    with pytest.raises(DataShapeError, match=match):
        identify(good, order=order, horizon=10)


@pytest.mark.parametrize("kwargs, match", [({"horizon": 1}, "horizon must be an integer >= 2"),
                                           ({"columns": 0, "trust": None}, "columns must be a positive integer"),
                                           ({"columns": 5, "trust": None}, "columns j=5 too few"),
                                           ({"method": "n4sid"}, "unknown method 'n4sid'")])
def test_bad_options_raise(good, kwargs, match):
    with pytest.raises(DataShapeError, match=match):
        identify(good, **{"order": 1, **kwargs})


def test_not_signals_raises(good):
    with pytest.raises(DataShapeError, match="must be a servoid.core.Signals"):
        identify((good.r, good.u, good.y), order=2)


def test_data_shape_error_is_a_value_error():
    assert issubclass(DataShapeError, ValueError)
