"""Invariance of everything basis-independent under a change of state basis, and of the identified
plant under a change of units of r, u and y."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from servoid.core import Model, Signals, frequency_response_error, identify
from servoid.core.lti import frequency_grid, pole_distance
from servoid.sim import plant, simulate_closed_loop


def random_basis(rng: np.random.Generator, n: int, cond: float = 10.0) -> np.ndarray:
    """A random invertible ``T = Q1 diag(s) Q2`` with condition number ``cond`` (``±cond`` for n = 1)."""
    q1, _ = np.linalg.qr(rng.standard_normal((n, n)))
    q2, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return q1 @ np.diag(np.geomspace(1.0, cond, n) if n > 1 else [cond]) @ q2


def transformed(model: Model, t: np.ndarray) -> Model:
    """The same system in state ``x' = T x``: ``(T A T⁻¹, T B, C T⁻¹, D)``."""
    ti = np.linalg.inv(t)
    return model.with_(a=t @ model.a @ ti, b=t @ model.b, c=model.c @ ti)


def rel(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b)))


@pytest.mark.parametrize("name", ["servo", "servo-resonant", "mimo2x2", "feedthrough"])
def test_true_model_basis_change_keeps_poles_and_frequency_response(name, rng):
    truth = plant(name).truth
    t = random_basis(rng, truth.order)
    other = transformed(truth, t)
    assert not np.allclose(np.hstack([other.a, other.b]), np.hstack([truth.a, truth.b]))  # a new realisation
    f = frequency_grid(truth.ts)
    assert rel(other.frequency_response(f), truth.frequency_response(f)) < 1e-10
    np.testing.assert_allclose(other.poles(), truth.poles(), rtol=1e-10, atol=1e-12)
    assert pole_distance(other, truth) < 1e-10
    assert frequency_response_error(other, truth) < 1e-10


@pytest.mark.parametrize("name, order, seeds", [("servo", 2, (0, 1, 2)), ("mimo2x2", 4, (0, 1))])
def test_identification_does_not_depend_on_the_plant_realisation(name, order, seeds, rng):
    """Closed loops simulated from ``truth`` and from ``T truth T⁻¹`` (same seeds) are the same
    system, so the verdict, the structure, the identified poles and FR agree to rounding (mimo2x2 at
    N = 2e4 is ``uncertain``: the same ``uncertain`` from both, with the same matrices).

    Measured (N = 2e4, cond T ≈ 1.3 / 31): data differ by 6e-13 / 1.5e-10 relative, identified FR
    by 3e-13 / 4e-11, poles by 2e-14 / 1e-11. Asserted: 1e-8.
    """
    spec = plant(name)
    spec2 = dataclasses.replace(spec, truth=transformed(spec.truth, random_basis(rng, spec.truth.order)))
    f = frequency_grid(spec.ts)
    for seed in seeds:
        m1 = identify(simulate_closed_loop(spec, 20_000, np.random.default_rng(seed)).signals, order=order)
        m2 = identify(simulate_closed_loop(spec2, 20_000, np.random.default_rng(seed)).signals, order=order)
        pick = [(m.status, m.order, m.structure.horizon, m.structure.selection) for m in (m1, m2)]
        assert pick[0] == pick[1] and m1.order == order, pick
        assert rel(m2.frequency_response(f), m1.frequency_response(f)) < 1e-8
        np.testing.assert_allclose(m2.poles(), m1.poles(), rtol=1e-8)
        # Sanity: the identified model is actually close to the plant, not just self-consistent.
        assert frequency_response_error(m1.with_(status="ok"), spec.truth) < 0.3


def test_identified_model_basis_change_keeps_poles_and_frequency_response(rng):
    spec = plant("mimo2x2")
    m = identify(simulate_closed_loop(spec, 20_000, np.random.default_rng(0)).signals, order=4)
    other = transformed(m, random_basis(rng, 4, cond=100.0))
    f = frequency_grid(spec.ts)
    assert rel(other.frequency_response(f), m.frequency_response(f)) < 1e-10
    assert frequency_response_error(other, spec.truth) == pytest.approx(frequency_response_error(m, spec.truth),
                                                                        rel=1e-8)


@pytest.fixture(scope="module")
def servo_record():
    spec = plant("servo")
    sig = simulate_closed_loop(spec, 20_000, np.random.default_rng(0)).signals
    return spec, sig, identify(sig, order=2)


def _rescaled(sig: Signals, kr: float, ku: float, ky: float) -> Signals:
    return Signals(r=sig.r * kr, u=sig.u * ku, y=sig.y * ky, ts=sig.ts)


@pytest.mark.parametrize("kr, ku, ky", [(1e-3, 1, 1), (1e3, 1, 1), (1, 1e-3, 1), (1, 1e3, 1), (1, 1, 1e-3),
                                        (1, 1, 1e3), (1e-3, 1e-3, 1e-3), (1e3, 1e3, 1e3), (100, 0.01, 10)])
def test_identification_is_equivariant_to_units(servo_record, kr, ku, ky):
    """Scaling r, u, y by constants leaves the poles and scales the FR by ky/ku.

    Measured worst case 1e-11 relative (all three scaled by 1e3); asserted 1e-9.
    """
    spec, sig, m = servo_record
    ms = identify(_rescaled(sig, kr, ku, ky), order=2)
    assert ms.ok, ms.message
    f = frequency_grid(spec.ts)
    assert rel(ms.frequency_response(f), m.frequency_response(f) * (ky / ku)) < 1e-9
    np.testing.assert_allclose(ms.poles(), m.poles(), rtol=1e-9)


@pytest.mark.parametrize("scale", [1e-6, 1e-8])
def test_identification_works_with_small_units(servo_record, scale):
    spec, sig, m = servo_record
    ms = identify(_rescaled(sig, scale, scale, scale), order=2)
    assert ms.ok, ms.message
    np.testing.assert_allclose(ms.poles(), m.poles(), rtol=1e-8)


@pytest.mark.parametrize("scale", [1e6, 1e8])
def test_identification_works_with_large_units(servo_record, scale):
    spec, sig, m = servo_record
    ms = identify(_rescaled(sig, scale, scale, scale), order=2)
    assert ms.ok, ms.message
    f = frequency_grid(spec.ts)
    assert rel(ms.frequency_response(f), m.frequency_response(f)) < 1e-8
