"""The rerun recording read back with rerun's own reader: the entity paths of docs/contracts.md and timeline."""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow as pa
import pytest

from servoid.service import viz
from servoid.service.pipeline import Pipeline, PipelineConfig
from servoid.sim import plant, simulate_closed_loop
from service_helpers import to_batches

from rerun.chunk import RrdReader  # noqa: E402  (after servoid.service.viz set CI / telemetry off)

DESIGN_PATHS = ["signals/r", "signals/u", "signals/y", "model/poles", "model/poles/unit_circle",
                "model/bode/magnitude_db", "model/bode/phase_deg", "model/bode/magnitude_db/band",
                "model/bode/phase_deg/band", "model/singular_values", "model/fit",
                "params/natural_frequency_hz", "params/damping", "params/time_constant_s"]


def record(path, streams: dict[tuple[str, str], str], *, display_hz: float = 50.0, samples: int = 4000):
    pipeline = Pipeline(PipelineConfig(window_s=10.0, update_s=5.0))
    rec = viz.open_service_recording(rrd=path, connect_url=None, recording_id="test-run")
    recorder = viz.Recorder(rec, display_hz=display_hz)
    for k, ((vehicle, actuator), plant_name) in enumerate(streams.items()):
        # Quiet sensors: 10 s windows (2000 samples) give ``ok`` models whose band is drawn.
        spec = dataclasses.replace(plant(plant_name), output_noise_std=0.02, input_noise_std=0.01)
        data = simulate_closed_loop(spec, samples, np.random.default_rng(k)).signals
        for b in to_batches(data, vehicle, actuator, 137):
            recorder.on_batch(b)
            for update in pipeline.on_batch(b, now=0.0).models:
                recorder.on_model(update)
    recorder.close()


def chunks_by_path(path) -> dict[str, list]:
    out: dict[str, list] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        out.setdefault(chunk.entity_path, []).append(chunk)
    return out


def table(chunks) -> pa.Table:
    tabs = [pa.Table.from_batches([c.to_record_batch()]) for c in chunks if not c.is_static]
    return pa.concat_tables(tabs, promote_options="default")


def seconds(tab: pa.Table, column: str = "vehicle_time") -> np.ndarray:
    return tab[column].to_numpy().astype("timedelta64[ns]").astype(np.int64) / 1e9


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rrd") / "run.rrd"
    record(path, {("uav1", "roll"): "servo", ("uav2", "pair"): "mimo2x2"})
    return path


def test_recording_holds_the_design_entity_paths(recording):
    paths = chunks_by_path(recording)
    for part in DESIGN_PATHS:
        assert f"/uav1/roll/{part}" in paths, part
    # MIMO: the largest singular value as magnitude, and magnitude and phase of every channel pair.
    mimo = [p.replace("bode/phase_deg", "bode/phase_deg/y2_u1") for p in DESIGN_PATHS if "magnitude_db" not in p]
    mimo.append("model/bode/magnitude_db/y1_u2")
    for part in mimo:
        assert f"/uav2/pair/{part}" in paths, part


def test_recording_has_one_run_and_a_blueprint(recording):
    reader = RrdReader(str(recording))
    (run,) = reader.recordings()
    assert (run.application_id, run.recording_id) == ("servoid", "test-run")
    assert reader.blueprints()


def test_signals_are_decimated_on_the_vehicle_clock(recording):
    t = seconds(table(chunks_by_path(recording)["/uav1/roll/signals/u"]))
    assert len(t) == 20 * 50  # 20 s of data shown at 50 Hz, whatever the batch sizes
    np.testing.assert_allclose(np.diff(np.sort(t)), 0.02, atol=1e-9)


def test_models_are_logged_at_their_window_end(recording):
    """Every model's status and the held-out fit of every model that has matrices, at its window's end."""
    paths = chunks_by_path(recording)
    status = table(paths["/uav1/roll/model/status"])
    assert sorted(np.round(seconds(status), 6)) == [5.0, 10.0, 15.0, 20.0]
    tab = table(paths["/uav1/roll/model/fit"])
    assert sorted(np.round(seconds(tab), 6)) == [5.0, 10.0, 15.0, 20.0]
    fits = np.array([v[0] for v in tab["Scalars:scalars"].to_pylist()])
    assert np.all((fits > 0) & (fits <= 100))


def test_bode_band_brackets_the_model_curve(recording):
    """The band is two curves, below and above the model's on the same log-frequency abscissa (the view's
    y axis points down: the curves are logged as −dB)."""
    paths = chunks_by_path(recording)
    curve = table(paths["/uav1/roll/model/bode/magnitude_db"])
    band = table(paths["/uav1/roll/model/bode/magnitude_db/band"])
    model = np.array(curve["LineStrips2D:strips"].to_pylist()[-1][0])
    lo, hi = (np.array(s) for s in band["LineStrips2D:strips"].to_pylist()[-1])
    np.testing.assert_allclose(lo[:, 0], model[:, 0]) and np.testing.assert_allclose(hi[:, 0], model[:, 0])
    assert np.all(-lo[:, 1] <= -model[:, 1] + 1e-9) and np.all(-hi[:, 1] >= -model[:, 1] - 1e-9)
    assert "/uav1/roll/model/bode/magnitude_db/grid/labels" in paths
    assert np.all(np.diff(model[:, 0]) > 0) and model[-1, 0] - model[0, 0] == pytest.approx(60.0)  # 3 decades


def test_display_rows_do_not_depend_on_batch_boundaries():
    t = 1000 * np.arange(5000, dtype=np.uint64)  # 1 kHz
    whole = t[viz.display_rows(t, 1000.0, 30.0)]
    parts = np.concatenate([p[viz.display_rows(p, 1000.0, 30.0)] for p in np.array_split(t, 37)])
    np.testing.assert_array_equal(whole, parts)
    assert len(whole) == 150
    np.testing.assert_array_equal(viz.display_rows(t[:10], 1000.0, 2000.0), np.arange(10))


def test_unwritable_recording_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(viz.RecordingError, match="cannot write recording"):
        viz.open_service_recording(rrd=blocker / "run.rrd", connect_url=None, recording_id="x")
