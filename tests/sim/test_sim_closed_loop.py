"""The simulated plants and the closed-loop simulator: stability, reproducibility, loop equations."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from servoid.core import Model
from servoid.core.lti import simulate
from servoid.sim import PLANTS, Controller, plant, simulate_closed_loop
from servoid.sim.plants.closed_loop import closed_loop_matrices

NAMES = sorted(PLANTS)


def controller_model(spec) -> Model:
    k = spec.controller
    return Model(k.a, k.b, k.c, k.d, spec.ts)


@pytest.mark.parametrize("name", NAMES)
def test_every_registered_loop_is_stable(name):
    spec = plant(name)
    a, b, c, d = closed_loop_matrices(spec)
    n = spec.truth.order + spec.controller.a.shape[0]
    assert a.shape == (n, n)
    assert b.shape[1] == 2 * (spec.truth.n_u + spec.truth.n_y)  # inputs r1, r2, v, eta_u
    assert np.max(np.abs(np.linalg.eigvals(a))) < 1


@pytest.mark.parametrize("name", NAMES)
def test_every_registered_loop_simulates_stationary_data(name):
    """Finite data of the right shapes whose spread does not drift between the two halves."""
    spec = plant(name)
    sig = simulate_closed_loop(spec, 20_000, np.random.default_rng(0)).signals
    n_r = {"r1": spec.truth.n_y, "r2": spec.truth.n_u, "both": spec.truth.n_y + spec.truth.n_u}[spec.excite]
    assert sig.r.shape == (20_000, n_r)
    assert sig.u.shape == (20_000, spec.truth.n_u) and sig.y.shape == (20_000, spec.truth.n_y)
    assert sig.ts == spec.ts
    for x in (sig.u, sig.y):
        assert np.all(np.isfinite(x))
        ratio = x[10_000:].std(axis=0) / x[:10_000].std(axis=0)
        assert np.all((ratio > 0.75) & (ratio < 1.33)), ratio


@pytest.mark.parametrize("excite", ["r1", "r2", "both"])
@pytest.mark.parametrize("name", NAMES)
def test_simulated_data_satisfy_the_loop_equations(name, excite):
    """``y = P u + v`` and ``u = r2 + C(r1 − y) + η_u`` hold sample by sample.

    Re-simulated with the state-space recursion of ``lti.simulate`` from zero state. Measured
    worst mismatch 1e-8 relative to the signal's std (mimo2x2), 2e-9 (quad-roll-rate); asserted 1e-7.
    """
    spec = plant(name)
    d = simulate_closed_loop(spec, 4_000, np.random.default_rng(1), excite=excite)
    s = d.signals
    y_model = simulate(spec.truth, s.u) + d.output_noise
    u_model = d.r2 + simulate(controller_model(spec), d.r1 - s.y) + d.input_noise
    assert np.max(np.abs(y_model - s.y) / s.y.std(axis=0)) < 1e-7
    assert np.max(np.abs(u_model - s.u) / s.u.std(axis=0)) < 1e-7
    # The identifier sees the excitation where it entered.
    want_r = {"r1": d.r1, "r2": d.r2, "both": np.hstack([d.r1, d.r2])}[excite]
    np.testing.assert_array_equal(s.r, want_r)
    if excite == "r1":
        assert not np.any(d.r2)
    if excite == "r2":
        assert not np.any(d.r1)


@pytest.mark.parametrize("name", NAMES)
def test_same_seed_same_data_different_seed_different_data(name):
    spec = plant(name)
    a = simulate_closed_loop(spec, 3_000, np.random.default_rng(7)).signals
    b = simulate_closed_loop(spec, 3_000, np.random.default_rng(7)).signals
    c = simulate_closed_loop(spec, 3_000, np.random.default_rng(8)).signals
    for x, y in ((a.r, b.r), (a.u, b.u), (a.y, b.y)):
        np.testing.assert_array_equal(x, y)
    for x, y in ((a.r, c.r), (a.u, c.u), (a.y, c.y)):
        assert not np.allclose(x, y)
        # Independent realisations: nearly uncorrelated, not a shifted or scaled copy.
        assert abs(np.corrcoef(x[:, 0], y[:, 0])[0, 1]) < 0.2


def test_explicit_excitation_is_used():
    spec = plant("servo")
    r = np.sin(np.arange(2_000) * 0.05)[:, None]
    d = simulate_closed_loop(spec, 2_000, np.random.default_rng(0), excitation=r)
    np.testing.assert_array_equal(d.signals.r, r)
    np.testing.assert_array_equal(d.r1, r)


def test_noise_levels_follow_the_spec():
    """v = std·white/(1 − p z⁻¹): variance std²/(1 − p²) = 1.316 for 0.5 / 0.9; η_u std 0.1."""
    spec = plant("servo")
    d = simulate_closed_loop(spec, 200_000, np.random.default_rng(0))
    assert d.output_noise.var() == pytest.approx(0.25 / (1 - 0.81), rel=0.05)
    lag1 = np.corrcoef(d.output_noise[1:, 0], d.output_noise[:-1, 0])[0, 1]
    assert lag1 == pytest.approx(0.9, abs=0.01)
    assert d.input_noise.std() == pytest.approx(0.1, rel=0.01)


def test_unstable_loop_is_refused():
    spec = dataclasses.replace(plant("servo"), controller=Controller.pi(-3.0, 0.0))
    with pytest.raises(ValueError, match="unstable"):
        simulate_closed_loop(spec, 100, np.random.default_rng(0))


def test_unknown_plant_name():
    with pytest.raises(KeyError, match="unknown plant 'nope'"):
        plant("nope")


def test_servo_benchmark_is_the_documented_plant():
    """The servo of docs/method.md §9: ωn = 2π·8, ζ = 0.3, ZOH at 5 ms, unit DC gain; PI 0.8 / 0.05."""
    spec = plant("servo")
    assert spec.ts == 0.005
    s = np.log(spec.truth.poles()) / spec.ts
    np.testing.assert_allclose(np.abs(s), 2 * np.pi * 8, rtol=1e-12)
    np.testing.assert_allclose(-s.real / np.abs(s), 0.3, rtol=1e-12)
    np.testing.assert_allclose(spec.truth.frequency_response([0.0]), [[[1.0]]], rtol=1e-12)
    k = controller_model(spec)
    # u(k) = kp e(k) + ki Σ_{i≤k} e(i): step response kp + ki·(k+1).
    step = simulate(k, np.ones((5, 1)))[:, 0]
    np.testing.assert_allclose(step, 0.8 + 0.05 * np.arange(1, 6), rtol=1e-12)
