"""Physical templates on a judged window, through ``identify(..., template=...)`` (docs/physical.md).

Closed loops whose plant is a template sampled exactly (``template_model``), under a PI controller, seeded.
Measured on this code (benchmarks/bench_physical.py runs the same kind of loops over many seeds):

* rate axis (integrator-lag 20 /s, τ 40 ms, delay 1.5 samples = 6 ms, 250 Hz, N = 3e4): seeds 0..5 all
  ``ok``, every interval holds the truth on every seed, ``auto`` picks integrator-lag on all six; seed 0:
  gain 19.0 [17.3, 20.7], τ 40.4 [28.1, 58.1] ms, delay 6.9 [1.5, 12.2] ms.
* ESC (first-order gain 2, τ 15 ms, delay 0.5 samples = 2 ms, 250 Hz, N = 3e4): seeds 0..5 ``auto`` →
  first-order ``ok``, every interval holding the truth; seed 0: gain 2.00 [1.98, 2.03], τ 15.1 [14.8, 15.4]
  ms, delay 2.02 [1.99, 2.05] ms.
* resonant servo (8 Hz, ζ 0.2, delay 2 samples, 500 Hz) asked for first-order: ``poor_fit`` on seeds 0..2
  (held-out fit 29–30 % against the model's 78–80 %).

About 20 s for the file on 2 cores (each identify with a template 1–4 s; the module fixtures share them).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from servoid.core import Signals, identify
from servoid.core.model import Model
from servoid.core.physical import characteristics, template_model
from servoid.sim.plants.closed_loop import simulate_closed_loop
from servoid.sim.plants.specs import Controller, PlantSpec

N = 30_000
RATE_TS, RATE = 0.004, {"gain": 20.0, "tau": 0.040, "delay": 0.006}
ESC_TS, ESC = 0.004, {"gain": 2.0, "tau": 0.015, "delay": 0.002}
SERVO_TS, SERVO = 0.002, {"gain": 1.0, "wn_hz": 8.0, "zeta": 0.2, "delay": 0.004}


def _loop(name: str, values: dict, ts: float, kp: float, ki: float, **noise) -> PlantSpec:
    return PlantSpec(name, name, template_model(name, values, ts), Controller.pi(kp, ki), **noise)


def rate_spec() -> PlantSpec:
    return _loop("integrator-lag", RATE, RATE_TS, 0.375, 0.375 * RATE_TS, output_noise_std=0.05,
                 output_noise_pole=0.9, input_noise_std=0.01, excitation_std=0.5)


def esc_spec() -> PlantSpec:
    return _loop("first-order", ESC, ESC_TS, 0.25, 0.25 * ESC_TS / ESC["tau"], output_noise_std=0.05,
                 output_noise_pole=0.8, input_noise_std=0.01, excitation_std=1.0)


def servo_spec() -> PlantSpec:
    return _loop("second-order", SERVO, SERVO_TS, 0.6, 0.6 * SERVO_TS * 10, output_noise_std=0.1,
                 output_noise_pole=0.9, input_noise_std=0.01, excitation_std=1.0)


def _signals(spec: PlantSpec, seed: int = 0) -> Signals:
    return simulate_closed_loop(spec, N, np.random.default_rng(seed)).signals


@pytest.fixture(scope="module")
def rate_signals() -> Signals:
    return _signals(rate_spec())


@pytest.fixture(scope="module")
def rate_model(rate_signals) -> Model:
    return identify(rate_signals, template="integrator-lag")


@pytest.fixture(scope="module")
def rate_auto(rate_signals) -> Model:
    return identify(rate_signals, template="auto")


def _contains(estimate, truth: float) -> bool:
    return estimate.lo <= truth <= estimate.hi


def test_rate_axis_intervals_contain_the_truth(rate_model):
    m = rate_model
    assert m.status == "ok"
    p = m.physical
    assert (p.template, p.status, p.reason, p.fixed, p.at_limit) == ("integrator-lag", "ok", "asked for", (), ())
    assert list(p.params) == ["gain", "tau", "delay"]
    assert [e.unit for e in p.params.values()] == ["1/s", "s", "s"]
    for name, truth in RATE.items():
        e = p.params[name]
        assert _contains(e, truth), (name, e)
        assert e.lo < e.value < e.hi, (name, e)  # a real interval, not a point
    # Not vacuous: ok means hi/lo <= 3 and a delay half-width <= 2 samples.
    assert p.params["gain"].hi / p.params["gain"].lo < 1.5
    assert p.params["tau"].hi / p.params["tau"].lo < 3.0
    assert p.params["delay"].plus_minus() <= 2 * RATE_TS
    # The template predicts held-out correlations about as well as the unconstrained model, and lies in its band.
    assert p.holdout_fit_pct > m.fit["holdout_fit_pct"] - 5.0
    assert p.inside_band_pct >= 80.0


def test_rate_axis_bandwidth_is_the_lags():
    """Bandwidth of s·G (the integrator removed), the truth's 3.96 Hz inside the interval on seeds 1..5. On
    seed 0 the model (horizon 45, order 3) carries the integrator as a complex pair 0.9983 ± 0.0063j, which
    is not counted as an integrator: 0 integrators, bandwidth 0.75 [1.5e-6, 3.8e5] Hz (docs/physical.md)."""
    (truth,) = characteristics(rate_spec().truth, [], f_low_hz=1e-9)
    assert truth.integrators == 1 and truth.bandwidth_hz.value == pytest.approx(3.96, abs=0.01)
    for seed in range(1, 6):
        (ch,) = identify(_signals(rate_spec(), seed)).characteristics
        assert ch.integrators == 1 and ch.channel == (0, 0), seed
        assert _contains(ch.bandwidth_hz, truth.bandwidth_hz.value), (seed, ch.bandwidth_hz)


def test_a_known_parameter_is_held_fixed(rate_signals):
    m = identify(rate_signals, template="integrator-lag", fixed_params={"delay": RATE["delay"]})
    p = m.physical
    assert p.fixed == ("delay",)
    d = p.params["delay"]
    assert d.value == d.lo == d.hi == RATE["delay"]
    assert p.status == "ok"
    for name in ("gain", "tau"):
        assert _contains(p.params[name], RATE[name]), (name, p.params[name])


def test_auto_picks_integrator_lag_for_a_rate_axis(rate_auto, rate_model):
    p = rate_auto.physical
    assert (p.template, p.status) == ("integrator-lag", "ok")
    assert [t for t, _ in p.candidates] == ["first-order", "integrator-lag", "second-order"]
    assert p.reason.startswith("auto: integrator-lag")
    # The pick is the same fit as asking for the template by name.
    assert {k: (e.value, e.lo, e.hi) for k, e in p.params.items()} == \
        {k: (e.value, e.lo, e.hi) for k, e in rate_model.physical.params.items()}


def test_auto_picks_first_order_for_an_esc():
    m = identify(_signals(esc_spec()), template="auto")
    p = m.physical
    assert m.status == "ok"
    assert (p.template, p.status) == ("first-order", "ok")
    assert p.params["gain"].value == pytest.approx(ESC["gain"], rel=0.05)
    assert p.params["tau"].value == pytest.approx(ESC["tau"], rel=0.1)
    assert abs(p.params["delay"].value - ESC["delay"]) < 0.5 * ESC_TS


def test_a_resonant_servo_is_not_a_first_order_lag():
    m = identify(_signals(servo_spec()), template="first-order")
    assert m.status == "ok"  # the data are good: the model is usable, the template is not
    p = m.physical
    assert p.template == "first-order" and p.status == "poor_fit"
    assert "not this template" in p.message


def test_physical_and_characteristics_survive_json(rate_model):
    text = rate_model.to_json()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    back = Model.from_dict(json.loads(text))
    p, q = rate_model.physical, back.physical
    assert (q.template, q.status, q.reason, q.message, q.fixed, q.at_limit, q.level) == \
        (p.template, p.status, p.reason, p.message, p.fixed, p.at_limit, p.level)
    assert q.holdout_fit_pct == pytest.approx(p.holdout_fit_pct)
    assert q.inside_band_pct == pytest.approx(p.inside_band_pct)
    assert q.residual == pytest.approx(p.residual)
    assert list(q.params) == list(p.params)
    for name, e in p.params.items():
        f = q.params[name]
        assert (f.value, f.lo, f.hi) == pytest.approx((e.value, e.lo, e.hi)) and (f.unit, f.description) == \
            (e.unit, e.description), name
    assert len(back.characteristics) == len(rate_model.characteristics) == 1
    for c, d in zip(rate_model.characteristics, back.characteristics):
        assert (d.integrators, d.channel) == (c.integrators, c.channel)
        for field in ("bandwidth_hz", "phase_delay_s"):
            a, b = getattr(c, field), getattr(d, field)
            assert (b.value, b.lo, b.hi) == pytest.approx((a.value, a.lo, a.hi)) and b.unit == a.unit, field
        assert d.at_hz == pytest.approx(c.at_hz)


def test_a_judged_model_carries_its_large_parts_json_to_the_service(rate_model):
    """The service's judge process makes the JSON of a model's structure, band, physical parameters and
    characteristics (``with_json_parts``); pickled back to the service, the model publishes the same text without
    making them again."""
    import pickle

    def parts(m):
        return [m.structure, m.uncertainty, m.physical, *m.characteristics]

    text = rate_model.to_json(vehicle="uav-7")
    unrendered, rendered = Model.from_json(text), Model.from_json(text)
    assert all(part._json is None for part in parts(rendered))
    sent = pickle.loads(pickle.dumps(rendered.with_json_parts()))
    assert all(part._json is not None for part in parts(sent))
    assert sent.to_json(vehicle="uav-7") == unrendered.to_json(vehicle="uav-7")


def test_auto_candidates_survive_json(rate_auto):
    p = rate_auto.physical
    back = Model.from_dict(json.loads(rate_auto.to_json())).physical
    assert (back.reason, back.template, back.status) == (p.reason, p.template, p.status)
    assert [t for t, _ in back.candidates] == [t for t, _ in p.candidates]
    for (_, a), (_, b) in zip(p.candidates, back.candidates):
        assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b)


def test_no_model_no_parameters(rate_signals):
    """``y`` from an unrelated run of the same loop: r does not reach y, nothing to fit."""
    other = _signals(rate_spec(), seed=99)
    sig = Signals(r=rate_signals.r, u=rate_signals.u, y=other.y, ts=RATE_TS)
    for tmpl in ("integrator-lag", "auto"):
        m = identify(sig, template=tmpl)
        assert m.status == "output_not_excited" and m.order == 0
        p = m.physical
        assert p.status == "not_identified" and p.params == {}
        assert p.template == tmpl and m.status in p.message
        assert m.characteristics == ()
        back = Model.from_dict(json.loads(m.to_json()))
        assert back.physical.status == "not_identified" and back.physical.params == {}
