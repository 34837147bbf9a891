"""Grey-box physical parameters (core.physical) and the additive correlation sums behind their
jackknife uncertainty (core.correlation.combine_correlations).

Measured on this code:

* exact templates: the second-order servo from its true model gives wn 8.0000002 Hz, ζ 0.300000006,
  gain 1.0000000004, delay 1e-9 s (at its bound 0); the induction motor's Rr, Lm come back from its
  true model to 1e-12 relative.
* servo, corr order 2, N = 8e4, seeds 0..7 (delay fixed 0): wn 7.84..8.30 Hz (median 8.05),
  ζ 0.266..0.319 (median 0.293), fit residual <= 0.024 — the 2-state model is itself a
  second-order system, so these are its poles.
* induction motor (paper §4.1, PI current loop), corr order 4, horizon 40, N = 2e5, seeds 0..2:
  Rr error −18.1 / +0.47 / +0.43 %, Lm −0.33 / −0.34 / +0.03 % (seeds 0..5: Rr median |5 %|, max
  18 %; Lm median 0.14 %, max 0.34 %). Lm is well determined; Rr (the slow rotor-flux mode,
  τr ≈ 470 samples) is only as good as the identified low-frequency response.
* jackknife (8 segments), servo second-order template, 12 seeds: mean stderr vs the seeds'
  standard deviation — wn 0.24 vs 0.23 Hz (N = 2e4), 0.12 vs 0.12 Hz (8e4); ζ 0.037 vs 0.042,
  0.017 vs 0.018; gain 0.14 vs 0.12, 0.068 vs 0.068 (16 seeds): calibrated, and ∝ 1/√N.
"""

from __future__ import annotations

import numpy as np
import pytest

from servoid.core import CorrConfig, DataShapeError, Model, Signals, correlations, identify
from servoid.core.correlation import combine_correlations
from servoid.core.lti import frequency_grid, frequency_response_error, from_continuous, pole_summary
from servoid.core.physical import (TEMPLATES, fit_physical, induction_motor_continuous, jackknife_physical,
                                   sampled_response, segment_correlations, template, template_model)
from servoid.sim import plant, simulate_closed_loop
from servoid.sim.plants.flight import induction_motor, induction_motor_matrices, quad_roll_rate

IM_TRUE = {"Rr": 6.58, "Lm": 0.27}


# --- combine_correlations ------------------------------------------------------------------------

def test_combined_parts_equal_the_batch_estimate_with_segments():
    """Per-part correlations summed with their sample weights = correlations() of the parts as
    segments (each centred on its own mean), to rounding (measured 3e-16)."""
    sig = simulate_closed_loop(plant("mimo2x2"), 9_000, np.random.default_rng(0)).signals
    cuts = [0, 2_000, 5_500, 9_000]
    parts = [correlations(sig[a:b], -5, 20) for a, b in zip(cuts[:-1], cuts[1:])]
    seg = np.repeat(np.arange(3), np.diff(cuts))
    whole = correlations(Signals(r=sig.r, u=sig.u, y=sig.y, ts=sig.ts, segments=seg), -5, 20)
    comb = combine_correlations(parts)
    for name in ("r_ur", "r_yr", "var_r", "var_u", "var_y", "mean_r", "mean_u", "mean_y"):
        np.testing.assert_allclose(getattr(comb, name), getattr(whole, name), rtol=1e-12, atol=1e-14)
    assert (comb.weight, comb.samples, comb.segments) == (whole.weight, whole.samples, whole.segments)
    # Leave-one-out = the other two parts as segments.
    loo = combine_correlations(parts[:1] + parts[2:])
    other = sig[0:2_000], sig[5_500:9_000]
    ref = correlations(Signals(r=np.vstack([o.r for o in other]), u=np.vstack([o.u for o in other]),
                               y=np.vstack([o.y for o in other]), ts=sig.ts,
                               segments=np.repeat([0, 1], [2_000, 3_500])), -5, 20)
    np.testing.assert_allclose(loo.r_yr, ref.r_yr, rtol=1e-12, atol=1e-14)
    assert not comb.r_ur.flags.writeable


