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
    shift = Model(np.eye(late, k=-1), np.eye(late, 1), np.eye(1, late, late - 1), np.zeros((1, 1)), loop.spec.ts)
    assert np.argmax(np.abs(_markov(shift, 20)[:, 0, 0])) == late
    assert response_onset(shift, corr) == {"onset_sample": late}
