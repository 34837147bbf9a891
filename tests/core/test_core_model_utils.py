"""Model utilities: continuous-time equivalent, frequency response, simulation, pole summary, JSON."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import scipy.signal

from servoid.core import DataShapeError, Model, frequency_response, identify, pole_summary, simulate, to_continuous
from servoid.core.lti import frequency_grid, from_continuous, pole_distance
from servoid.core.model import Estimate
from servoid.sim import plant, simulate_closed_loop

WN, ZETA = 2 * np.pi * 8, 0.3
SERVO_AC = np.array([[0.0, 1.0], [-WN ** 2, -2 * ZETA * WN]])


def random_model(rng, n, n_u, n_y, *, radius=0.9, ts=0.01, d=True) -> Model:
    a = rng.standard_normal((n, n))
    a *= radius / max(abs(np.linalg.eigvals(a)))
    return Model(a, rng.standard_normal((n, n_u)), rng.standard_normal((n_y, n)),
                 rng.standard_normal((n_y, n_u)) if d else np.zeros((n_y, n_u)), ts)


def direct_frequency_response(m: Model, freqs):
    out = np.empty((len(freqs), m.n_y, m.n_u), complex)
    for k, f in enumerate(freqs):
        z = np.exp(2j * np.pi * f * m.ts)
        out[k] = m.c @ np.linalg.solve(z * np.eye(m.order) - m.a, m.b) + m.d
    return out


# --- continuous-time equivalent -----------------------------------------------------------------

def test_to_continuous_recovers_servo_poles():
    """ZOH inverse of the servo truth: poles equal eig of the known continuous A (wn = 2π·8, ζ = 0.3)."""
    cont = to_continuous(plant("servo").truth)
    want = np.sort_complex(np.linalg.eigvals(SERVO_AC))
    np.testing.assert_allclose(np.sort_complex(cont.poles()), want, rtol=1e-9)
    assert cont.warnings == ()


def test_to_continuous_frequency_response_is_the_analog_transfer_function():
    cont = to_continuous(plant("servo").truth)
    s = 2j * np.pi * np.geomspace(0.1, 100, 50)
    got = np.array([(cont.c @ np.linalg.solve(x * np.eye(2) - cont.a, cont.b) + cont.d)[0, 0] for x in s])
    np.testing.assert_allclose(got, WN ** 2 / (s ** 2 + 2 * ZETA * WN * s + WN ** 2), rtol=1e-9)


@pytest.mark.parametrize("name", ["servo", "servo-resonant", "mimo2x2", "feedthrough"])
def test_continuous_round_trip(name):
    truth = plant(name).truth
    cont = to_continuous(truth)
    back = from_continuous(cont.a, cont.b, cont.c, cont.d, truth.ts)
    f = frequency_grid(truth.ts)
    g = truth.frequency_response(f)
    assert np.linalg.norm(back.frequency_response(f) - g) / np.linalg.norm(g) < 1e-10
    assert pole_distance(back, truth) < 1e-10


def test_to_continuous_identified_model_round_trip_and_servo_poles():
    spec = plant("servo")
    m = identify(simulate_closed_loop(spec, 80_000, np.random.default_rng(0)).signals, order=2)
    cont = to_continuous(m)
    back = from_continuous(cont.a, cont.b, cont.c, cont.d, m.ts)
    f = frequency_grid(m.ts)
    assert np.linalg.norm(back.frequency_response(f) - m.frequency_response(f)) < 1e-10 * np.linalg.norm(
        m.frequency_response(f))
    # Identified continuous poles near -ζωn ± jωn√(1-ζ²): measured 3.8 % off on this seed (FR error 0.09).
    p = np.sort_complex(cont.poles())
    np.testing.assert_allclose(p, np.sort_complex(np.linalg.eigvals(SERVO_AC)), rtol=0.1)


def test_to_continuous_integrator():
    """A discrete integrator (pole at z = 1) maps to a pole at s = 0 with the right gain."""
    ts = 0.01
    cont = to_continuous(Model([[1.0]], [[ts * 3.0]], [[1.0]], [[0.0]], ts))
    np.testing.assert_allclose(cont.a, [[0.0]], atol=1e-12)
    np.testing.assert_allclose(cont.c @ cont.b, [[3.0]], rtol=1e-10)


def test_to_continuous_warns_on_negative_real_pole():
    cont = to_continuous(Model([[-0.5]], [[1.0]], [[1.0]], [[0.0]], 0.01))
    assert any("negative real axis" in w for w in cont.warnings)


# --- frequency response, simulation ------------------------------------------------------------

@pytest.mark.parametrize("n, n_u, n_y", [(1, 1, 1), (3, 2, 1), (5, 2, 3)])
def test_frequency_response_equals_direct_solve(rng, n, n_u, n_y):
    m = random_model(rng, n, n_u, n_y)
    f = np.linspace(0.0, 0.5 / m.ts, 37)
    got = frequency_response(m.a, m.b, m.c, m.d, m.ts, f)
    assert got.shape == (37, n_y, n_u)
    np.testing.assert_allclose(got, direct_frequency_response(m, f), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(m.frequency_response(f), got, rtol=0, atol=0)


def test_frequency_response_defective_matrix():
    """A Jordan block (non-diagonalisable A) takes the per-frequency solve path: still exact."""
    m = Model([[0.5, 1.0, 0.0], [0.0, 0.5, 1.0], [0.0, 0.0, 0.5]], [[0.0], [0.0], [1.0]], [[1.0, 0.0, 0.0]],
              [[0.2]], 0.01)
    f = np.linspace(1.0, 50.0, 25)
    z = np.exp(2j * np.pi * f * m.ts)
    want = 1.0 / (z - 0.5) ** 3 + 0.2
    np.testing.assert_allclose(m.frequency_response(f)[:, 0, 0], want, rtol=1e-9)
    np.testing.assert_allclose(m.frequency_response(f), direct_frequency_response(m, f), rtol=1e-9)


def test_frequency_response_static_gain():
    m = Model(np.zeros((0, 0)), np.zeros((0, 2)), np.zeros((1, 0)), [[1.5, -2.0]], 0.01)
    g = m.frequency_response([1.0, 10.0])
    assert g.shape == (2, 1, 2)
    np.testing.assert_allclose(g, [[[1.5, -2.0]]] * 2)


@pytest.mark.parametrize("n, n_u, n_y", [(2, 1, 1), (4, 2, 3)])
def test_simulate_equals_dlsim(rng, n, n_u, n_y):
    m = random_model(rng, n, n_u, n_y, radius=0.97)
    u = rng.standard_normal((300, n_u))
    x0 = rng.standard_normal(n)
    _, y_ref, _ = scipy.signal.dlsim((m.a, m.b, m.c, m.d, m.ts), u, x0=x0)
    y = simulate(m, u, x0)
    assert y.shape == (300, n_y)
    np.testing.assert_allclose(y, y_ref, rtol=1e-10, atol=1e-10)
    _, y0_ref, _ = scipy.signal.dlsim((m.a, m.b, m.c, m.d, m.ts), u)
    np.testing.assert_allclose(simulate(m, u), y0_ref, rtol=1e-10, atol=1e-10)


def test_simulate_rejects_wrong_channel_count(rng):
    with pytest.raises(DataShapeError, match="u must have 2 channel"):
        simulate(random_model(rng, 2, 2, 1), np.zeros((10, 3)))


# --- pole summary ------------------------------------------------------------------------------

def test_pole_summary_servo_truth():
    (p,) = pole_summary(plant("servo").truth)
    assert p.natural_frequency_hz == pytest.approx(8.0, rel=1e-9)
    assert p.damping == pytest.approx(0.3, rel=1e-9)
    assert p.time_constant_s == pytest.approx(1 / (ZETA * WN), rel=1e-9)
    assert p.z.imag > 0
    assert p.describe() == "wn=8 Hz, zeta=0.3"


def test_pole_summary_mimo_and_real_poles():
    freqs = sorted(round(p.natural_frequency_hz, 9) for p in pole_summary(plant("mimo2x2").truth))
    assert freqs == pytest.approx([8.0, 12.0], rel=1e-9)
    (p,) = pole_summary(plant("feedthrough").truth)
    assert p.time_constant_s == pytest.approx(0.05, rel=1e-9)
    assert p.describe() == "real, tau=0.05 s"
    (p,) = pole_summary(Model([[1.0]], [[1.0]], [[1.0]], [[0.0]], 0.01))
    assert p.describe() == "integrator"


def test_an_estimate_reads_with_its_interval_unless_the_interval_says_nothing():
    assert Estimate(0.0075, 0.0062, 0.0088, "s").describe() == "7.5 [6.2, 8.8] ms"
    assert Estimate(5.18, 3.1, 9.2, "Hz").describe() == "5.18 [3.1, 9.2] Hz"
    assert Estimate(153.0, unit="1/s").describe() == "153 1/s"  # no interval
    # the demo's roll bandwidth and phase delay when its replicates disagree on the slow poles
    wide = Estimate(5.18, 5.68e-05, 4.71e+05, "Hz")
    assert wide.undetermined() and wide.describe() == "5.18 Hz (undetermined: [5.68e-05, 4.71e+05])"
    delay = Estimate(0.020, -6.37, 6.41, "s")
    assert delay.undetermined() and delay.describe() == "20 ms (undetermined: [-6.37e+03, 6.41e+03])"
    assert not Estimate(5.0, 0.06, 5.9, "Hz").undetermined()  # 1.99 decades
    assert not Estimate(0.0, 0.0, 0.0, "s").undetermined()  # a fixed parameter
    assert Estimate(0.0, 0.0, 6.88e-06, "s").describe() == "0 [0, 0.00688] ms"  # the demo's delay, at its bound
    assert Estimate(0.004, -0.001, 0.009, "s").describe() == "4 [-1, 9] ms"


# --- JSON ----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def identified():
    spec = plant("mimo2x2")
    return identify(simulate_closed_loop(spec, 20_000, np.random.default_rng(0)).signals, order=4)


def test_json_round_trip_keeps_everything(identified):
    m = identified
    back = Model.from_json(m.to_json(vehicle="uav-7", actuator="aileron"))
    f = frequency_grid(m.ts)
    np.testing.assert_array_equal(back.frequency_response(f), m.frequency_response(f))
    np.testing.assert_array_equal(back.poles(), m.poles())
    np.testing.assert_array_equal(back.singular_values, m.singular_values)
    assert (back.status, back.method, back.order_selection, back.ts) == (m.status, m.method, m.order_selection, m.ts)
    assert back.fit == m.fit and back.info == m.info
    obj = json.loads(m.to_json(vehicle="uav-7"))
    assert obj["schema"] == "servoid.model/1" and obj["vehicle"] == "uav-7" and obj["order"] == 4
    np.testing.assert_allclose([complex(*p) for p in obj["poles"]], m.poles(), rtol=0, atol=0)


def test_json_of_a_model_made_from_another_reuses_only_its_own_arrays_text(identified):
    """A tracked update is the judged model with other info: it keeps the judgement's arrays, and with them their
    JSON text; a model with other matrices or singular values never takes that text (the object is always
    :meth:`Model.to_dict`'s)."""
    m = identified
    tracked = m.with_(order_selection="tracked", info={**m.info, "samples": 123})
    assert tracked.a is m.a and tracked.singular_values is m.singular_values  # read-only arrays are not copied
    judged = pickle.loads(pickle.dumps(m))  # as the judge process sends it back: its updates share its arrays too
    assert not judged.a.flags.writeable and judged.with_(info={}).a is judged.a
    assert judged.to_json(vehicle="v") == m.to_json(vehicle="v")
    assert json.loads(tracked.to_json(vehicle="v")) == json.loads(json.dumps(tracked.to_dict(vehicle="v")))
    other = m.with_(a=m.a * 0.5, singular_values=m.singular_values + 1.0)
    assert other.a is not m.a
    for model in (other, m.with_(singular_values=m.singular_values[::-1].copy())):
        obj = json.loads(model.to_json())
        assert obj == json.loads(json.dumps(model.to_dict()))
        np.testing.assert_array_equal(np.array(obj["a"]), model.a)
        np.testing.assert_array_equal(obj["singular_values"], model.singular_values)
    writable = np.array(m.a)  # a caller's writable array is copied: changing it later changes no model
    copied = m.with_(a=writable)
    writable[0, 0] += 1.0
    assert copied.a[0, 0] == m.a[0, 0] and json.loads(copied.to_json())["a"] == m.a.tolist()
    from servoid.core import model as model_module

    before = len(model_module._MATRIX_TEXTS)
    texts = [m.with_(a=m.a + k).to_json() for k in range(200)]  # 200 models made, published and dropped
    assert len(set(texts)) == 200 and len(model_module._MATRIX_TEXTS) == before  # the table keeps none of them


def test_json_round_trip_of_failed_model():
    m = Model.failed("insufficient_excitation", "r does not reach u", ts=0.005, n_u=2, n_y=2, method="corr")
    back = Model.from_json(m.to_json())
    assert (back.status, back.message, back.order, back.n_u, back.n_y) == (m.status, m.message, 0, 2, 2)


@pytest.mark.parametrize("text, match", [("{not json", "does not parse"),
                                         ('{"schema": "other/1"}', "not a servoid.model/1 object"),
                                         ('{"schema": "servoid.model/1", "a": [[1]]}', "malformed"),
                                         ("[1, 2]", "not a servoid.model/1 object")])
def test_json_rejects_malformed(text, match):
    with pytest.raises(DataShapeError, match=match):
        Model.from_json(text)


def test_model_rejects_inconsistent_matrices():
    with pytest.raises(DataShapeError, match="a: must be square"):
        Model(np.zeros((2, 3)), np.zeros((2, 1)), np.zeros((1, 2)), np.zeros((1, 1)), 0.01)
    with pytest.raises(DataShapeError, match=r"c: expected shape \(None, 2\)"):
        Model(np.zeros((2, 2)), np.zeros((2, 1)), np.zeros((1, 3)), np.zeros((1, 1)), 0.01)
    with pytest.raises(DataShapeError, match="contains NaN"):
        Model([[np.nan]], [[1.0]], [[1.0]], [[0.0]], 0.01)
    with pytest.raises(DataShapeError, match="status must be one of"):
        Model([[0.5]], [[1.0]], [[1.0]], [[0.0]], 0.01, status="great")