def test_combine_rejects_mismatched_parts():
    sig = simulate_closed_loop(plant("servo"), 2_000, np.random.default_rng(0)).signals
    with pytest.raises(DataShapeError):
        combine_correlations([correlations(sig, -5, 20), correlations(sig, -5, 21)])
    with pytest.raises(DataShapeError):
        combine_correlations([])


# --- exact sampled templates ---------------------------------------------------------------------

def test_template_sampling_matches_zoh_and_delay_line():
    f = frequency_grid(0.005)
    servo = plant("servo").truth
    values = {"gain": 1.0, "wn_hz": 8.0, "zeta": 0.3, "delay": 0.0}
    np.testing.assert_allclose(template_model("second-order", values, 0.005).frequency_response(f),
                               servo.frequency_response(f), rtol=1e-10, atol=1e-12)
    for delay in (0.0123, 0.005, 0.002):  # fractional, integer and sub-sample delays
        v = dict(values, delay=delay)
        a, b, c, d, dl = template("second-order").build(v)
        m = template_model("second-order", v, 0.005)
        np.testing.assert_allclose(m.frequency_response(f), sampled_response(a, b, c, d, dl, 0.005, f),
                                   rtol=1e-10, atol=1e-13)
    # An integer delay of k samples is z^-k times the undelayed response.
    g0 = sampled_response(a, b, c, d, 0.0, 0.005, f)
    z = np.exp(2j * np.pi * f * 0.005)
    np.testing.assert_allclose(sampled_response(a, b, c, d, 0.015, 0.005, f), g0 * z[:, None, None] ** -3,
                               rtol=1e-10, atol=1e-13)


def test_induction_motor_template_is_the_simulators_model():
    a, b, c = induction_motor_matrices()
    a2, b2, c2 = induction_motor_continuous(rs=10.0, rr=6.58, ls=0.31, lr=0.31, lm=0.27, pole_pairs=2,
                                            omega_r=157.08)
    np.testing.assert_allclose(a2, a, rtol=1e-14)
    np.testing.assert_allclose(b2, b, rtol=1e-14)
    np.testing.assert_array_equal(c2, c)


def test_exact_recovery_from_true_models():
    """Every template recovers its parameters from a model it generated (or the simulator's truth)."""
    fit = fit_physical(plant("servo").truth, "second-order")
    assert fit.success and fit.residual < 1e-4
    assert fit.values["wn_hz"] == pytest.approx(8.0, rel=1e-4)
    assert fit.values["zeta"] == pytest.approx(0.3, rel=1e-4)
    assert fit.values["gain"] == pytest.approx(1.0, rel=1e-4)
    assert 0.0 <= fit.values["delay"] < 1e-6
    assert np.isnan(fit.stderr["wn_hz"]) and fit.uncertainty == "none"

    delayed = template_model("second-order", {"gain": 2.5, "wn_hz": 12.0, "zeta": 0.15, "delay": 0.0123}, 0.005)
    fit = fit_physical(delayed, "second-order")
    for k, v in {"gain": 2.5, "wn_hz": 12.0, "zeta": 0.15, "delay": 0.0123}.items():
        assert fit.values[k] == pytest.approx(v, rel=1e-6), (k, fit.values)

    fit = fit_physical(quad_roll_rate().spec.truth, "integrator-lag")
    assert fit.values["gain"] == pytest.approx(150.0, rel=1e-6) and fit.values["tau"] == pytest.approx(0.025, rel=1e-6)
    assert 0.0 <= fit.values["delay"] < 1e-7
    for name, truth in {"first-order": {"gain": 20000.0, "tau": 0.05, "delay": 0.00375},
                        "integrator-lag": {"gain": 120.0, "tau": 0.02, "delay": 0.008}}.items():
        fit = fit_physical(template_model(name, truth, 0.0025), name)
        for k, v in truth.items():
            assert fit.values[k] == pytest.approx(v, rel=1e-6), (name, k, fit.values)

    true_dc = {"R": 1.2, "L": 2e-3, "Kt": 0.03, "J": 4e-6, "b": 2e-6}
    fit = fit_physical(template_model("dc-motor", true_dc, 1e-3), "dc-motor", fixed={"R": 1.2, "L": 2e-3})
    assert fit.fixed == ("R", "L")
    for k in ("Kt", "J", "b"):
        assert fit.values[k] == pytest.approx(true_dc[k], rel=1e-6), (k, fit.values)
    pos = fit_physical(template_model("dc-motor-position", true_dc, 1e-3), "dc-motor-position",
                       fixed={"R": 1.2, "L": 2e-3})
    assert pos.values["J"] == pytest.approx(true_dc["J"], rel=1e-6)

    im = induction_motor().spec.truth
    fit = fit_physical(im, "induction-motor")
    assert set(fit.fixed) == {"Rs", "Ls", "Lr", "pole_pairs", "omega_r"}
    assert fit.values["Rr"] == pytest.approx(6.58, rel=1e-9)
    assert fit.values["Lm"] == pytest.approx(0.27, rel=1e-9)
    assert fit.residual < 1e-9 and fit.stderr["Rs"] == 0.0


