"""What one batch, one stream and all streams may cost in the pipeline (docs/resources.md): each
attack of a hostile publisher is bounded, counted by kind, and leaves legitimate streams served."""

from __future__ import annotations

import numpy as np
import pytest

from servoid.core import DataShapeError
from servoid.core.wire import SampleBatch
from servoid.service.pipeline import BATCH_REJECTIONS, Limits, Pipeline, PipelineConfig

from servoid.sim import plant, simulate_closed_loop

from service_helpers import to_batches

RATE = 200.0


def batch(seq: int, t_s: np.ndarray, *, channels=(1, 1, 1), vehicle="uav1", actuator="roll", seed=0,
          nan_rows=slice(0, 0)) -> SampleBatch:
    rng = np.random.default_rng(seed + seq)
    n = len(t_s)
    r, u, y = (rng.standard_normal((n, k)) for k in channels)
    r[nan_rows] = np.nan
    return SampleBatch.of(vehicle, actuator, 0, seq, RATE, np.round(np.asarray(t_s) * 1e6).astype(np.int64), r, u, y)


def config(**limits) -> PipelineConfig:
    return PipelineConfig(window_s=10.0, update_s=1.0, limits=Limits(**limits))


def test_nan_on_every_other_row_is_one_rejected_batch_not_a_piece_per_row():
    pipe = Pipeline(config())
    t = np.arange(4000) / RATE
    bad = batch(0, t[:2000], nan_rows=slice(None, None, 2))  # a run per row: 1000 would-be segments
    result = pipe.on_batch(bad, now=0.0)
    assert result.rejected == "fragmented" and result.models == ()
    status = pipe.status("uav1", "roll")
    assert status.counters["rejected_fragmented"] == 1 and status.counters["samples"] == 0
    assert pipe._streams[("uav1", "roll")].window.pieces_held == 0
    # the stream goes on with clean data: a segment break, then models
    models = [m for k in range(10) for m in pipe.on_batch(batch(1 + k, t[2000 + 200 * k:2200 + 200 * k]), 1.0).models]
    assert len(models) == 10 and pipe.status("uav1", "roll").counters["samples"] == 2000


def test_a_few_gaps_are_still_taken_as_segments():
    pipe = Pipeline(config())
    t = np.arange(400) / RATE
    t[200:] += 0.5  # one clock gap: two runs
    result = pipe.on_batch(batch(0, t), now=0.0)
    assert result.rejected == "" and pipe.status("uav1", "roll").counters["time_gaps"] == 1


def test_samples_one_second_apart_coalesce_into_a_bounded_number_of_models():
    """Each sample in its own update block: at most batch_models models, the rest coalesced."""
    pipe = Pipeline(config(batch_blocks=64))
    t = np.arange(60, dtype=float)  # 60 blocks in one batch
    result = pipe.on_batch(batch(0, t), now=0.0)
    # 60 one-sample runs separated by gaps: over the run limit, nothing of it taken
    assert result.rejected == "fragmented" and result.models == ()
    # a legitimate long batch of contiguous rows spanning 30 blocks: 2 models, 28 blocks coalesced
    pipe = Pipeline(config())
    result = pipe.on_batch(batch(0, np.arange(int(30 * RATE)) / RATE), now=0.0)
    assert result.rejected == "" and len(result.models) == 2
    status = pipe.status("uav1", "roll")
    assert status.counters["coalesced_blocks"] == 28
    assert result.models[-1].window.end == pytest.approx(30.0)  # the last model is of the newest window


def test_a_batch_spanning_more_blocks_than_allowed_is_rejected():
    pipe = Pipeline(config(batch_blocks=8))
    result = pipe.on_batch(batch(0, np.arange(int(9 * RATE)) / RATE), now=0.0)
    assert result.rejected == "time_span" and result.models == ()
    assert pipe.status("uav1", "roll").counters["rejected_time_span"] == 1


def test_too_many_rows_is_rejected_before_any_work():
    pipe = Pipeline(config(batch_rows=1000))
    result = pipe.on_batch(batch(0, np.arange(1001) / RATE), now=0.0)
    assert result.rejected == "too_many_rows"
    assert pipe.status("uav1", "roll").counters["rejected_too_many_rows"] == 1


def test_pieces_held_per_stream_are_bounded_across_batches():
    """Many small fragmented batches inside one window: the stream's pieces stay within its budget."""
    limits = Limits(stream_pieces=2)
    pipe = Pipeline(PipelineConfig(window_s=10.0, update_s=1.0, limits=limits))
    kinds = []
    for k in range(200):
        t = k * 0.02 + np.arange(4) / RATE
        b = batch(k, t, nan_rows=1)  # two valid runs per batch, each a new segment
        kinds.append(pipe.on_batch(b, now=float(k)).rejected)
    stream = pipe._streams[("uav1", "roll")]
    assert stream.window.pieces_held <= limits.stream_pieces * stream.window.pieces_in_window + 1
    assert kinds.count("too_many_pieces") > 0
    assert pipe.status("uav1", "roll").counters["rejected_too_many_pieces"] == kinds.count("too_many_pieces")


def test_a_wide_stream_whose_window_would_not_fit_is_refused():
    pipe = Pipeline(PipelineConfig(window_s=10.0, update_s=1.0, limits=Limits(stream_bytes=8 << 20)))
    result = pipe.on_batch(batch(0, np.arange(100) / RATE, channels=(1, 64, 64)), now=0.0)
    assert not result.accepted and result.refused == "stream_too_large"
    assert pipe.refusals["stream_too_large"] == 1 and pipe.streams() == []
    ok = pipe.on_batch(batch(0, np.arange(100) / RATE, actuator="pitch"), now=0.0)
    assert ok.accepted and pipe.streams() == [("uav1", "pitch")]


def test_all_streams_together_stay_within_the_service_budget():
    one = Pipeline(config())
    one.on_batch(batch(0, np.arange(10) / RATE), now=0.0)
    per_stream = one.bytes_budgeted
    pipe = Pipeline(config(total_bytes=per_stream * 3))
    accepted = [pipe.on_batch(batch(0, np.arange(10) / RATE, actuator=f"a{k}"), now=0.0).accepted for k in range(5)]
    assert accepted == [True, True, True, False, False]
    assert pipe.refusals["service_full"] == 2 and pipe.bytes_budgeted <= per_stream * 3


def test_a_real_stream_fits_the_defaults_with_room_for_a_fleet():
    pipe = Pipeline(PipelineConfig())
    data = simulate_closed_loop(plant("servo"), 8000, np.random.default_rng(3)).signals
    results = [pipe.on_batch(b, now=0.0) for b in to_batches(data, "uav1", "roll", 10)]  # 50 ms batches
    assert all(r.accepted and not r.rejected for r in results) and sum(len(r.models) for r in results) == 40
    per_stream = pipe.bytes_budgeted
    assert per_stream < Limits().stream_bytes
    assert Limits().total_bytes // per_stream >= 1000  # the default service budget holds a fleet


@pytest.mark.parametrize("bad", [{"batch_rows": 0}, {"batch_models": -1}, {"stream_bytes": 1.5}, {"batch_runs": True}])
def test_limits_are_positive_integers(bad):
    with pytest.raises(DataShapeError, match="must be a positive integer"):
        Limits(**bad)


def test_rejection_kinds_are_the_counters():
    from dataclasses import fields

    from servoid.service.pipeline import StreamCounters
    names = {f.name for f in fields(StreamCounters)}
    assert {f"rejected_{k}" for k in BATCH_REJECTIONS} <= names
