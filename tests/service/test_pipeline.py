"""The streaming pipeline against batch identification on the same samples (no bus, no viewer)."""

from __future__ import annotations

from itertools import zip_longest

import numpy as np
import pytest

from servoid.core import DataShapeError, Signals, frequency_response_error
from servoid.core.correlation import correlations
from servoid.core.lti import from_continuous, pole_summary
from servoid.core.sliding import window_sums
from servoid.core.trust import DEFAULT_TRUST, IdentifyOptions, identify_window
from servoid.core.wire import SampleBatch
from servoid.service.pipeline import WAITING_S, Pipeline, PipelineConfig, SearchBudget, is_marginal
from servoid.core.windows import sub_block_of, sub_blocks
from servoid.sim import Controller, PlantSpec, plant, simulate_closed_loop
from servoid.sim.plants.fleet import fleet_plants

from service_helpers import to_batches

EXACT = 1e-9


def servo_data(n: int, seed: int, spec: PlantSpec | None = None) -> Signals:
    return simulate_closed_loop(spec or plant("servo"), n, np.random.default_rng(seed)).signals


def fast_servo() -> PlantSpec:
    """A different actuator: ωn = 2π·15 rad/s, ζ = 0.6 (the servo benchmark is 8 Hz, ζ = 0.3)."""
    wn, zeta = 2 * np.pi * 15, 0.6
    truth = from_continuous([[0, 1], [-wn * wn, -2 * zeta * wn]], [[0], [wn * wn]], [[1, 0]], [[0]], 0.005,
                            method="truth")
    return PlantSpec("fast-servo", "15 Hz, zeta 0.6", truth, Controller.pi(0.8, 0.05))


#: Every update judged and its structure searched, as ``servoid identify`` does on one window.
JUDGED_EVERY_UPDATE = {"structure_every": 1, "judge_every": 1, "searches_per_s": None}


def run(pipeline: Pipeline, batches: list[SampleBatch]):
    updates = []
    for k, b in enumerate(batches):
        updates += pipeline.on_batch(b, now=float(k)).models
    return updates, pipeline.status(batches[-1].vehicle, batches[-1].actuator)


def window_signals(signals: Signals, t_us: np.ndarray, update, segments: np.ndarray | None = None,
                   keep: np.ndarray | None = None) -> tuple[Signals, np.ndarray]:
    """The samples of a model's window, as a batch ``Signals`` (with the segment labels given), and their times."""
    ts_us = signals.ts * 1e6
    inside = (t_us >= round(update.window.start * 1e6)) & (t_us < round(update.window.end * 1e6) - ts_us / 2)
    if keep is not None:
        inside &= keep
    seg = None if segments is None else segments[inside]
    return (Signals(r=signals.r[inside], u=signals.u[inside], y=signals.y[inside], ts=signals.ts, segments=seg),
            t_us[inside])


def batch_identify(window: tuple[Signals, np.ndarray], config: PipelineConfig, options=IdentifyOptions(), point=None):
    """What ``servoid identify`` computes on the same samples cut at the same blocks of vehicle time."""
    sig, t = window
    sub = sub_blocks(config.window_blocks)
    piece = sub_block_of(t, config.update_us, sub)
    edges = np.r_[0, np.flatnonzero(np.diff(piece)) + 1, len(t)]
    lo, hi = options.lag_window(sig.r.shape[1], sig.u.shape[1], sig.y.shape[1])
    return identify_window(window_sums(sig, lo, hi, edges=edges), order=options.order, horizon=options.horizon,
                           point=point)