# --- from identified models ----------------------------------------------------------------------

def test_servo_natural_frequency_and_damping_from_identified_models():
    """corr, order 2, N = 8e4, seeds 0..7: wn 7.84..8.30 Hz (median 8.05), ζ 0.266..0.319 (0.293);
    the fitted template agrees with the identified poles (within 2 % / 5 %)."""
    spec = plant("servo")
    wn, zeta = [], []
    for seed in range(8):
        m = identify(simulate_closed_loop(spec, 80_000, np.random.default_rng(seed)).signals, order=2)
        fit = fit_physical(m, "second-order", fixed={"delay": 0.0})
        assert fit.success and fit.residual < 0.03, fit
        pole = pole_summary(m)[0]
        assert fit.values["wn_hz"] == pytest.approx(pole.natural_frequency_hz, rel=0.02)
        assert fit.values["zeta"] == pytest.approx(pole.damping, rel=0.05)
        wn.append(fit.values["wn_hz"])
        zeta.append(fit.values["zeta"])
    assert abs(np.median(wn) - 8.0) <= 0.15 and np.all(np.abs(np.array(wn) - 8.0) <= 0.5), wn
    assert abs(np.median(zeta) - 0.3) <= 0.02 and np.all(np.abs(np.array(zeta) - 0.3) <= 0.06), zeta


def test_induction_motor_rr_and_lm_from_identified_models():
    """Closed current loop, corr order 4, horizon 40, N = 2e5, seeds 0..2. Measured errors: Rr −18.1 /
    +0.47 / +0.43 %, Lm −0.33 / −0.34 / +0.03 %. Asserted: |Lm| <= 1 %, |Rr| <= 25 %, median |Rr| <= 5 %."""
    spec = induction_motor().spec
    rr, lm = [], []
    for seed in range(3):
        m = identify(simulate_closed_loop(spec, 200_000, np.random.default_rng(seed)).signals, order=4, horizon=40)
        assert m.ok and frequency_response_error(m, spec.truth) < 0.15
        fit = fit_physical(m, "induction-motor")
        assert fit.success
        rr.append(100 * (fit.values["Rr"] / IM_TRUE["Rr"] - 1))
        lm.append(100 * (fit.values["Lm"] / IM_TRUE["Lm"] - 1))
    assert np.all(np.abs(lm) <= 1.0), lm
    assert np.all(np.abs(rr) <= 25.0) and np.median(np.abs(rr)) <= 5.0, rr


# --- jackknife -----------------------------------------------------------------------------------

JACKKNIFE_SEEDS = range(12)


@pytest.fixture(scope="module")
def jackknifes():
    spec = plant("servo")
    out = {}
    for n in (20_000, 80_000):
        out[n] = [jackknife_physical(simulate_closed_loop(spec, n, np.random.default_rng(seed)).signals,
                                     "second-order", config=CorrConfig(order=2), segments=8, fixed={"delay": 0.0})
                  for seed in JACKKNIFE_SEEDS]
    return out


