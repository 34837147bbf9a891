"""A model is not `ok` where it responds before the data do (docs/trust.md §10)."""

from __future__ import annotations

import dataclasses

import numpy as np

from servoid.core import frequency_response_error, identify
from servoid.core.correlation import correlations
from servoid.core.model import Model
from servoid.core.trust import TrustConfig, _arx_impulse, _markov, response_onset
from servoid.sim.plants.unseen import random_loop

SQUARE_LOOP = 7235  # a 4 ms first-order loop, 2 samples of delay on top of the plant's one, under a 1 s square wave


def _taps_model(taps: np.ndarray, ts: float) -> Model:
    """A model whose impulse response is ``0, taps[0], taps[1], …`` (a shift register)."""
    n = taps.size
    return Model(np.eye(n, k=-1), np.eye(n, 1), taps[None, :], np.zeros((1, 1)), ts)


def test_the_correlation_arx_reads_the_delay_and_the_first_taps_from_a_square_wave():
    loop = random_loop(SQUARE_LOOP)
    assert loop.excitation == "square" and loop.kind == "first-order"
    corr = correlations(loop.data(20_000).signals, -6, 179)
    data = _arx_impulse(corr, 8)
    truth = _markov(loop.spec.truth, 8)[:, 0, 0]
    assert np.all(truth[:3] == 0.0) and truth[3] > 0.5
    assert np.abs(data - truth).max() < 0.05 * truth.max(), (data, truth)


def test_a_model_that_responds_inside_the_delay_is_uncertain_and_the_same_loop_under_noise_is_ok():
    loop = random_loop(SQUARE_LOOP)
    signals = loop.data(20_000).signals
    square = identify(signals)
    assert square.status == "uncertain"
    assert square.info["onset_sample"] < 3 and square.info["data_at_onset"] < 0.1
    assert "data show a delay" in square.message and "--order" in square.message
    # what it would have published without the rule: a model wrong across its band
    unchecked = identify(signals, trust=TrustConfig(min_data_at_onset=0.0))
    assert unchecked.ok and frequency_response_error(unchecked, loop.spec.truth) > 0.3
    noisy = identify(dataclasses.replace(loop, excitation="noise").data(20_000).signals)
    assert noisy.ok and noisy.info["onset_sample"] == 3 and noisy.info["data_at_onset"] > 0.9
    assert frequency_response_error(noisy, loop.spec.truth) < 0.05


def test_the_onset_is_read_for_single_input_single_output_models_only():
    loop = random_loop(SQUARE_LOOP)
    corr = correlations(loop.data(4_000).signals, -6, 179)
    truth = loop.spec.truth
    found = response_onset(truth, corr)
    assert found["onset_sample"] == 3 and found["data_at_onset"] > 0.5
    wide = dataclasses.replace(truth, b=np.hstack([truth.b, truth.b]), d=np.zeros((1, 2)))
    assert response_onset(wide, corr) == {}
    assert response_onset(truth, corr.at(-6, 10)) == {"onset_sample": 3}  # too few lags for the fit


def test_an_onset_past_the_arx_taps_is_reported_and_not_judged():
    """An onset later than the ARX's numerator taps is no delay it reads (docs/trust.md §10: the demo's integrating
    axis, whose order-3 model grows to the end of the lags)."""
    loop = random_loop(SQUARE_LOOP)
    corr = correlations(loop.data(4_000).signals, -6, 179)
    late = 15
    shift = _taps_model(np.eye(1, late, late - 1)[0], loop.spec.ts)
    assert np.argmax(np.abs(_markov(shift, 20)[:, 0, 0])) == late
    assert response_onset(shift, corr) == {"onset_sample": late}


def test_a_small_early_tap_is_no_onset_and_a_large_one_is_judged_against_the_data():
    """A tap at 0.3 of the peak before the truth's first (a fractional delay smears so) leaves the onset where the
    data respond; one at 0.6 (a delay mimicked by a zero outside the unit circle) is the onset, and the data are
    quiet there."""
    loop = random_loop(SQUARE_LOOP)
    corr = correlations(loop.data(20_000).signals, -6, 179)
    taps = _markov(loop.spec.truth, 60)[1:, 0, 0]  # samples 1 … 59; the truth's first response is at sample 3
    peak = np.abs(taps).max()
    smeared, early = taps.copy(), taps.copy()
    smeared[1] = 0.3 * peak
    early[0] = -0.6 * peak
    at_truth = response_onset(_taps_model(smeared, loop.spec.ts), corr)
    assert at_truth["onset_sample"] == 3 and at_truth["data_at_onset"] > 0.5
    inside = response_onset(_taps_model(early, loop.spec.ts), corr)
    assert inside["onset_sample"] == 1 and inside["data_at_onset"] < 0.1