def assert_same_model(streamed, batch_model, status: str | None = "ok"):
    """Same verdict, structure and (when there is one) model, band and fit, to rounding — except that the service
    never calls a marginal model (band wider than half the usable width) ok."""
    expected = "uncertain" if batch_model.ok and is_marginal(batch_model, DEFAULT_TRUST) else batch_model.status
    assert streamed.status == expected and (status is None or streamed.status == status), \
        (streamed.status, batch_model.status, streamed.message)
    assert streamed.order == batch_model.order
    if streamed.structure is not None:
        assert (streamed.structure.horizon, streamed.structure.order) == (batch_model.structure.horizon,
                                                                          batch_model.structure.order)
    if streamed.order:
        np.testing.assert_allclose(streamed.poles(), batch_model.poles(), rtol=0, atol=EXACT)
        assert frequency_response_error(streamed.with_(status="ok"), batch_model.with_(status="ok")) < EXACT
        np.testing.assert_allclose(streamed.uncertainty.mag_db_hi, batch_model.uncertainty.mag_db_hi, atol=1e-6)
        assert streamed.fit["holdout_fit_pct"] == pytest.approx(batch_model.fit["holdout_fit_pct"], abs=1e-6)


def test_sliding_windows_equal_batch_identify_on_the_same_samples(rng):
    data = servo_data(12_000, seed=1)
    sizes = rng.integers(1, 300, size=400)
    batches = to_batches(data, "uav1", "roll", sizes)
    config = PipelineConfig(window_s=20.0, update_s=4.0, **JUDGED_EVERY_UPDATE)
    updates, status = run(Pipeline(config), batches)
    t_us = 5000 * np.arange(data.n_samples)
    assert [u.block for u in updates] == list(range(15))
    assert updates[-1].window.samples == 4000 and status.counters["models"] == 15
    for u in updates[2:]:
        assert_same_model(u.model, batch_identify(window_signals(data, t_us, u), config), status=None)
    # 20 s of this servo (4000 samples) are too few for a usable model; the full window says so.
    assert updates[-1].model.status == "uncertain"


def test_windows_do_not_depend_on_how_batches_are_cut(rng):
    data = servo_data(6000, seed=2)
    a, _ = run(Pipeline(PipelineConfig(window_s=10.0, update_s=2.0)), to_batches(data, "v", "a", 50))
    b, _ = run(Pipeline(PipelineConfig(window_s=10.0, update_s=2.0)),
               to_batches(data, "v", "a", rng.integers(1, 700, size=200)))
    assert [u.window for u in a] == [u.window for u in b]
    for ua, ub in zip(a[1:], b[1:]):
        assert_same_model(ua.model, ub.model, status=None)


def test_mimo_window_equals_batch():
    spec = plant("mimo2x2")
    data = servo_data(8000, seed=3, spec=spec)
    options = IdentifyOptions(order=4)
    config = PipelineConfig(window_s=20.0, update_s=10.0, identification=options, **JUDGED_EVERY_UPDATE)
    updates, _ = run(Pipeline(config), to_batches(data, "uav1", "pair", 333))
    t_us = 5000 * np.arange(data.n_samples)
    last = updates[-1]
    assert last.window.samples == 4000
    assert_same_model(last.model, batch_identify(window_signals(data, t_us, last), config, options), status=None)


def dominant_hz(model) -> float:
    return max(pole_summary(model), key=lambda p: abs(p.z)).natural_frequency_hz


def test_sliding_window_forgets_the_old_plant():
    slow, fast = plant("servo"), fast_servo()  # 8 Hz, then 15 Hz
    first, second = servo_data(32_000, seed=4, spec=slow), servo_data(32_000, seed=5, spec=fast)
    both = Signals(r=np.vstack([first.r, second.r]), u=np.vstack([first.u, second.u]),
                   y=np.vstack([first.y, second.y]), ts=first.ts)
    updates, _ = run(Pipeline(PipelineConfig(window_s=80.0, update_s=20.0, identification=IdentifyOptions(order=2))),
                     to_batches(both, "uav1", "roll", 500))
    by_end = {round(u.window.end): u.model for u in updates}
    before, after = by_end[160], by_end[320]  # the switch is at 160 s; a window holds 80 s
    assert before.ok and after.ok, (before.message, after.message)
    assert frequency_response_error(before, slow.truth) < 0.3 < 0.5 < frequency_response_error(before, fast.truth)
    assert frequency_response_error(after, fast.truth) < 0.3 < 0.5 < frequency_response_error(after, slow.truth)
    assert dominant_hz(before) == pytest.approx(8.0, rel=0.1) and dominant_hz(after) == pytest.approx(15.0, rel=0.1)


