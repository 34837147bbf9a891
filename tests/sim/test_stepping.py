"""The stepping simulator against the batch simulator, and the rate-limited plant's limits."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from servoid.core.lti import from_continuous
from servoid.sim import PLANTS, plant, simulate_closed_loop
from servoid.sim.plants.excitation import FilteredNoiseExcitation, filtered_white_noise
from servoid.sim.plants.stepping import ClosedLoopStepper, LinearPlant, RateLimitedPlant, StreamingLoop


def _relative_gap(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.mark.parametrize("name", sorted(PLANTS))
def test_stepping_equals_batch_on_every_linear_plant(name):
    spec = plant(name)
    data = simulate_closed_loop(spec, 2000, np.random.default_rng(7), excite="both")
    u, y = ClosedLoopStepper(spec).run(data.r1, data.r2, data.output_noise, data.input_noise)
    # The batch simulator filters transfer functions (ss2tf + lfilter): on the ill-conditioned
    # 6-state induction-motor loop that form is the less accurate one, good to ~1e-6.
    tol = 1e-5 if name == "induction-motor" else 1e-9
    assert _relative_gap(u, data.signals.u) < tol
    assert _relative_gap(y, data.signals.y) < tol


def test_feedthrough_algebraic_loop_is_solved_exactly():
    spec = plant("feedthrough")  # D = 0.5 and a PI with feedthrough: u(k) and y(k) depend on each other
    assert spec.truth.d[0, 0] == 0.5 and spec.controller.d[0, 0] != 0
    data = simulate_closed_loop(spec, 500, np.random.default_rng(1))
    u, y = ClosedLoopStepper(spec).run(data.r1, data.r2, data.output_noise, data.input_noise)
    np.testing.assert_allclose(y, data.signals.y, rtol=0, atol=1e-12)


def test_streaming_loop_in_one_block_equals_batch_with_the_same_seed():
    spec = plant("servo")
    batch = simulate_closed_loop(spec, 3000, np.random.default_rng(3))
    block = StreamingLoop(spec, np.random.default_rng(3)).take(3000)
    np.testing.assert_allclose(block.r, batch.signals.r, atol=1e-12)
    np.testing.assert_allclose(block.y, batch.signals.y, atol=1e-9)
    np.testing.assert_allclose(block.u, batch.signals.u, atol=1e-9)


def test_streaming_loop_state_carries_across_blocks():
    # Noise-free, so only the loop's own state can make blocks differ from one long run.
    spec = dataclasses.replace(plant("servo"), output_noise_std=0.0, input_noise_std=0.0)

    def loop():
        excitation = FilteredNoiseExcitation(np.random.default_rng(100), channels=1)
        return StreamingLoop(spec, np.random.default_rng(5), excitation=excitation)

    whole = loop().take(600)
    split = loop()
    parts = [split.take(n) for n in (1, 99, 200, 300)]
    np.testing.assert_allclose(np.concatenate([p.r for p in parts]), whole.r, atol=1e-12)
    np.testing.assert_allclose(np.concatenate([p.y for p in parts]), whole.y, atol=1e-12)
    np.testing.assert_allclose(np.concatenate([p.u for p in parts]), whole.u, atol=1e-12)


def test_filtered_noise_stream_equals_batch_filter():
    blocks = FilteredNoiseExcitation(np.random.default_rng(11), std=2.0, channels=2)
    stream = np.concatenate([blocks.take(n) for n in (5, 1, 300, 694)])
    batch = filtered_white_noise(np.random.default_rng(11), 1000, std=2.0, channels=2)
    np.testing.assert_allclose(stream, batch, atol=1e-12)


def _servo_model(ts=0.005):
    wn = 2 * np.pi * 10
    return from_continuous([[0, 1], [-wn * wn, -1.2 * wn]], [[0], [wn * wn]], [[1, 0]], [[0]], ts, method="truth")


def test_rate_limited_plant_is_its_linear_model_within_the_limits():
    model = _servo_model()
    rng = np.random.default_rng(2)
    u = 0.02 * np.sin(np.arange(400) * 0.05)[:, None] + 0.001 * rng.standard_normal((400, 1))
    limited, linear = RateLimitedPlant(model, travel=0.6, slew_rate=6.0), LinearPlant(model)
    for row in u:
        np.testing.assert_array_equal(limited.output(), linear.output())
        limited.advance(row)
        linear.advance(row)


def test_rate_limited_plant_respects_travel_and_slew_rate():
    model = _servo_model()
    plant_ = RateLimitedPlant(model, travel=0.6, slew_rate=6.0)
    applied = []
    for value in [2.0] * 60 + [-2.0] * 120:
        plant_.advance(np.array([value]))
        applied.append(plant_.applied[0])
    applied = np.array(applied)
    assert np.abs(applied).max() == pytest.approx(0.6)
    assert np.abs(np.diff(applied)).max() <= 6.0 * model.ts + 1e-12
    assert applied[59] == pytest.approx(0.6) and applied[-1] == pytest.approx(-0.6)


def test_rate_limited_plant_refuses_feedthrough():
    model = from_continuous([[-20.0]], [[20.0]], [[1.0]], [[0.5]], 0.005)
    with pytest.raises(ValueError, match="strictly proper"):
        RateLimitedPlant(model, travel=1.0, slew_rate=1.0)
