"""A model is not `ok` where most of its response lies beyond the frequencies r excites (docs/trust.md §9)."""

from __future__ import annotations

import dataclasses

import numpy as np

from servoid.core import frequency_response_error, identify
from servoid.core.correlation import correlations
from servoid.core.judge import UNEXCITED_DB, reference_spectrum_db
from servoid.core.lti import frequency_grid
from servoid.core.signals import Signals
from servoid.sim.plants.excitation import log_chirp
from servoid.sim.plants.unseen import random_loop

CHIRP_LOOP = 7080  # a 1 kHz first-order loop with a 3-sample delay under a 0.5–40 Hz log chirp


def test_a_chirp_reaches_the_frequencies_it_sweeps_and_white_noise_every_frequency(rng):
    ts, n = 0.001, 20_000
    f = frequency_grid(ts)
    for r, reach in ((log_chirp(n, ts, f_start_hz=0.5, f_stop_hz=40.0), (35.0, 60.0)),
                     (rng.standard_normal((n, 1)), (0.95 * f[-1], f[-1]))):
        sig = np.hstack([r, r, r])  # r, u, y: only R_rr is read
        corr = correlations(Signals(r=sig[:, :1], u=sig[:, 1:2], y=sig[:, 2:], ts=ts), -45, 179)
        db = reference_spectrum_db(corr)
        top = f[db >= -UNEXCITED_DB].max()
        assert reach[0] <= top <= reach[1], top
        assert db.max() == 0.0


def test_a_model_extrapolated_beyond_a_chirp_is_uncertain_and_the_same_loop_under_noise_is_ok():
    loop = random_loop(CHIRP_LOOP)
    assert loop.excitation == "chirp" and loop.params["delay"] == 3 * loop.spec.ts
    chirped = identify(loop.data(20_000).signals)
    assert chirped.status == "uncertain"
    assert chirped.info["unexcited_share"] > 0.15 and chirped.info["excited_hz"][1] < 60.0
    assert "does not reach" in chirped.message and "chirp up to a higher frequency" in chirped.message
    # what it would have published: a model wrong above 40 Hz, where the chirp never went
    assert frequency_response_error(chirped.with_(status="ok"), loop.spec.truth) > 0.3
    noisy = identify(dataclasses.replace(loop, excitation="noise").data(20_000).signals)
    assert noisy.ok and noisy.info["unexcited_share"] < 0.05
    assert frequency_response_error(noisy, loop.spec.truth) < 0.05