def test_lost_batch_starts_a_new_segment_and_is_counted():
    data = servo_data(8000, seed=6)
    batches = to_batches(data, "uav1", "roll", 100)
    lost = 37
    kept = [b for b in batches if b.seq != lost]
    config = PipelineConfig(window_s=40.0, update_s=40.0)
    updates, status = run(Pipeline(config), kept)
    assert status.counters["lost_batches"] == 1 and status.counters["seq_gaps"] == 1
    assert status.counters["segments"] == 2
    (update,) = updates
    assert update.window.segments == 2 and update.window.samples == 7900
    t_us = 5000 * np.arange(data.n_samples)
    segments = (np.arange(data.n_samples) >= (lost + 1) * 100).astype(int)
    keep = (np.arange(data.n_samples) // 100) != lost
    expected = batch_identify(window_signals(data, t_us, update, segments, keep), config)
    assert_same_model(update.model, expected, status=None)
    # A window that spanned the gap as if it were not there would differ.
    spanning = batch_identify(window_signals(data, t_us, update, None, keep), config)
    assert update.model.order == 0 or np.abs(update.model.poles() - spanning.poles()).max() > 1e-6


def test_forgetting_equals_weighted_batch_correlations():
    data = servo_data(9000, seed=7)
    lam = 0.9995
    config = PipelineConfig(window_s=None, forgetting=lam, update_s=5.0, **JUDGED_EVERY_UPDATE)
    batches = to_batches(data, "uav1", "roll", 123)
    batches = [b if b.seq < 40 else SampleBatch.of(b.vehicle, b.actuator, 1, b.seq, b.rate_hz, b.t_us, b.r, b.u, b.y)
               for b in batches]  # the driver's segment id changes at batch 40
    updates, status = run(Pipeline(config), batches)
    assert status.counters["segment_changes"] == 1 and updates[-1].window.mode == "forgetting"
    tau0, tau1 = IdentifyOptions().lag_window(1, 1, 1)
    segments = (np.arange(data.n_samples) >= 40 * 123).astype(int)
    t_us = 5000 * np.arange(data.n_samples)
    memory = config.update_s * np.ceil(data.ts / (1 - lam) / config.update_s - 1e-9)  # judged blocks: 1/(1 − λ)
    for u in updates[2:]:
        n = u.window.samples
        sig = Signals(r=data.r[:n], u=data.u[:n], y=data.y[:n], ts=data.ts, segments=segments[:n])
        point = correlations(sig, tau0, tau1, forgetting=lam)
        recent = t_us[:n] >= round((u.window.end - memory) * 1e6)
        window = (Signals(r=sig.r[recent], u=sig.u[recent], y=sig.y[recent], ts=sig.ts, segments=segments[:n][recent]),
                  t_us[:n][recent])
        blocks = int(round(memory / config.update_s))
        expected = batch_identify(window, PipelineConfig(window_s=blocks * config.update_s, update_s=config.update_s),
                                  point=point)
        assert_same_model(u.model, expected, status=None)
        assert u.window.effective_samples == pytest.approx((1 - lam ** n) / (1 - lam), rel=1e-9)


def test_forgetting_follows_a_plant_change():
    slow, fast = plant("servo"), fast_servo()
    first, second = servo_data(16_000, seed=8, spec=slow), servo_data(32_000, seed=9, spec=fast)
    both = Signals(r=np.vstack([first.r, second.r]), u=np.vstack([first.u, second.u]),
                   y=np.vstack([first.y, second.y]), ts=first.ts)
    config = PipelineConfig(window_s=None, forgetting=0.9999, update_s=20.0, identification=IdentifyOptions(order=2))
    updates, _ = run(Pipeline(config), to_batches(both, "uav1", "roll", 400))
    by_end = {round(u.window.end): u.model for u in updates}
    assert dominant_hz(by_end[80]) == pytest.approx(8.0, rel=0.1)
    final = by_end[240]
    assert frequency_response_error(final, fast.truth) < 0.3 < 0.5 < frequency_response_error(final, slow.truth)
    assert dominant_hz(by_end[240]) == pytest.approx(15.0, rel=0.1)


def test_nan_rows_are_missing_data_and_split_segments():
    data = servo_data(4000, seed=10)
    y = data.y.copy()
    y[1000:1010] = np.nan
    holed = Signals(r=data.r, u=data.u, y=np.nan_to_num(y, nan=0.0), ts=data.ts)
    batches = [SampleBatch.of(b.vehicle, b.actuator, 0, b.seq, b.rate_hz, b.t_us, b.r, b.u,
                           y[b.t_us // 5000]) for b in to_batches(holed, "v", "a", 256)]
    config = PipelineConfig(window_s=20.0, update_s=20.0)
    updates, status = run(Pipeline(config), batches)
    assert status.counters["missing_samples"] == 10 and status.counters["segments"] == 2
    (update,) = updates
    assert update.window.samples == 3990 and update.window.segments == 2
    t_us = 5000 * np.arange(data.n_samples)
    keep = np.isfinite(y[:, 0])
    segments = (np.arange(data.n_samples) >= 1010).astype(int)
    assert_same_model(update.model, batch_identify(window_signals(data, t_us, update, segments, keep), config),
                      status=None)


def test_clock_gaps_duplicates_restarts_and_resets_are_counted():
    data = servo_data(2000, seed=11)
    b = to_batches(data, "v", "a", 100)
    shifted = SampleBatch.of("v", "a", 0, b[5].seq, 200.0, b[5].t_us + 50_000, b[5].r, b[5].u, b[5].y)
    restarted = SampleBatch.of("v", "a", 9, 0, 200.0, b[6].t_us + 60_000, b[6].r, b[6].u, b[6].y)
    reset = SampleBatch.of("v", "a", 9, 1, 200.0, b[0].t_us, b[0].r, b[0].u, b[0].y)
    sequence = [b[0], b[1], b[1], b[2], b[3], b[4], shifted, restarted, reset]
    _, status = run(Pipeline(PipelineConfig(window_s=5.0, update_s=1.0)), sequence)
    c = status.counters
    counted = (c["stale_batches"], c["time_gaps"], c["restarts"], c["segment_changes"], c["time_resets"])
    assert counted == (1, 1, 1, 1, 1)
    assert c["batches"] == 9 and c["samples"] == 800


def test_non_monotonic_batch_is_rejected_and_breaks_the_segment():
    data = servo_data(600, seed=12)
    b = to_batches(data, "v", "a", 200)
    t = b[1].t_us.copy()
    t[[3, 4]] = t[[4, 3]]
    bad = SampleBatch.of("v", "a", 0, 1, 200.0, t, b[1].r, b[1].u, b[1].y)
    _, status = run(Pipeline(PipelineConfig(window_s=5.0, update_s=1.0)), [b[0], bad, b[2]])
    assert status.counters["bad_batches"] == 1 and status.counters["segments"] == 2


def test_memory_stays_bounded_on_a_long_stream():
    data = servo_data(2000, seed=13)
    pipeline = Pipeline(PipelineConfig(window_s=1.0, update_s=0.25))
    for k in range(8):  # 80 s of vehicle time, 320 blocks
        for b in to_batches(data, "v", "a", 100, t0_us=k * 10_000_000, seq0=k * 20):
            pipeline.on_batch(b, now=0.0)
    window = pipeline._streams[("v", "a")].window
    assert len(window._sums._pieces) <= window.blocks * window.sub + 1 and len(window._times) <= window.blocks + 1


def test_streams_are_independent_and_limited():
    data = servo_data(1000, seed=14)
    pipeline = Pipeline(PipelineConfig(max_streams=2))
    accepted = [pipeline.on_batch(to_batches(data, "v", name, 1000)[0], now=0.0).accepted for name in "abc"]
    assert accepted == [True, True, False]
    assert pipeline.streams() == [("v", "a"), ("v", "b")] and pipeline.rejected_batches == 1
    assert pipeline.status("v", "c") is None


@pytest.mark.parametrize("kwargs, match", [
    ({"window_s": 20.0, "forgetting": 0.99}, "exactly one"),
    ({"window_s": None}, "exactly one"),
    ({"window_s": 0.5, "update_s": 1.0}, "window_s must be >= update_s"),
    ({"update_s": 0.0}, "update_s must be a positive"),
    ({"window_s": None, "forgetting": 1.0}, "forgetting must be in"),
])
def test_config_rejects_bad_options(kwargs, match):
    with pytest.raises(DataShapeError, match=match):
        PipelineConfig(**kwargs)


def test_ok_models_are_tracked_between_judgements_and_a_plant_change_is_judged_at_once():
    slow, fast = plant("servo"), fast_servo()  # 8 Hz, then 15 Hz from t = 160 s
    first, second = servo_data(32_000, seed=4, spec=slow), servo_data(32_000, seed=5, spec=fast)
    both = Signals(r=np.vstack([first.r, second.r]), u=np.vstack([first.u, second.u]),
                   y=np.vstack([first.y, second.y]), ts=first.ts)
    options = IdentifyOptions(order=2)
    batches = to_batches(both, "uav1", "roll", 500)
    tracking = Pipeline(PipelineConfig(window_s=80.0, update_s=4.0, identification=options, judge_every=10))
    judging = Pipeline(PipelineConfig(window_s=80.0, update_s=4.0, identification=options, **JUDGED_EVERY_UPDATE))
    tracked_updates, status = run(tracking, batches)
    judged_updates, _ = run(judging, batches)
    c = status.counters
    assert c["tracked"] >= 30 and c["judged"] + c["tracked"] + c["carried"] == c["models"] == 80
    assert c["rejudged_on_change"] >= 3
    judged_by_block = {u.block: u.model for u in tracked_updates if u.model.structure
                       and u.model.structure.selection != "tracked"}
    differences, only_tracking_ok, only_judging_ok, tracked_over_marginal = [], 0, 0, 0
    for t, j in zip(tracked_updates, judged_updates):
        # a judgement of this window alone that is only marginal (its band wider than the service calls ok): the
        # model judged on an earlier window, still predicting this one, stays ok
        marginal = not j.model.ok and j.model.uncertainty is not None and is_marginal(j.model, DEFAULT_TRUST) \
            and j.model.uncertainty.width_db <= DEFAULT_TRUST.max_width_db
        tracked_over_marginal += t.model.ok and marginal
        only_tracking_ok += t.model.ok and not j.model.ok and not marginal
        only_judging_ok += j.model.ok and not t.model.ok
        plant_of_window = slow if t.window.end <= 160 else fast if t.window.start >= 160 else None
        if t.model.ok and plant_of_window is not None:  # an ok model describes the plant its window holds
            differences.append(frequency_response_error(t.model, plant_of_window.truth))
        if t.model.structure is not None and t.model.structure.selection == "tracked":
            judged = judged_by_block[t.model.info["judged_at_block"]]
            assert t.model.uncertainty is judged.uncertainty and t.model.characteristics == judged.characteristics
            assert t.model.info["judged_at_block"] >= t.block - 9
            if 164 < t.window.end <= 244:  # the window holds both plants: its judgement is at most 5 updates old
                assert t.block - t.model.info["judged_at_block"] <= 5, (t.window.end, t.model.info)
    print(f"ok models against the truth: median {np.median(differences):.3f}, max {max(differences):.3f}; ok "
          f"only when tracking {only_tracking_ok} (+ {tracked_over_marginal} over a marginal judgement), only when "
          f"judging every window {only_judging_ok}")
    assert np.median(differences) < 0.15 and max(differences) < 0.3
    assert only_tracking_ok == 0 and only_judging_ok <= 20  # never ok where a judgement is not; more cautious
    assert tracked_over_marginal <= 5  # measured: 3


def test_a_sensor_that_dies_is_not_carried_as_ok():
    esc = fleet_plants()[0]  # 1 kHz ESC loop: ok and tracked from a 20 s window
    data = simulate_closed_loop(esc, 100_000, np.random.default_rng(7)).signals
    y = data.y.copy()
    y[60_000:] = np.random.default_rng(3).standard_normal(y[60_000:].shape) * data.y.std()  # dead from t = 60 s
    dead = Signals(r=data.r, u=data.u, y=y, ts=data.ts)
    updates, status = run(Pipeline(PipelineConfig(window_s=20.0, update_s=1.0)), to_batches(dead, "uav1", "esc1", 250))
    assert status.counters["tracked"] > 20 and status.counters["rejudged_on_change"] >= 1
    tracked = [u for u in updates if u.model.structure is not None and u.model.structure.selection == "tracked"]
    assert all(u.model.info["prediction_ratio"] <= 4.0 for u in tracked)
    assert max(u.window.end for u in tracked) <= 66  # the dead signal breaks the judged model's prediction at once
    assert max(u.window.end for u in updates if u.model.ok) <= 75  # a window of 3/4 good data can still be ok
    assert not any(u.model.ok for u in updates if u.window.start >= 60)


def test_a_stationary_stream_searches_its_structure_again_only_on_schedule():
    esc = fleet_plants()[0]  # 1 kHz ESC loop, stationary: ok throughout, so only the schedule searches
    data = simulate_closed_loop(esc, 140_000, np.random.default_rng(11)).signals
    config = PipelineConfig(window_s=20.0, update_s=1.0, structure_every=40, searches_per_s=None)
    updates, status = run(Pipeline(config), to_batches(data, "uav1", "esc1", 250))
    full = [u for u in updates if u.window.end - u.window.start >= 20.0 - 1e-9]
    assert len(full) >= 115 and all(u.model.ok for u in full)
    searched = [u.block for u in full if u.model.structure.selection == "holdout"]
    reused = [u.block for u in full if u.model.structure.selection == "reused"]
    print(f"searched at blocks {searched}, judged at the searched structure at {reused}")
    assert searched[0] < full[0].block + 20  # the first judgement of a full window searches again
    # due 40 updates after the last search, done at the next judgement (every 20 updates), never earlier
    assert len(searched) >= 3 and all(40 <= b - a <= 40 + 20 for a, b in zip(searched, searched[1:]))
    assert reused  # judged in between at the searched structure
    assert status.counters["structure_searches"] <= len(searched) + 8  # + the searches while the window grew


def test_structure_searches_keep_to_the_service_budget_and_waiting_streams_say_so():
    data = servo_data(8000, seed=11)  # 40 s of the servo at 200 Hz, the same loop on 8 streams at once
    pipeline = Pipeline(PipelineConfig(window_s=20.0, update_s=1.0, searches_per_s=0.5))
    by_stream = [to_batches(data, f"uav{i}", "roll", 100) for i in range(8)]
    updates = []
    for k, group in enumerate(zip(*by_stream)):
        for b in group:  # host time = vehicle time (real time), so 0.5 searches per second of it
            updates += pipeline.on_batch(b, now=k * 0.5).models
    statuses = [pipeline.status(f"uav{i}", "roll").counters for i in range(8)]
    searches = sum(c["structure_searches"] for c in statuses)
    assert searches <= 4 + 0.5 * 40  # the burst, then the rate
    assert sum(c["searches_deferred"] for c in statuses) > 0
    waiting = [u.model for u in updates if u.model.message.startswith("no structure yet")]
    assert waiting and all(m.status == "uncertain" and m.order == 0 for m in waiting)
    # every stream got its structure in the end (a window may still be refused on its data)
    assert all(c["structure_searches"] >= 1 for c in statuses)
    assert not any(u.model.message.startswith("no structure yet") for u in updates[-8:])


def messy_batches(seed: int, vehicle: str, seconds: float = 40.0) -> list[SampleBatch]:
    """A 200 Hz stream cut as a driver on a bad link would send it: batches of varying size (some crossing
    block edges), and now and then a lost or repeated batch, missing values, a clock step or jump inside a
    batch, times out of order, a new segment id, a clock reset."""
    rng = np.random.default_rng(seed)
    data = servo_data(int(seconds * 200), seed=seed)
    sizes = rng.choice([20, 20, 25, 37, 50, 64, 200], size=data.n_samples // 10)
    clean = to_batches(data, vehicle, "a", sizes.tolist())
    out, segment, shift = [], 0, 0
    for b in clean:
        t, values, seq = b.t_us.astype(np.int64) + shift, b.values.copy(), b.seq
        event = rng.random()
        if event < 0.03:
            continue  # lost
        if event < 0.06:
            values[rng.integers(len(values)), -1] = np.nan
        elif event < 0.09:
            t[len(t) // 2:] += 3_000  # a clock step inside the batch (more than half a period: a gap)
        elif event < 0.11:
            shift += 40_000  # a clock jump before the batch: a gap
            t += 40_000
        elif event < 0.13 and len(t) > 4:
            t[[2, 3]] = t[[3, 2]]
        elif event < 0.15:
            segment += 1
        elif event < 0.17:
            shift -= int(t[0])  # the vehicle's clock restarts
            t -= int(t[0])
        batch = SampleBatch(vehicle, "a", segment, seq, b.rate_hz, t.astype(np.uint64), values, b.n_r, b.n_u)
        out.append(batch)
        if rng.random() < 0.03:
            out.append(batch)  # sent twice
    return out


@pytest.mark.parametrize("seed", [3, 4])
def test_held_batches_give_exactly_what_batch_by_batch_gives(seed):
    """The service holds the batches that only continue a block and feeds them together (Pipeline.offer):
    every count, model (to the byte of its JSON) and status must equal feeding each batch on its own,
    on a messy link with two streams interleaved."""
    from servoid.core.wire import peek

    streams = zip_longest(messy_batches(seed, "v1"), messy_batches(seed + 10, "v2"))
    batches = [b for pair in streams for b in pair if b is not None]
    config = PipelineConfig(window_s=5.0, update_s=1.0)
    one_by_one, held = Pipeline(config), Pipeline(config)
    expected, got, joined = [], [], 0
    for k, b in enumerate(batches):
        expected += [u.to_json(identified_at=0.0) for u in one_by_one.on_batch(b, now=float(k)).models]
        payload = b.encode()
        for fed, result in held.offer(peek(payload), payload, now=float(k)):
            got += [u.to_json(identified_at=0.0) for u in result.models]
            joined += fed.batches > 1
        if k % 97 == 0:  # a status is published now and then: what streams hold is fed first
            for v in ("v1", "v2"):
                for _, result in held.flush(v, "a"):
                    got += [u.to_json(identified_at=0.0) for u in result.models]
    for v in ("v1", "v2"):
        for _, result in held.flush(v, "a"):
            got += [u.to_json(identified_at=0.0) for u in result.models]
    assert joined > 15 and len(expected) > 30, (joined, len(expected))
    assert got == expected
    seen = dict.fromkeys(("lost_batches", "bad_batches", "stale_batches", "time_gaps", "time_resets",
                          "missing_samples", "segment_changes"), 0)
    for v in ("v1", "v2"):
        a, b = one_by_one.status(v, "a"), held.status(v, "a")
        assert b.counters == a.counters and b.last_batch_host == a.last_batch_host
        seen = {name: n + a.counters[name] for name, n in seen.items()}
    assert all(seen.values()), seen  # the link was as messy as meant


def test_a_structure_that_no_longer_fits_is_searched_again_at_once():
    """The ESC's first-order structure (horizon 8, order 1) cannot describe the rate axis that replaces it at
    60 s: the judgements at the reused structure are not ok, and each is followed at once by a search of the same window
    (``searches_at_once``), so the stream finds the new plant's structure; waiting for the next scheduled
    judgement left it without an ok model for the 41 windows after the change (measured before the rule)."""
    esc, rate, _ = fleet_plants()
    first = simulate_closed_loop(esc, 60_000, np.random.default_rng(1)).signals
    second = simulate_closed_loop(rate, 60_000, np.random.default_rng(11)).signals
    both = Signals(r=np.vstack([first.r, second.r]), u=np.vstack([first.u, second.u]),
                   y=np.vstack([first.y, second.y]), ts=first.ts)
    updates, status = run(Pipeline(PipelineConfig(window_s=20.0, update_s=1.0)), to_batches(both, "v", "a", 250))
    before = [u for u in updates if u.window.end <= 60 and u.model.ok]
    assert before and before[-1].model.structure.order == 1
    after = [u for u in updates if u.window.start >= 60]
    ok = [u for u in after if u.model.ok]
    assert status.counters["searches_at_once"] >= 1
    assert len(ok) >= 10, len(ok)  # measured: 17 of 41
    assert all(frequency_response_error(u.model, rate.truth) < 0.3 for u in ok)


def test_a_verdict_unsettled_by_the_whole_response_is_judged_again_at_the_next_update_not_carried():
    """The quadrotor rate axis under filtered noise (docs/trust.md §8): some of its full windows are
    ``uncertain`` for their ``relative_se``. Such a verdict is not carried (docs/trust.md §7, "Unsettled
    verdicts"): each is a judgement of its own window, where other verdicts that are not ok stand for
    ``judge_every`` updates once the window is full. Measured: 6 unsettled full windows, none carried."""
    spec = plant("quad-roll-rate")
    data = simulate_closed_loop(spec, 15_000, np.random.default_rng(7304)).signals  # 60 s at 250 Hz
    updates, status = run(Pipeline(PipelineConfig(window_s=20.0, update_s=1.0)), to_batches(data, "v", "a", 50))
    full = [u for u in updates if u.window.end - u.window.start >= 20.0 - 1e-9]
    unsettled = [u for u in full if u.model.status == "uncertain" and "response as a whole" in u.model.message]
    assert len(unsettled) >= 4, [u.model.message[:50] for u in full]
    assert all(u.model.info.get("judged_at_block", u.block) == u.block for u in unsettled)
    assert all(u.model.uncertainty.relative_se > DEFAULT_TRUST.max_relative_se for u in unsettled)
    assert status.counters["judged"] >= 20  # measured 20: a carried verdict would have stood 20 updates


def test_spare_searches_wait_for_streams_waiting_for_their_first_structure_but_not_for_quiet_ones():
    budget = SearchBudget(rate=1.0, burst=4.0)
    budget.wait(("uav1", "roll"), now=0.0)
    assert not budget.take(1.0, spare=True) and budget.take(1.0)  # the waiting stream's search comes first
    assert not budget.take(WAITING_S - 1.0, spare=True)
    budget.served(("uav1", "roll"))
    assert budget.take(WAITING_S - 1.0, spare=True)
    budget.wait(("uav2", "roll"), now=20.0)  # it asks once, then goes quiet (its vehicle left)
    assert not budget.take(21.0, spare=True) and budget.take(20.0 + WAITING_S + 1.0, spare=True)