def test_jackknife_standard_errors_are_positive_and_shrink_with_n(jackknifes):
    """8 segments, seeds 0..3: stderr(wn) 0.20..0.35 Hz at 2e4 -> 0.14..0.17 Hz at 8e4; ζ 0.018..0.043 ->
    0.014..0.024. Asserted over 12 seeds: every free stderr > 0, fixed = 0, mean ratio 2e4/8e4 >= 1.4
    (√4 = 2 expected)."""
    for fits in jackknifes.values():
        for fit in fits:
            assert fit.success and fit.uncertainty == "jackknife over 8 segments (8 used)"
            assert fit.stderr["delay"] == 0.0 and fit.fixed == ("delay",)
            for k in ("gain", "wn_hz", "zeta"):
                assert fit.stderr[k] > 0 and np.isfinite(fit.stderr[k]), fit.stderr
                assert len(fit.replicates[k]) == 8
    for k in ("gain", "wn_hz", "zeta"):
        small = np.mean([f.stderr[k] for f in jackknifes[20_000]])
        large = np.mean([f.stderr[k] for f in jackknifes[80_000]])
        assert small / large >= 1.4, (k, small, large)
    assert all(0.05 <= f.stderr["wn_hz"] <= 1.0 for f in jackknifes[20_000])


def test_jackknife_standard_errors_match_the_monte_carlo_spread(jackknifes):
    """The mean jackknife stderr over 12 seeds is within [0.6, 1.7] x the seeds' standard deviation
    (16-seed measurement: ratios 0.89..1.19 for gain, wn, ζ at both N)."""
    for n, fits in jackknifes.items():
        for k in ("gain", "wn_hz", "zeta"):
            spread = np.std([f.values[k] for f in fits], ddof=1)
            ratio = np.mean([f.stderr[k] for f in fits]) / spread
            assert 0.6 <= ratio <= 1.7, (n, k, ratio)


def test_jackknife_from_correlation_parts_equals_from_signals():
    sig = simulate_closed_loop(plant("servo"), 20_000, np.random.default_rng(7)).signals
    config = CorrConfig(order=2)
    tau0, tau1 = config.lag_window(1, 1, 1)
    parts = segment_correlations(sig, 6, tau0, tau1)
    a = jackknife_physical(parts, "second-order", config=config, fixed={"delay": 0.0})
    b = jackknife_physical(sig, "second-order", config=config, segments=6, fixed={"delay": 0.0})
    for k in ("gain", "wn_hz", "zeta"):
        assert a.values[k] == pytest.approx(b.values[k], rel=1e-9)
        assert a.stderr[k] == pytest.approx(b.stderr[k], rel=1e-6)
    assert a.model is not None and a.model.ok


# --- errors --------------------------------------------------------------------------------------

def test_fit_errors():
    truth = plant("servo").truth
    with pytest.raises(DataShapeError):
        fit_physical(truth, "no-such-template")
    with pytest.raises(DataShapeError):
        fit_physical(truth, "second-order", fixed={"wn": 8.0})
    with pytest.raises(DataShapeError):
        fit_physical(truth, "induction-motor")  # 1x1 model, 2x2 template
    with pytest.raises(DataShapeError):
        fit_physical(Model.failed("insufficient_data", "short", ts=0.005, n_u=1, n_y=1, method="corr"),
                     "second-order")
    with pytest.raises(DataShapeError):
        fit_physical(truth, "second-order", residual="abs")
    assert set(TEMPLATES) >= {"dc-motor", "second-order", "integrator-lag", "induction-motor"}


def test_log_residual_also_recovers_exact_parameters():
    m = from_continuous([[0, 1], [-(2 * np.pi * 5) ** 2, -2 * 0.4 * 2 * np.pi * 5]], [[0], [3 * (2 * np.pi * 5) ** 2]],
                        [[1, 0]], [[0]], 0.002)
    fit = fit_physical(m, "second-order", residual="log", fixed={"delay": 0.0})
    assert fit.values["wn_hz"] == pytest.approx(5.0, rel=1e-6) and fit.values["gain"] == pytest.approx(3.0, rel=1e-6)
