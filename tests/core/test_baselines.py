"""The closed-loop baselines ``sopim``, ``simpca`` and ``pbsid`` (issue 6) on the servo benchmark of docs/method.md.

Every dataset is simulated once per module (seeds 0..7) and every model identified once; the tests
only read the shared results. Order 2, default options (``horizon = 10``; sopim/simpca past = 10,
instruments "past+r"; pbsid past = 40). Relative FR error, median (min .. max) over the 8 seeds:

Closed loop (PI 0.8 / 0.05, excitation at r1):

======  ===================  ===================  ===================  =====  =====
N       sopim                simpca               pbsid                corr   moesp
======  ===================  ===================  ===================  =====  =====
5e3     0.181 (0.165..0.719)  0.353 (0.147..1.196)  0.181 (0.080..0.289)  0.204  1.22
2e4     0.130 (0.034..0.306)  0.133 (0.039..0.306)  0.081 (0.049..0.125)  0.132  1.21
8e4     0.044 (0.019..0.145)  0.067 (0.014..0.169)  0.041 (0.014..0.091)  0.071  1.22
======  ===================  ===================  ===================  =====  =====

Open loop (controller gain 0, u = r2 + input noise), medians at 5e3 / 2e4 / 8e4: sopim 0.202 /
0.138 / 0.059, simpca 0.216 / 0.132 / 0.077, pbsid 0.251 / 0.097 / 0.044 (corr 0.129 / 0.084 /
0.051; PO-MOESP 0.65 / 0.63 / 0.63 — with order 2 it mixes the noise-model state into the plant).

the literal SOPIM/SIMPCA reconstruction of docs/method.md §8 (instruments past I/O only, ``instruments="past"``)
is not consistent in closed loop: medians sopim 1.52 / 1.17 / 1.27, simpca 1.06 / 1.31 / 1.46 at
5e3 / 2e4 / 8e4 (and 2–6 in open loop, where the nearly white input is unpredictable from its past).

Time per identification at N = 8e4 (wall, 2 cores shared with other jobs — indicative only):
sopim ≈ 20 ms, simpca ≈ 20–45 ms, pbsid ≈ 25 ms, corr ≈ 5 ms, moesp ≈ 130–180 ms.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from servoid.core import METHODS, DataShapeError, Model, Signals, frequency_response_error, identify
from servoid.core.lti import frequency_grid, from_continuous
from servoid.core.pbsid import identify_pbsid
from servoid.core.simpca import identify_simpca
from servoid.core.sopim import (balanced_reduction, identify_sopim, innovation_order, window_index,
                                window_r_factor)
from servoid.sim import plant, simulate_closed_loop
from servoid.sim.plants.specs import Controller

SEEDS = range(8)
SIZES = (5_000, 20_000, 80_000)
BASELINES = ("sopim", "simpca", "pbsid")


def open_loop(spec):
    """The same plant with the controller switched off (zero gain, no integrator) and the
    excitation added at the command: ``u = r2 + η_u``."""
    z_uu, z_uy = np.zeros((spec.truth.n_u, spec.truth.n_u)), np.zeros((spec.truth.n_u, spec.truth.n_y))
    return dataclasses.replace(spec, controller=Controller(z_uu, z_uy, z_uu.copy(), z_uy.copy()), excite="r2")


@pytest.fixture(scope="module")
def spec():
    return plant("servo")


@pytest.fixture(scope="module")
def closed(spec):
    return {n: [simulate_closed_loop(spec, n, np.random.default_rng(s)).signals for s in SEEDS] for n in SIZES}


@pytest.fixture(scope="module")
def opened(spec):
    ol = open_loop(spec)
    return {n: [simulate_closed_loop(ol, n, np.random.default_rng(s)).signals for s in SEEDS]
            for n in (20_000, 80_000)}


def _models(data, **kw):
    return {n: [identify(sig, **kw) for sig in sigs] for n, sigs in data.items()}


def _errors(models, spec):
    return {n: np.array([frequency_response_error(m, spec.truth) for m in ms]) for n, ms in models.items()}


@pytest.fixture(scope="module")
def closed_models(closed):
    """``{method: {N: [Model per seed]}}`` — every closed-loop record identified once per baseline."""
    return {m: _models(closed, order=2, method=m) for m in BASELINES}


@pytest.fixture(scope="module")
def closed_errors(closed_models, spec):
    return {m: _errors(models, spec) for m, models in closed_models.items()}


@pytest.fixture(scope="module")
def open_errors(opened, spec):
    return {m: _errors(_models(opened, order=2, method=m), spec) for m in BASELINES}


def test_methods_are_registered():
    assert METHODS[:2] == ("corr", "moesp")
    assert set(BASELINES) <= set(METHODS)


def test_identify_dispatches_to_each_baseline(closed):
    sig = closed[5_000][0]
    for name, direct in (("sopim", identify_sopim), ("simpca", identify_simpca), ("pbsid", identify_pbsid)):
        m = identify(sig, order=2, method=name)
        assert m.ok and m.method == name and m.order == 2 and len(m.singular_values) > 2
        assert "states" in m.order_selection
        np.testing.assert_allclose(m.frequency_response([1.0, 10.0]),
                                   direct(sig, order=2).frequency_response([1.0, 10.0]))


def test_open_loop_plant_is_recovered(open_errors):
    """Open loop, N = 8e4: every baseline within 0.10 median / 0.25 worst.

    Measured medians (worst) sopim 0.059 (0.14), simpca 0.076 (0.14), pbsid 0.044 (0.065); at 2e4
    0.138 / 0.131 / 0.097.
    """
    for m in BASELINES:
        err = open_errors[m]
        assert np.median(err[80_000]) <= 0.10, (m, err[80_000])
        assert err[80_000].max() <= 0.25, (m, err[80_000])
        assert np.median(err[80_000]) < np.median(err[20_000]), (m, err)


def test_pbsid_is_consistent_in_closed_loop(closed_errors):
    """Median 0.181 -> 0.081 -> 0.041 (worst 0.091 at 8e4): falls with N, <= 0.07 at 8e4."""
    med = [float(np.median(closed_errors["pbsid"][n])) for n in SIZES]
    assert med[0] > med[1] > med[2], med
    assert med[2] <= 0.07 and closed_errors["pbsid"][80_000].max() <= 0.2, med
    assert med[0] / med[2] >= 2.5, med


@pytest.mark.parametrize("method, limit", [("sopim", 0.08), ("simpca", 0.11)])
def test_sopim_and_simpca_with_excitation_instruments_are_consistent_in_closed_loop(closed_errors, method, limit):
    """With ``r`` among the instruments both fall with N like the correlation method.

    Measured medians sopim 0.181 / 0.130 / 0.044, simpca 0.353 / 0.133 / 0.067 (worst at 8e4:
    0.145 / 0.169). Asserted: falling over the 16x range by >= 2x, median at 8e4 <= the limit.
    """
    med = [float(np.median(closed_errors[method][n])) for n in SIZES]
    assert med[0] > med[2] and med[1] > med[2], med
    assert med[0] / med[2] >= 2.0, med
    assert med[2] <= limit, med
    assert closed_errors[method][80_000].max() <= 0.3, closed_errors[method][80_000]


@pytest.mark.parametrize("identifier", [identify_sopim, identify_simpca])
def test_past_only_instruments_are_biased_in_closed_loop(closed, spec, identifier):
    """the literal reconstruction (docs/method.md §8) (W = [Y_p; U_p]) in closed loop: the projected input spans
    the predicted closed-loop state, so the plant state is projected away.

    Measured medians: sopim 1.52 (5e3) / 1.27 (8e4), simpca 1.07 / 1.51; every fit > 0.6.
    """
    err = {n: np.array([frequency_response_error(identifier(sig, order=2, instruments="past"), spec.truth)
                        for sig in closed[n]]) for n in (5_000, 20_000)}
    for n in err:
        assert np.median(err[n]) >= 0.7, (n, err[n])
        assert np.all(err[n] >= 0.4), (n, err[n])
    assert np.median(err[20_000]) >= 0.6 * np.median(err[5_000]), err  # no sign of convergence


def test_state_order_counts_the_noise_model(closed_models):
    """The servo's innovation model has 3 states (plant 2 + the 0.9 noise pole): all 8 seeds at
    N = 2e4 and 8e4 keep 3 states for every baseline, then reduce to 2."""
    for name in BASELINES:
        for m in closed_models[name][20_000] + closed_models[name][80_000]:
            assert m.info["state_order"] == 3, (name, m.info)
            assert len(m.info["hankel_singular_values"]) == 3 and m.order == 2


def test_explicit_state_order_and_auto(closed, spec):
    sig = closed[20_000][0]
    for fn in (identify_sopim, identify_simpca, identify_pbsid):
        fixed = fn(sig, order=2, state_order=3)
        assert fixed.ok and fixed.info["state_order"] == 3 and fixed.order == 2
        plain = fn(sig, order=2, state_order=2)
        assert plain.ok and "hankel_singular_values" not in plain.info
        auto = fn(sig, order="auto")
        assert auto.ok and auto.order == auto.info["state_order"] and auto.order_selection.startswith("auto")
        with pytest.raises(DataShapeError):
            fn(sig, order=3, state_order=2)


def rel(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b)))


def random_basis(rng, n, cond=10.0):
    q1, _ = np.linalg.qr(rng.standard_normal((n, n)))
    q2, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return q1 @ np.diag(np.geomspace(1.0, cond, n)) @ q2


@pytest.mark.parametrize("method", BASELINES)
def test_results_do_not_depend_on_realisation_or_units(method, spec, rng):
    """Loops simulated from ``truth`` and ``T truth T⁻¹`` (same seed) give the same identified FR and
    poles; rescaling r, u, y by 3, 0.02, 50 scales the FR by 50/0.02 and nothing else.

    Measured (N = 2e4, seeds 0, 1): data differ by 3e-11, identified FR by 3e-11, poles by 4e-12;
    units: 1e-14 (each channel is normalised to unit variance before the subspace steps — without
    it SIMPCA's estimate moved by 0.3).
    """
    t = random_basis(rng, 2)
    ti = np.linalg.inv(t)
    spec2 = dataclasses.replace(spec, truth=spec.truth.with_(a=t @ spec.truth.a @ ti, b=t @ spec.truth.b,
                                                             c=spec.truth.c @ ti))
    f = frequency_grid(spec.ts)
    for seed in (0, 1):
        s1 = simulate_closed_loop(spec, 20_000, np.random.default_rng(seed)).signals
        s2 = simulate_closed_loop(spec2, 20_000, np.random.default_rng(seed)).signals
        m1, m2 = identify(s1, order=2, method=method), identify(s2, order=2, method=method)
        assert m1.ok and m2.ok
        assert rel(m2.frequency_response(f), m1.frequency_response(f)) < 1e-8
        np.testing.assert_allclose(m2.poles(), m1.poles(), rtol=1e-8)
        m3 = identify(Signals(r=3.0 * s1.r, u=0.02 * s1.u, y=50.0 * s1.y, ts=s1.ts), order=2, method=method)
        assert rel(m3.frequency_response(f) * (0.02 / 50.0), m1.frequency_response(f)) < 1e-8
        assert frequency_response_error(m1, spec.truth) < 0.35


@pytest.mark.parametrize("method", BASELINES)
def test_mimo_channel_units_do_not_matter(method):
    """Different units per channel (u × (0.1, 7), y × (30, 0.2)) change nothing but the units of the
    model: the state-order choice, the SVDs and the reduction all run on unit-variance channels."""
    sig = simulate_closed_loop(plant("mimo2x2"), 20_000, np.random.default_rng(2)).signals
    su, sy = np.array([0.1, 7.0]), np.array([30.0, 0.2])
    m1 = identify(sig, order=4, method=method)
    m2 = identify(Signals(r=sig.r * [2.0, 0.5], u=sig.u * su, y=sig.y * sy, ts=sig.ts), order=4, method=method)
    f = frequency_grid(sig.ts)
    g2 = m2.frequency_response(f) / sy[None, :, None] * su[None, None, :]
    assert m1.info["state_order"] == m2.info["state_order"]
    assert rel(g2, m1.frequency_response(f)) < 1e-8


@pytest.mark.parametrize("method, limit", [("sopim", 0.35), ("simpca", 0.5), ("pbsid", 0.3)])
def test_mimo_closed_loop(method, limit):
    """mimo2x2 (4 states, 2 noise states), N = 2e4, seeds 0..3. Measured median (max): sopim 0.20
    (0.24), simpca 0.23 (0.36), pbsid 0.15 (0.19); corr 0.18 (0.21). All keep 6 states."""
    spec = plant("mimo2x2")
    err = []
    for seed in range(4):
        m = identify(simulate_closed_loop(spec, 20_000, np.random.default_rng(seed)).signals, order=4, method=method)
        assert m.ok and m.order == 4 and m.info["state_order"] == 6
        err.append(frequency_response_error(m, spec.truth))
    assert np.median(err) <= limit * 0.8 and max(err) <= limit, err


def test_feedthrough_estimation_in_closed_loop():
    """Plant with D = 0.5 in a loop whose PI has feedthrough, N = 2e4, seeds 0..3, estimate_d.

    sopim/simpca (r-instruments): D 0.491..0.504, FR error 0.015..0.021 — consistent — except
    simpca on seed 0 (FR 0.40): it keeps 2 states (plant + noise pole, right in principle), the
    noise state comes out as a spurious mode at 1.016 with a small residue, and the balanced
    truncation to 1 state keeps that one. pbsid: D 0.33..0.34, FR error 0.44 — biased, as
    documented (u(k) is a VARX regressor correlated with e(k) through the controller's feedthrough;
    PBSID-opt is consistent in closed loop only with D = 0).
    """
    spec = plant("feedthrough")
    sigs = [simulate_closed_loop(spec, 20_000, np.random.default_rng(s)).signals for s in range(4)]
    for method in ("sopim", "simpca"):
        ms = [identify(sig, order=1, method=method, estimate_d=True) for sig in sigs]
        assert all(abs(m.d[0, 0] - 0.5) <= 0.03 for m in ms), [m.d for m in ms]
        err = np.array([frequency_response_error(m, spec.truth) for m in ms])
        assert np.median(err) <= 0.04 and np.sum(err <= 0.05) >= 3, err
    ms = [identify(sig, order=1, method="pbsid", estimate_d=True) for sig in sigs]
    d = np.array([m.d[0, 0] for m in ms])
    assert np.all(np.abs(d - 0.5) >= 0.1), d
    assert all(frequency_response_error(m, spec.truth) >= 0.3 for m in ms)


def test_segments_are_respected(closed, spec):
    """Two segments with a gap: no window spans it (helper checked against explicit windows), and
    the model from the segmented record is as good as from the whole one."""
    rng = np.random.default_rng(1)
    segs = [rng.standard_normal((700, 3)), rng.standard_normal((401, 3))]
    idx = window_index(3, range(6), (2, 0))[::-1].copy()
    r, count = window_r_factor(segs, 6, idx, chunk=256)
    rows = np.vstack([np.stack([s[k:k + 6].ravel()[idx] for k in range(len(s) - 5)]) for s in segs])
    assert count == len(rows) == 695 + 396
    np.testing.assert_allclose(r.T @ r, rows.T @ rows / count, rtol=1e-12, atol=1e-12)
    sig = closed[20_000][1]
    seg_ids = np.repeat([0, 1], [12_000, 8_000])
    gapped = Signals(r=sig.r, u=sig.u, y=sig.y, ts=sig.ts, segments=seg_ids)
    for method in BASELINES:
        m = identify(gapped, order=2, method=method)
        assert m.ok and m.info["segments"] == 2
        assert frequency_response_error(m, spec.truth) < 0.35


def test_balanced_reduction_removes_uncontrollable_modes_exactly():
    """Plant ⊕ a mode u does not reach (an innovation model's noise state): reduction gives the plant.
    Works for an integrating plant too (finite-horizon Gramians)."""
    wn, zeta = 2 * np.pi * 8, 0.3
    servo = from_continuous([[0, 1], [-wn * wn, -2 * zeta * wn]], [[0], [wn * wn]], [[1, 0]], [[0]], 0.005)
    integ = from_continuous([[0, 150], [0, -40]], [[0], [40]], [[1, 0]], [[0]], 0.004)
    f = frequency_grid(0.005)
    for p in (servo, integ):
        a = np.block([[p.a, np.zeros((2, 1))], [np.zeros((1, 2)), np.array([[0.9]])]])
        t = random_basis(np.random.default_rng(3), 3)
        ti = np.linalg.inv(t)
        big = Model(t @ a @ ti, t @ np.vstack([p.b, [[0.0]]]), np.hstack([p.c, [[0.7]]]) @ ti, p.d, p.ts)
        ar, br, cr, hsv = balanced_reduction(big.a, big.b, big.c, 2)
        assert hsv[2] < 1e-5 * hsv[0]  # ≈ √ε: the square-root method sees rounding in W_c
        small = Model(ar, br, cr, p.d, p.ts)
        assert rel(small.frequency_response(f), p.frequency_response(f)) < 1e-7
        np.testing.assert_allclose(np.sort_complex(small.poles()), np.sort_complex(p.poles()), atol=1e-7)


def test_innovation_order_rule():
    s = np.array([10.0, 5.0, 4.0, 0.1, 0.09, 0.08])
    assert innovation_order(s, 2, 5) == 3  # gap 4 -> 0.1 above the plant order
    assert innovation_order(s, 3, 5) == 3
    assert innovation_order(s, 2, 2) == 2


def test_weak_data_statuses(closed):
    sig = closed[5_000][0]
    short = sig[:100]  # sopim/simpca need 120 windows of 20 samples, pbsid 164 of 41
    for method in BASELINES:
        assert identify(short, order=2, method=method).status == "insufficient_data"
        const_u = Signals(r=sig.r, u=np.ones_like(sig.u), y=sig.y, ts=sig.ts)
        m = identify(const_u, order=2, method=method)
        assert m.status == "insufficient_excitation" and "u[0] is constant" in m.message
    const_r = Signals(r=np.zeros_like(sig.r), u=sig.u, y=sig.y, ts=sig.ts)
    for method in ("sopim", "simpca"):  # pbsid does not use r
        assert identify(const_r, order=2, method=method).status == "insufficient_excitation"
    assert identify(const_r, order=2, method="pbsid").ok


def test_malformed_options_raise(closed):
    sig = closed[5_000][0]
    with pytest.raises(DataShapeError):
        identify_sopim(sig, order=2, instruments="future")
    with pytest.raises(DataShapeError):
        identify_simpca(sig, order=0)
    with pytest.raises(DataShapeError):
        identify_pbsid(sig, order=2, horizon=10, past=5)
    with pytest.raises(DataShapeError):
        identify(sig, order=12, method="sopim")


def test_moesp_reports_an_unstable_estimate_instead_of_overflowing():
    """Found by the paper study: on the induction motor PO-MOESP can estimate an unstable A; the time-domain
    B/D regression over N samples then overflowed (B ≈ 3e-205, status ok). It must say ill_conditioned."""
    from servoid.sim import plant, simulate_closed_loop

    data = simulate_closed_loop(plant("induction-motor"), 50_000, np.random.default_rng(100)).signals
    model = identify(data, order=4, method="moesp", horizon=40)
    assert model.status == "ill_conditioned" and "unstable" in model.message
