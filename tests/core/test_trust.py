"""The trust pipeline (docs/trust.md): every failure class gets its status and never ``ok``, well-excited
records stay ``ok``, the band covers the truth at its rate, the structure is found.

Seeded and deterministic; the data are the loops of :mod:`servoid.sim.plants.validation` and the benchmark
plants. Each failure-class test fails if the status says ``ok``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from servoid.core import DataShapeError, Signals, frequency_response_error, identify
from servoid.core.model import Band
from servoid.core.sliding import window_sums
from servoid.core.trust import band_coverage, identify_window, lag_window
from servoid.sim import plant, simulate_closed_loop
from servoid.sim.plants.excitation import log_chirp, square_wave
from servoid.sim.plants.flight import flight_plant, quad_roll_rate
from servoid.sim.plants.validation import HELD_OUT, TUNING, case_data, outer_loop

SERVO = plant("servo")


def servo(n: int, seed: int, excitation=None) -> Signals:
    return simulate_closed_loop(SERVO, n, np.random.default_rng(seed), excitation=excitation).signals


# --- failure classes ------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("tones", [1, 2])
def test_a_few_sinusoids_are_not_persistently_exciting(seed, tones):
    """One sinusoid excites 2 directions, two excite 4: the model would fit any G that matches at the
    tone (it was ``ok`` with a 99.99 % fit and FR error 0.8–7)."""
    t = np.arange(20_000) * SERVO.ts
    r = sum(np.sin(2 * np.pi * f * t) for f in (3.0, 11.0)[:tones])[:, None]
    m = identify(servo(20_000, seed, excitation=r))
    assert m.status == "not_persistently_exciting", (m.status, m.message)
    assert f"excites {2 * tones} independent direction" in m.message or "excites" in m.message


@pytest.mark.parametrize("seed", range(4))
def test_an_output_that_r_does_not_reach_is_output_not_excited(seed):
    """A dead or mis-mapped sensor: y from another run (r reaches u, not y). Measured SNR 0.9–2.4
    (threshold 4; real records: 5–500)."""
    sig = servo(20_000, seed)
    other = servo(20_000, 100 + seed).y
    m = identify(Signals(r=sig.r, u=sig.u, y=other, ts=sig.ts))
    assert m.status == "output_not_excited", (m.status, m.message)
    assert "r does not reach y" in m.message


def test_too_little_data_for_a_fourth_order_servo():
    """300 samples cannot be judged at all (they used to be ``ok``, FR errors 0.4–3). 3 000 can, and
    the model's own band decides: measured on seeds 0–5, 4 are ``uncertain`` (±7.6–13.9 dB, FR errors
    0.2–0.5) and 2 ``ok`` (±4.0 / ±4.5 dB, FR errors 0.15 / 0.30, the truth inside the band at 100 /
    98 % of its frequencies): never ``ok`` with a band that misses the truth."""
    spec = plant("servo-resonant")
    for seed in range(3):
        m = identify(simulate_closed_loop(spec, 300, np.random.default_rng(seed)).signals)
        assert m.status == "insufficient_data", (seed, m.status, m.message)
    statuses = []
    for seed in range(6):
        m = identify(simulate_closed_loop(spec, 3000, np.random.default_rng(seed)).signals)
        statuses.append(m.status)
        if m.ok:
            assert band_coverage(m.uncertainty, spec.truth) >= 0.9, seed
    assert statuses.count("uncertain") >= 3, statuses


@pytest.mark.parametrize("horizon", [None, 10])
def test_a_record_in_25_sample_pieces_is_segments_too_short(horizon):
    """A lossy link: no pair spans more than 24 lags, yet the lag window reaches 39 (or more)."""
    sig = servo(20_000, 0)
    pieces = Signals(r=sig.r, u=sig.u, y=sig.y, ts=sig.ts, segments=np.arange(20_000) // 25)
    m = identify(pieces, horizon=horizon)
    assert m.status == "segments_too_short", (m.status, m.message)
    assert "800 segments of 25 samples" in m.message


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("inner", [0.0, 0.3])
def test_a_reference_that_reacts_to_the_output_is_not_exogenous(seed, inner):
    """The rate setpoint of an attitude loop (hover: all of r is feedback of the noise; with a small
    extra excitation, part of it is). The model is biased (FR error 0.5–1.1 measured)."""
    m = identify(outer_loop(20_000, seed, inner_excitation=inner))
    assert m.status == "reference_not_exogenous", (m.status, m.message)
    assert "r reacts to the measured output" in m.message
    assert m.order > 0  # kept for inspection, not for use


@pytest.mark.parametrize("kind", ["square", "noise", "chirp"])
def test_exogenous_excitations_are_not_flagged_as_feedback(kind):
    """No false alarm of the feedback test on the quadrotor rate loop with each flight-stack
    excitation (square wave: PX4 autotune, chirp: ArduPilot SystemID)."""
    spec = quad_roll_rate().spec
    n = 20_000
    exc = {"square": square_wave(n, spec.ts, period_s=1.0, amplitude=0.7),
           "chirp": log_chirp(n, spec.ts, f_start_hz=0.5, f_stop_hz=40, amplitude=0.7), "noise": None}[kind]
    for seed in range(3):
        m = identify(simulate_closed_loop(spec, n, np.random.default_rng(seed), excitation=exc).signals)
        assert m.status != "reference_not_exogenous", (seed, m.message)
        assert m.info["feedback_z"] < m.info["feedback_z_limit"] or abs(m.info["feedback_correlation"]) < 0.03


# --- what stays ok, and how good it is -------------------------------------------------------------

def test_well_excited_unseen_loops_are_ok_and_within_their_band():
    """Held-out loops (not used to tune anything) at 80 000 samples: ``ok``, close to the truth, the
    truth inside the band at most frequencies."""
    for name in ("tilt-servo", "esc-2khz"):
        spec = HELD_OUT[name]()
        m = identify(case_data(spec, 80_000, 0).signals)
        assert m.ok, (name, m.message)
        assert frequency_response_error(m, spec.truth) < 0.2, name  # measured 0.13 / 0.01
        assert band_coverage(m.uncertainty, spec.truth) >= 0.9, name


@pytest.mark.parametrize("seed", [7301, 7306])
def test_an_integrating_loop_its_data_do_not_pin_down_at_low_frequency_is_uncertain(seed):
    """The quadrotor rate axis (an integrator behind a motor lag) under filtered-noise excitation, 20 s: the
    fit puts the integrator at ≈ 0.99 and is off below 2 Hz, where the response is largest; its median band
    width (from 7 Hz up, where the lag window spans a period) looks fine. The response's standard error as a
    whole says it is not pinned down (docs/trust.md §4, "The response as a whole"; measured 0.58 and 0.60:
    before, both were ``ok`` at FR errors 0.39 and 0.60). The same axis under a square wave is ``ok``."""
    spec = plant("quad-roll-rate")
    sig = simulate_closed_loop(spec, 5000, np.random.default_rng(seed)).signals
    m = identify_window(window_sums(sig, *lag_window(1, 1, 1), blocks=20))
    assert m.status == "uncertain" and "response as a whole" in m.message, m.message
    assert m.uncertainty.relative_se > 0.3 and m.uncertainty.width_db < 6.0, m.uncertainty.relative_se
    assert frequency_response_error(m.with_(status="ok"), spec.truth) > 0.3  # the rejection is right

    good = identify_window(window_sums(case_data(spec, 5000, 12, "square").signals, *lag_window(1, 1, 1), blocks=20))
    assert good.ok, good.message
    assert good.uncertainty.relative_se < 0.1 and frequency_response_error(good, spec.truth) < 0.1  # 0.03, 0.05
    assert Band.from_dict(good.uncertainty.to_dict()).relative_se == pytest.approx(good.uncertainty.relative_se)


def test_the_structure_chosen_is_one_whose_band_can_be_judged():
    """The rate axis under PX4's square wave (docs/trust.md §3, "Judgeable"): the simplest candidate within one
    standard error was horizon 6, whose lag window resolves only frequencies where the integrator's gain is more
    than 40 dB below its peak — nothing to judge the band on (``±inf``, ``uncertain``, FR 0.15). The search now
    takes the simplest close candidate whose band can be judged: horizon 11, order 3, ``ok``, FR 0.08."""
    fp = flight_plant("quad-roll-rate")
    blk = fp.loop(np.random.default_rng(1)).take(5000)  # 20 s at 250 Hz
    sig = Signals(r=blk.r, u=blk.u, y=blk.y, ts=fp.spec.truth.ts)
    m = identify_window(window_sums(sig, *lag_window(1, 1, 1), blocks=20))
    assert m.ok and np.isfinite(m.uncertainty.width_db), m.message
    assert frequency_response_error(m, fp.spec.truth) < 0.12


def test_band_coverage_is_calibrated_and_not_vacuous():
    """The simultaneous 95 % band (docs/trust.md, "Calibration"): on 6 seeded records of a resonant
    servo (tuning set), each ok model's band holds the truth at >= 80 % of its frequencies and on
    average >= 90 % (measured: mean 0.95, min 0.82 over 10 seeds); the band is bounded (median
    half-width <= 4 dB) and not vacuous (a plant 40 % stronger falls outside it)."""
    spec = TUNING["resonant-2ms"]()
    covers, widths, stronger = [], [], []
    louder = dataclasses.replace(spec.truth, b=spec.truth.b * 1.4)
    for seed in range(6):
        m = identify(case_data(spec, 20_000, seed).signals)
        if not m.ok:
            continue
        covers.append(band_coverage(m.uncertainty, spec.truth))
        widths.append(m.uncertainty.width_db)
        stronger.append(band_coverage(m.uncertainty, louder))
    assert len(covers) >= 5, covers
    assert min(covers) >= 0.8 and np.mean(covers) >= 0.9, covers
    assert np.median(widths) <= 4.0, widths
    assert max(stronger) <= 0.5, stronger


def test_automatic_structure_is_close_to_the_best_fixed_one():
    """A fast-sampled resonant servo (4 states at 500 Hz: the old default f = 10 spans 20 ms and fails,
    FR error 0.6): the chosen structure's median error over 4 seeds is within 1.3x of the best fixed
    (horizon, order) of the sweep on the same seeds (benchmarks/bench_trust.py covers all loops)."""
    from servoid.core.model import Model
    from servoid.core.sliding import window_sums
    from servoid.core.subspace import fit_order, project
    from servoid.core.trust import HORIZONS, lag_window

    spec = TUNING["resonant-2ms"]()
    auto, sweeps, old = [], [], []
    for seed in range(4):
        sig = case_data(spec, 20_000, seed).signals
        auto.append(frequency_response_error(identify(sig).with_(status="ok"), spec.truth))
        old.append(frequency_response_error(identify(sig, trust=None), spec.truth))
        full = window_sums(sig, *lag_window(1, 1, 1), blocks=1).correlations()
        errors = {}
        for f in HORIZONS:
            proj = project(full, f)
            for n in range(1, min(f, 9)):
                fit = fit_order(proj, n)
                errors[(f, n)] = frequency_response_error(Model(fit.a[0], fit.b[0], fit.c[0], fit.d[0], sig.ts),
                                                          spec.truth)
        sweeps.append(errors)
    best = min(np.median([s[k] for s in sweeps]) for k in sweeps[0])
    assert np.median(auto) <= 1.3 * best, (np.median(auto), best)
    assert np.median(old) > 3 * np.median(auto)


def test_identify_options_are_checked():
    sig = servo(5000, 0)
    with pytest.raises(DataShapeError, match="smaller than the largest horizon"):
        identify(sig, order=50)
    with pytest.raises(DataShapeError, match="horizon must be an integer >= 2"):
        identify(sig, horizon=1)


@pytest.mark.parametrize("seed", [3, 4])
def test_the_trackers_predictor_gives_the_prediction_error_of_its_definition(seed):
    """``Predictor`` (the model's part made once) equals the residual of step 4 written out: the held-out
    error of the model on the window with the initial state fitted by least squares, on a window it was
    fitted on and on one of another seed."""
    from servoid.core.sliding import window_sums
    from servoid.core.trust import Predictor, _as_fit, _held_out_errors, lag_window, window_length

    model = identify(servo(20_000, seed))
    assert model.ok, model.message
    lo, hi = lag_window(1, 1, 1)
    f = model.structure.horizon
    for data in (servo(20_000, seed), servo(20_000, seed + 100)):
        corr = window_sums(data, lo, hi, blocks=4).correlations()
        k = slice(-f - corr.tau0, -f - corr.tau0 + window_length(f, 1, 1, 1))
        pair = (corr.r_ur[k][None], corr.r_yr[k][None])
        want = float(_held_out_errors(_as_fit(model, 1), pair, pair)[0]) / float(np.sum(pair[1] ** 2))
        got = Predictor.of(model, 1).error(corr)
        assert 0 < want < 1
        assert got == pytest.approx(want, rel=1e-6)


def test_a_reused_structure_keeps_the_band_over_the_structures_its_search_could_not_tell_apart():
    """The band spans the candidates the held-out data could not tell from the chosen one (docs/trust.md §4) —
    also where the service reuses a structure searched on an earlier window: a bias a reused structure picks up
    on new data then widens the band instead of hiding in it (docs/trust.md §7)."""
    from servoid.core.model import Model
    from servoid.core.sliding import window_sums
    from servoid.core.trust import identify_window, lag_window
    from servoid.sim.plants.fleet import fleet_plants

    spec = fleet_plants()[1]  # the rate axis: a search finds several equally good structures
    lo, hi = lag_window(1, 1, 1)
    first, later = (window_sums(simulate_closed_loop(spec, 20_000, np.random.default_rng(seed)).signals, lo, hi,
                                blocks=20) for seed in (1, 2))
    searched = identify_window(first)
    chosen = (searched.structure.horizon, searched.structure.order)
    close = [(c.horizon, c.order) for c in searched.structure.candidates if c.close and (c.horizon, c.order) != chosen]
    assert len(close) >= 3, close  # measured: 13
    reused = identify_window(later, structure=searched.structure)
    assert reused.structure.selection == "reused"
    assert reused.uncertainty.method.endswith(f"spanning {len(close)} equally good structure(s)")
    u = reused.uncertainty
    for f, n in close:  # each of them, fitted on the later window, lies inside the band there
        alt = identify_window(later, horizon=f, order=n).uncertainty.mag_db
        assert np.all((alt >= u.mag_db_lo - 1e-9) & (alt <= u.mag_db_hi + 1e-9)), (f, n)
    alone = identify_window(later, horizon=chosen[0], order=chosen[1])  # the same fit, its own jackknife only
    assert u.width_db > alone.uncertainty.width_db
    back = Model.from_json(reused.to_json())
    assert [c.close for c in back.structure.candidates] == [c.close for c in reused.structure.candidates]


def test_a_reused_structure_is_scored_over_its_search_lags_and_a_stale_one_shows_it():
    """A judgement at a reused structure also scores it over the lags its search scored it on (docs/trust.md
    §7): on the search's own window the ratio to the search's score (``info.score_ratio``) is 1 exactly. On the
    2 kHz rate axis (the benchmarks' held-out rate-2k-d2.5, seed 131) the structure searched on the window ending
    at 49 s fits the window ending at 71 s with an FR error of 1.03 and a band that holds the truth at 43 % of
    its frequencies; only the score ratio says that the structure went stale (measured: 4.96; the service
    searches at once above 2.5), and a search of that window finds a model close to the truth."""
    from servoid.core.physical import template_model
    from servoid.core.sliding import window_sums
    from servoid.core.trust import identify_window, lag_window
    from servoid.sim import Controller, PlantSpec

    ts, gain, tau = 0.0005, 120.0, 0.015
    truth = template_model("integrator-lag", {"gain": gain, "tau": tau, "delay": 2.5 * ts}, ts)
    kp = 0.3 / (gain * tau)
    spec = PlantSpec("rate-2k-d2.5", "rate axis, 2.5-sample delay, 2 kHz", truth, Controller.pi(kp, kp * ts),
                     output_noise_std=0.05, output_noise_pole=0.95, input_noise_std=0.01, excitation_std=4.0)
    data = simulate_closed_loop(spec, 240_000, np.random.default_rng(131)).signals  # 120 s, as the benchmark
    lo, hi = lag_window(1, 1, 1)

    def window(end_s: int):
        return window_sums(data[(end_s - 20) * 2000:end_s * 2000], lo, hi, blocks=20)

    earlier, later = window(50), window(72)
    searched = identify_window(earlier)
    assert identify_window(earlier, structure=searched.structure).info["score_ratio"] == pytest.approx(1.0, abs=1e-12)
    reused = identify_window(later, structure=searched.structure)
    assert reused.ok and (reused.structure.horizon, reused.structure.order) == (22, 2)
    assert frequency_response_error(reused, truth) > 0.9 and band_coverage(reused.uncertainty, truth) < 0.5
    assert reused.info["score_ratio"] > 4.0
    fresh = identify_window(later)
    assert fresh.ok and frequency_response_error(fresh, truth) < 0.3


@pytest.mark.parametrize("gaps", [False, True])
def test_a_judgement_is_the_same_with_its_replicates_at_every_lag_of_the_window(monkeypatch, gaps):
    """A judgement makes its replicates at the lags of the horizons it judges only (``lags_of``; at a reused
    structure a fraction of the window's, docs/resources.md): searched, reused and with a template, the model is
    the one replicates at every lag of the window give, to the last digit of its JSON (with gaps: segments whose
    first pieces are shorter than the lag reach)."""
    import servoid.core.trust as trust
    from servoid.core.sliding import WindowSums
    from servoid.sim.plants.fleet import fleet_plants

    lo, hi = lag_window(1, 1, 1)
    spec = fleet_plants()[0]  # the ESC
    sig = simulate_closed_loop(spec, 20_000, np.random.default_rng(3)).signals
    if gaps:
        sig = dataclasses.replace(sig, segments=np.arange(20_000) // 1_700)
    window = window_sums(sig, lo, hi, blocks=20)

    def fresh() -> WindowSums:
        return WindowSums(window.pieces, window.tau0, window.tau1, window.layout, window.ts, window._total)

    searched = identify_window(fresh())
    assert searched.ok and trust.lags_of((searched.structure.horizon,), 1, 1, 1)[1] < hi  # fewer lags reused
    kinds = {"searched": {}, "reused": {"structure": searched.structure}, "template": {"template": "auto"}}
    restricted = {k: identify_window(fresh(), **kw).to_json(identified_at=0.0) for k, kw in kinds.items()}
    monkeypatch.setattr(trust, "lags_of", lambda *args: (lo, hi))
    every_lag = {k: identify_window(fresh(), **kw).to_json(identified_at=0.0) for k, kw in kinds.items()}
    assert restricted == every_lag
