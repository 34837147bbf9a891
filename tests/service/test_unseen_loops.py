"""The unseen loops of the trust study (servoid.sim.plants.unseen, benchmarks/unseen_loops.py; docs/trust.md §9)."""

from __future__ import annotations

import dataclasses
from collections import Counter

import numpy as np

from servoid.core.sliding import window_sums
from servoid.core.trust import extrapolated, identify_window, lag_window, responds_early
from servoid.service.pipeline import Pipeline, PipelineConfig
from servoid.sim.plants.unseen import (EXCITATIONS, KINDS, MAX_CLOSED_LOOP_RADIUS, closed_loop_radius,
                                       random_loop)
from service_helpers import load_script, to_batches


def test_a_seed_draws_the_same_loop_and_the_same_data_every_time():
    first, again = random_loop(7013), random_loop(7013)
    assert (first.kind, first.excitation, first.params) == (again.kind, again.excitation, again.params)
    a, b = first.data(2_000).signals, again.data(2_000).signals
    assert np.array_equal(a.r, b.r) and np.array_equal(a.u, b.u) and np.array_equal(a.y, b.y)
    assert random_loop(7014).params != first.params


def test_every_drawn_loop_settles_and_unstable_draws_are_refused():
    drawn = {seed: random_loop(seed) for seed in range(7000, 7400)}
    refused = [seed for seed, loop in drawn.items() if loop is None]
    assert refused, "the draws must include loops the stability check refuses"
    loops = [loop for loop in drawn.values() if loop is not None]
    assert all(closed_loop_radius(loop.spec.truth, loop.spec.controller) <= MAX_CLOSED_LOOP_RADIUS for loop in loops)
    assert set(Counter((loop.kind, loop.excitation) for loop in loops)) == {(k, e) for k in KINDS for e in EXCITATIONS}
    for loop in loops[:12]:
        y = loop.data(4_000).signals.y
        assert np.isfinite(y).all() and np.abs(y).max() < 1e3


def test_a_square_wave_loop_is_excited_by_two_levels_and_a_chirp_by_many():
    square = next(random_loop(s) for s in range(7000, 7100) if random_loop(s) and random_loop(s).excitation == "square")
    chirp = next(random_loop(s) for s in range(7000, 7100) if random_loop(s) and random_loop(s).excitation == "chirp")
    assert len(np.unique(square.data(3_000).signals.r)) == 2
    assert len(np.unique(chirp.data(3_000).signals.r)) > 100


def test_the_benchmark_judges_a_loop_as_the_cli_and_the_service_would():
    """benchmarks/unseen_loops.py on one loop whose `ok` model is right: both verdicts `ok`, a small error, a band
    that holds the truth; a refused seed gives no row."""
    bench = load_script("benchmarks", "unseen_loops")
    row = bench.run_seed(7002, 20_000)  # a first-order loop under filtered noise
    assert row["status"] == "ok" and row["service_ok"]
    assert row["fr_error"] < 0.1 and row["coverage"] > 0.9
    assert bench.run_seed(7375, 1_000) is None
    s = bench.summary([row, {**row, "fr_error": 0.5, "service_ok": False}])
    assert (s["ok"], s["wrong"], s["service_ok"], s["service_wrong"]) == (2, 1, 1, 0)


def test_a_judgement_uncertain_for_r_s_reach_asks_for_no_search_of_its_window():
    """A reused structure's judgement that is `uncertain` because r does not reach far enough (docs/trust.md §9) is
    not followed by a search of the same window: a search changes the structure, not r's reach. One uncertain for
    another reason still is (docs/trust.md §7, "Stale structures, and a search at once")."""
    loop = random_loop(7134)  # 2 ms, a first-order plant; its square wave reaches up to 121 of 250 Hz
    sig = loop.data(20_000).signals
    window = window_sums(sig, *lag_window(1, 1, 1), blocks=20)
    reused = identify_window(window, structure=identify_window(window).structure)
    assert reused.status == "uncertain" and extrapolated(reused)
    pipeline = Pipeline(PipelineConfig(window_s=20.0, update_s=1.0))
    pipeline.on_batch(to_batches(sig, "v", "a", 250)[0], now=0.0)
    stream = pipeline._streams[("v", "a")]
    assert not stream._search_may_help(reused)
    assert stream._search_may_help(dataclasses.replace(reused, info={**reused.info, "unexcited_share": 0.0}))


def test_a_judgement_uncertain_for_responding_inside_the_delay_asks_for_a_search_of_its_window():
    """A reused structure's judgement that is `uncertain` because the model responds where the data show a delay
    (docs/trust.md §10) is followed by a search of the same window: another structure may hold the delay."""
    loop = random_loop(7235)  # 4 ms, a first-order plant with 2 samples of delay under a square wave
    sig = loop.data(20_000).signals
    window = window_sums(sig, *lag_window(1, 1, 1), blocks=20)
    reused = identify_window(window, structure=identify_window(window).structure)
    assert reused.status == "uncertain" and responds_early(reused) and not extrapolated(reused)
    pipeline = Pipeline(PipelineConfig(window_s=20.0, update_s=1.0))
    pipeline.on_batch(to_batches(sig, "v", "a", 250)[0], now=0.0)
    assert pipeline._streams[("v", "a")]._search_may_help(reused)
