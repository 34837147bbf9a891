"""Flight-stack plants: stable loops, true models in the model schema, the paper's motor, excitation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from servoid.core import Model, Signals, identify
from servoid.core.lti import frequency_response_error
from servoid.sim import FLIGHT_PLANTS, PLANTS, ExcitationSpec, flight_plant, plant
from servoid.sim.plants.closed_loop import closed_loop_matrices
from servoid.sim.plants.flight import induction_motor_matrices


@pytest.mark.parametrize("name", sorted(FLIGHT_PLANTS))
def test_flight_plant_loop_is_stable_and_truth_round_trips_through_json(name):
    fp = flight_plant(name)
    a, *_ = closed_loop_matrices(fp.spec)
    assert np.abs(np.linalg.eigvals(a)).max() < 1
    back = Model.from_json(fp.spec.truth.to_json(actuator=fp.actuator))
    np.testing.assert_array_equal(back.a, fp.spec.truth.a)
    np.testing.assert_array_equal(back.b, fp.spec.truth.b)
    assert back.ts == fp.ts and back.method == "truth"
    assert fp.profile in ("rate", "named", "array")


@pytest.mark.parametrize("name", sorted(FLIGHT_PLANTS))
def test_flight_plants_join_the_batch_registry(name):
    assert name in PLANTS
    assert plant(name).truth.order == flight_plant(name).spec.truth.order


def test_benchmark_plants_are_wrapped_for_the_emulator():
    servo, pair = flight_plant("servo"), flight_plant("mimo2x2")
    assert (servo.profile, pair.profile) == ("named", "array")
    assert not servo.nonlinear


def test_unknown_plant_lists_the_known_ones():
    with pytest.raises(KeyError, match="quad-roll-rate"):
        flight_plant("no-such-plant")


def test_quad_roll_rate_integrates_behind_the_motor_lag():
    fp = flight_plant("quad-roll-rate")
    poles = np.sort(fp.spec.truth.poles().real)
    np.testing.assert_allclose(poles, [np.exp(-fp.ts / 0.025), 1.0], atol=1e-12)
    # Rate per unit torque command grows as K/s at low frequency: K = 150 rad/s² per unit.
    g = fp.spec.truth.frequency_response([0.1])[0, 0, 0]
    assert abs(g) * 2 * np.pi * 0.1 == pytest.approx(150.0, rel=0.01)


def test_quad_roll_rate_identifies_from_its_default_excitation():
    fp = flight_plant("quad-roll-rate")
    block = fp.loop(np.random.default_rng(0)).take(15000)
    model = identify(Signals(r=block.r, u=block.u, y=block.y, ts=fp.ts), order=2)
    assert frequency_response_error(model, fp.spec.truth) < 0.1


def test_esc_rpm_has_its_static_gain_and_time_constant():
    fp = flight_plant("esc-rpm")
    (pole,) = fp.spec.truth.poles().real
    assert pole == pytest.approx(np.exp(-fp.ts / 0.05))
    dc = fp.spec.truth.frequency_response([1e-6])[0, 0, 0].real
    assert dc == pytest.approx(20000.0, rel=1e-6)
    assert fp.u_offset[0] * 20000.0 == pytest.approx(fp.y_offset[0])


def test_rate_limited_servo_is_nonlinear_with_a_linearised_truth():
    fp = flight_plant("servo-ratelimited")
    assert fp.nonlinear and "nonlinear" in fp.spec.description
    quiet = dataclasses.replace(fp, spec=dataclasses.replace(fp.spec, output_noise_std=0.0, input_noise_std=0.0))
    linear = dataclasses.replace(quiet, stepper=None)

    def run(p, excitation, n):
        return p.loop(np.random.default_rng(1), excitation).take(n)

    small = ExcitationSpec("noise", amplitude=1e-3)  # far inside travel and slew limits
    np.testing.assert_array_equal(run(quiet, small, 2000).y, run(linear, small, 2000).y)
    big = ExcitationSpec("square", amplitude=2.0, period_s=1.0)
    limited, free = run(quiet, big, 400).y, run(linear, big, 400).y
    assert np.abs(limited).max() < 0.6 * 1.3 < np.abs(free).max()  # travel ±0.6 rad, plus overshoot


def test_induction_motor_matches_the_papers_equation_36_and_37():
    a, b, c = induction_motor_matrices()
    # Real form: the complex entry a+jb of A[i, j] is the block [[a, -b], [b, a]].
    assert a[0, 0] == pytest.approx(-200.32, abs=0.01)
    assert (a[0, 2], a[1, 2]) == pytest.approx((247.02, -3656.16), abs=0.02)  # paper rounds 3656.17
    assert a[2, 0] == pytest.approx(5.73, abs=0.01)
    assert (a[2, 2], a[3, 2]) == pytest.approx((-21.23, 314.16), abs=0.01)
    assert np.linalg.cond(a) == pytest.approx(322.47, abs=0.01)
    np.testing.assert_allclose(b[:2], np.eye(2) / (0.31 * (1 - 0.27**2 / 0.31**2)))
    np.testing.assert_array_equal(c, np.hstack([np.eye(2), np.zeros((2, 2))]))
    assert np.all(np.linalg.eigvals(a).real < 0)
    truth = flight_plant("induction-motor").spec.truth
    assert (truth.n_u, truth.n_y, truth.order, truth.ts) == (2, 2, 4, 1e-4)


@pytest.mark.parametrize("kind", ["chirp", "square", "noise", "prbs"])
def test_excitation_sources_stream_with_the_stated_amplitude(kind):
    spec = ExcitationSpec(kind, amplitude=0.7, period_s=2.0)
    src = spec.source(np.random.default_rng(0), 0.004, 2)
    x = np.concatenate([src.take(n) for n in (1, 499, 1000)])
    assert x.shape == (1500, 2) and src.channels == 2
    if kind == "noise":
        assert np.std(x) == pytest.approx(0.7 * 0.9, rel=0.2)  # 0.8·Nyquist low-pass keeps ~80 % power
    else:
        assert np.abs(x).max() <= 0.7 + 1e-12
        np.testing.assert_allclose(x[:500], x[500:1000])  # one period = 2 s = 500 samples
        assert not np.allclose(x[:, 0], x[:, 1])  # channels differ (staggered or independent)


def test_excitation_spec_validates():
    with pytest.raises(ValueError, match="one of"):
        ExcitationSpec("sine")
    with pytest.raises(ValueError, match="positive"):
        ExcitationSpec("noise", amplitude=0.0)
