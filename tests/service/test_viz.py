"""The rerun recording read back with rerun's own reader: the entity paths of docs/contracts.md and timeline."""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow as pa
import pytest

from servoid.service import viz
from servoid.service.pipeline import Pipeline, PipelineConfig
from servoid.sim import plant, simulate_closed_loop
from service_helpers import load_script, quiet, to_batches

from rerun.chunk import RrdReader  # noqa: E402  (after servoid.service.viz set CI / telemetry off)

DESIGN_PATHS = ["signals/r", "signals/u", "signals/y", "model/poles", "model/poles/unit_circle",
                "model/bode/magnitude_db", "model/bode/phase_deg", "model/bode/magnitude_db/band",
                "model/bode/phase_deg/band", "model/singular_values", "model/fit",
                "params/natural_frequency_hz", "params/damping", "params/time_constant_s", "params/order",
                "params/bandwidth_hz", "params/bandwidth_hz/band", "params/phase_delay_ms",
                "params/phase_delay_ms/band"]


def record(path, streams: dict[tuple[str, str], str], *, display_hz: float = 50.0, samples: int = 4000,
           file: viz.RecordingFile | None = None, truths=None):
    pipeline = Pipeline(PipelineConfig(window_s=10.0, update_s=5.0))
    rec = viz.open_service_recording(rrd=path, connect_url=None, recording_id="test-run")
    recorder = viz.Recorder(rec, display_hz=display_hz, file=file, truths=truths)
    for k, ((vehicle, actuator), plant_name) in enumerate(streams.items()):
        # Quiet sensors: 10 s windows (2000 samples) give ``ok`` models whose band is drawn.
        spec = quiet(plant_name)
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
    mimo = [p.replace("bode/phase_deg", "bode/phase_deg/y2_u1") for p in DESIGN_PATHS
            if "magnitude_db" not in p and "bandwidth_hz" not in p and "phase_delay_ms" not in p]
    mimo.append("model/bode/magnitude_db/y1_u2")
    # Bandwidth and phase delay per diagonal pair, each with its interval.
    mimo += [f"params/{q}/{pair}{band}" for q in ("bandwidth_hz", "phase_delay_ms") for pair in ("y1_u1", "y2_u2")
             for band in ("", "/band")]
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


# --- a recording in segments ---------------------------------------------------------------------
def rows_by_path(paths) -> dict[str, int]:
    rows: dict[str, int] = {}
    for path in paths:
        for chunk in RrdReader(str(path)).stream().to_chunks():
            if not chunk.is_static:
                rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def test_a_recording_in_segments_holds_what_one_file_holds_and_each_opens_alone(tmp_path):
    """A segment of one byte is full as soon as it is opened: every recorded model starts the next file. Together
    they hold every row one file holds; each has the run's recording id, the static parts (series styles, unit
    circles, the truth once drawn) and a layout."""
    streams = {("uav1", "roll"): "servo", ("uav2", "yaw"): "servo"}
    truths = {("uav1", "roll"): plant("servo").truth}
    record(tmp_path / "one.rrd", streams, truths=truths)
    record(tmp_path / "run.rrd", streams, truths=truths, file=viz.RecordingFile(tmp_path / "run.rrd", 1))
    segments = sorted(tmp_path.glob("run*.rrd"))
    assert [p.name for p in segments] == [f"run.part-{k:04d}.rrd" for k in range(1, 9)] + ["run.rrd"]
    assert rows_by_path(segments) == rows_by_path([tmp_path / "one.rrd"])
    for path in segments:
        reader = RrdReader(str(path))
        assert [(r.application_id, r.recording_id) for r in reader.recordings()] == [("servoid", "test-run")]
        with pytest.raises(RuntimeError, match="without footer"):  # no index of its chunks held for a footer
            reader.store()
        assert reader.blueprints(), path.name
        chunks = list(reader.stream().to_chunks())
        static = {c.entity_path for c in chunks if c.is_static}
        for vehicle, actuator in streams:  # from the first file it has data in, on
            if any(c.entity_path.startswith(f"/{vehicle}/{actuator}/") for c in chunks if not c.is_static):
                assert {f"/{vehicle}/{actuator}/signals/u", f"/{vehicle}/{actuator}/model/poles/unit_circle"} <= static
        assert "/uav1/roll/model/poles/truth" in static  # drawn with the first model, before the first new file


def test_a_segment_is_full_at_its_size(tmp_path):
    path = tmp_path / "run.rrd"
    assert not viz.RecordingFile(path, 10).full()  # not written yet
    path.write_bytes(b"x" * 10)
    assert viz.RecordingFile(path, 10).full() and not viz.RecordingFile(path, 11).full()
    assert not viz.RecordingFile(path, None).full()
    assert viz.RecordingFile(path, 10, index=1).path == tmp_path / "run.part-0001.rrd"


def test_a_new_run_removes_only_the_parts_an_earlier_run_left_under_its_name(tmp_path):
    names = ["run.part-0001.rrd", "run.part-0002.rrd", "run.part-12345.rrd", "run.2025.rrd", "run.part-0001.rrd.bak",
             "run.part-old.rrd", "other.part-0001.rrd", "run.rrd"]
    for name in names:
        (tmp_path / name).write_bytes(b"x")
    removed = viz.RecordingFile(tmp_path / "run.rrd", 1).remove_earlier_segments()
    assert [p.name for p in removed] == ["run.part-0001.rrd", "run.part-0002.rrd", "run.part-12345.rrd"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names[3:])


def test_a_segment_that_cannot_be_written_keeps_the_recording_in_its_file(tmp_path, caplog):
    (tmp_path / "run.part-0001.rrd").mkdir()  # where the next segment would go
    file = viz.RecordingFile(tmp_path / "run.rrd", 1)
    record(tmp_path / "run.rrd", {("uav1", "roll"): "servo"}, file=file)
    assert "cannot start a new file" in caplog.text and file.segment_bytes is None and file.index == 0
    assert rows_by_path([tmp_path / "run.rrd"])["/uav1/roll/model/status"] == 4  # every model, in the first file


# --- clocks, layout, what each view shows --------------------------------------------------------
EPOCH_T0_US = 1_797_554_585_290_000  # a DroneCAN stream: stamped with the host's UNIX time


@pytest.fixture(scope="module")
def mixed_clocks(tmp_path_factory):
    """A boot-clock stream (MAVLink) and an epoch-clock one (DroneCAN) in one run, with the truth of one."""
    path = tmp_path_factory.mktemp("rrd") / "mixed.rrd"
    spec = quiet("servo")
    pipeline = Pipeline(PipelineConfig(window_s=10.0, update_s=5.0))
    rec = viz.open_service_recording(rrd=path, connect_url=None, recording_id="mixed")
    recorder = viz.Recorder(rec, display_hz=20.0, truths={("bench", "servo3"): spec.truth})
    for k, (vehicle, actuator, t0) in enumerate((("uav1", "roll", 0), ("bench", "servo3", EPOCH_T0_US))):
        data = simulate_closed_loop(spec, 4000, np.random.default_rng(10 + k)).signals
        for b in to_batches(data, vehicle, actuator, 250, t0_us=t0):
            recorder.on_batch(b)
            for update in pipeline.on_batch(b, now=0.0).models:
                recorder.on_model(update)
    recorder.close()
    return path


def test_every_stream_shares_one_vehicle_time_ruler_and_epoch_clocks_keep_their_wall_time(mixed_clocks):
    paths = chunks_by_path(mixed_clocks)
    for actuator in ("/uav1/roll", "/bench/servo3"):
        t = seconds(table(paths[f"{actuator}/signals/y"]))
        assert t.min() == pytest.approx(0.0, abs=0.05) and t.max() == pytest.approx(20.0 - 0.05, abs=0.06), actuator
        status = np.sort(seconds(table(paths[f"{actuator}/model/status"])))  # updates on the stream's own 5 s grid
        assert len(status) == 4 and np.allclose(np.diff(status), 5.0) and 0 < status[0] <= 5.0 and status[-1] <= 20.0
    can = table(paths["/bench/servo3/signals/y"])
    wall = can["wall_time"].to_numpy().astype("datetime64[ns]").astype(np.int64) / 1e9
    assert wall.min() == pytest.approx(EPOCH_T0_US / 1e6)  # the UNIX time is still there, as a timestamp
    assert "wall_time" not in table(paths["/uav1/roll/signals/y"]).column_names


def blueprint_views(path) -> dict[str, dict]:
    """The views of the blueprint sent last (a run sends one per change of its actuators):
    origin → {class, name}; and the panels."""
    reader = RrdReader(str(path))
    found: dict[str, dict] = {}
    latest = -1
    for store in reader.blueprints():
        views, panels, sent = {}, {}, -1
        for chunk in reader.stream(store=store).to_chunks():
            rb = chunk.to_record_batch()
            cols = {f.name.split(":")[-1]: f.name for f in rb.schema}
            if "log_time" in cols:
                sent = max(sent, int(rb.column(cols["log_time"]).cast("int64").to_numpy().max()))
            if chunk.entity_path.startswith("/view/") and "display_name" in cols:
                views[rb.column(cols["space_origin"]).to_pylist()[0][0]] = {
                    "class": rb.column(cols["class_identifier"]).to_pylist()[0][0],
                    "name": rb.column(cols["display_name"]).to_pylist()[0][0]}
            for key in ("state", "play_state", "timeline"):
                if key in cols and chunk.entity_path in ("/time_panel", "/blueprint_panel", "/selection_panel"):
                    panels[f"{chunk.entity_path}:{key}"] = rb.column(cols[key]).to_pylist()[0][0]
        if views and sent > latest:
            found, latest = {**views, "_panels": panels}, sent
    return found


def test_the_layout_names_every_quantity_and_opens_on_the_latest_models(mixed_clocks):
    views = blueprint_views(mixed_clocks)
    panels = views.pop("_panels")
    origins = {origin: (v["name"], v["class"]) for origin, v in views.items()}
    for a in ("/uav1/roll", "/bench/servo3"):
        assert origins[f"{a}/model/bode/magnitude_db"][1] == "2D" and "[dB]" in origins[f"{a}/model/bode/magnitude_db"][0]
        assert "[deg]" in origins[f"{a}/model/bode/phase_deg"][0]
        assert origins[f"{a}/model/status"][1] == "TextLog"
        assert origins[f"{a}/model/singular_values"][1] == "2D" and "[dB" in origins[f"{a}/model/singular_values"][0]
        for name in ("r", "u", "y"):  # one plot per signal: u is not squashed beside a larger r
            assert origins[f"{a}/signals/{name}"][1] == "TimeSeries"
        assert origins[f"{a}/params/bandwidth_hz"] == ("bandwidth (−3 dB) [Hz]", "TimeSeries")
        assert origins[f"{a}/params/phase_delay_ms"] == ("phase delay at the bandwidth [ms]", "TimeSeries")
        assert f"{a}/params/order" in origins
        for p in ("natural_frequency_hz", "damping", "time_constant_s"):  # still recorded, no longer shown
            assert f"{a}/params/{p}" not in origins
        assert f"{a}/model/physical" not in origins  # no template asked for: no template views
    assert panels["/time_panel:timeline"] == "vehicle_time"
    assert panels["/time_panel:play_state"] == 3  # following: a finished file opens at its end
    assert panels["/blueprint_panel:state"] == panels["/selection_panel:state"] == 2  # collapsed


def test_truth_and_singular_values_with_the_chosen_order(mixed_clocks):
    paths = chunks_by_path(mixed_clocks)
    truth = [c for c in paths["/bench/servo3/model/bode/magnitude_db/truth"] if c.is_static]
    assert truth and "/bench/servo3/model/poles/truth" in paths
    assert "/uav1/roll/model/bode/magnitude_db/truth" not in paths  # no truth given for it
    order = table(paths["/uav1/roll/model/singular_values/order"])
    stems = table(paths["/uav1/roll/model/singular_values"])
    x_order = np.array(order["LineStrips2D:strips"].to_pylist()[-1][0])[0, 0]
    tops = np.array([s[1] for s in stems["LineStrips2D:strips"].to_pylist()[-1]])  # [x, −dB] per value
    n = int(table(paths["/uav1/roll/params/order"])["Scalars:scalars"].to_pylist()[-1][0])
    assert tops[0, 1] == pytest.approx(0.0) and np.all(np.diff(tops[:, 1]) >= 0)  # 0 dB, then lower and lower
    assert tops[n - 1, 0] < x_order < tops[n, 0]  # the red line between the n-th and the (n+1)-th
    assert tops[2, 1] - tops[1, 1] > 20.0  # the servo's two states stand 20 dB above the rest


def test_the_dominant_pole_is_the_slowest_the_window_resolves():
    """A rate loop: an integrator-like pole (τ 5 s) and the actuator's 29 ms lag. In a 20 s window the
    integrator's τ and damping are noise (not 3 periods of 1/(2π·5 s) in it); the plots follow the lag."""
    from servoid.core.lti import from_continuous

    model = from_continuous([[-1 / 5.0, 0.0], [0.0, -1 / 0.029]], [[1.0], [1.0]], [[1.0, 1.0]], [[0.0]], 0.004)
    pole = viz.dominant_pole(model, window_s=20.0)
    assert pole.time_constant_s == pytest.approx(0.029, rel=1e-6) and pole.damping == pytest.approx(1.0)
    assert viz.dominant_pole(model, window_s=200.0).time_constant_s == pytest.approx(5.0, rel=1e-6)


# --- a physical template: its parameters, their intervals and their status -----------------------
@pytest.fixture(scope="module")
def with_template(tmp_path_factory):
    """The demo's roll-rate axis with ``integrator-lag``; a last model whose template fit is made
    ``poor_fit`` (as the core says of a template the actuator is not) to show how that is drawn."""
    from servoid.core.trust import IdentifyOptions
    from servoid.sim import flight_plant

    path = tmp_path_factory.mktemp("rrd") / "template.rrd"
    spec = flight_plant("quad-roll-rate").spec
    pipeline = Pipeline(PipelineConfig(window_s=10.0, update_s=10.0,
                                       identification=IdentifyOptions(template="integrator-lag")))
    rec = viz.open_service_recording(rrd=path, connect_url=None, recording_id="template")
    recorder = viz.Recorder(rec, display_hz=20.0)
    updates = []
    data = simulate_closed_loop(spec, 5000, np.random.default_rng(2)).signals
    for b in to_batches(data, "uav1", "roll", 500):
        recorder.on_batch(b)
        for update in pipeline.on_batch(b, now=0.0).models:
            recorder.on_model(update)
            updates.append(update)
    last = updates[-1]
    poor = dataclasses.replace(last.model.physical, status="poor_fit", message="the actuator is not this template")
    late = dataclasses.replace(last, model=last.model.with_(physical=poor),
                               window=dataclasses.replace(last.window, end=last.window.end + 10.0))
    recorder.on_model(late)
    recorder.close()
    return path, [u.model for u in updates] + [late.model]


def test_template_parameters_are_recorded_with_their_intervals_and_status(with_template):
    path, models = with_template
    assert [m.physical.status for m in models] == ["ok", "ok", "poor_fit"]
    paths = chunks_by_path(path)
    for name in ("gain", "tau", "delay"):
        values = table(paths[f"/uav1/roll/params/{name}"])
        band = table(paths[f"/uav1/roll/params/{name}/band"])
        assert sorted(np.round(seconds(values), 6)) == [10.0, 20.0, 30.0]
        scale = 1e3 if name != "gain" else 1.0  # seconds are drawn in ms
        order = np.argsort(seconds(values))
        got = [values["Scalars:scalars"].to_pylist()[i][0] for i in order]
        est = [m.physical.params[name] for m in models]
        np.testing.assert_allclose(got, [e.value * scale for e in est])
        for (lo, hi), e in zip([band["Scalars:scalars"].to_pylist()[i] for i in np.argsort(seconds(band))], est):
            assert lo <= e.value * scale <= hi and (lo, hi) == pytest.approx(viz.shown_interval(
                e.value * scale, e.lo * scale, e.hi * scale, floor=1.0 if scale != 1 else 0.0))
        # Each value carries its colour: the poor_fit model's is grey, the ok ones the model's.
        colours = [values["SeriesLines:colors"].to_pylist()[i][0] for i in order]
        assert colours[:2] == [colours[0]] * 2 and colours[0] != colours[2]
        assert colours[2] == int.from_bytes(bytes([*viz.REJECTED_COLOUR, 255]), "big")
    log = table(paths["/uav1/roll/model/physical"])
    texts = [log["TextLog:text"].to_pylist()[i][0] for i in np.argsort(seconds(log))]
    levels = [log["TextLog:level"].to_pylist()[i][0] for i in np.argsort(seconds(log))]
    assert texts[0].startswith("integrator-lag ok: gain ") and " 1/s, tau " in texts[0] and " ms, delay " in texts[0]
    assert texts[2].startswith("integrator-lag poor_fit: ")
    assert texts[2].endswith("— the actuator is not this template")
    assert levels == ["INFO", "INFO", "WARN"]


def test_the_layout_shows_the_templates_free_parameters(with_template):
    path, models = with_template
    origins = {o: (v["name"], v["class"]) for o, v in blueprint_views(path).items() if o != "_panels"}
    assert origins["/uav1/roll/params/gain"] == ("gain [1/s] (integrator-lag)", "TimeSeries")
    assert origins["/uav1/roll/params/tau"] == ("tau [ms] (integrator-lag)", "TimeSeries")
    assert origins["/uav1/roll/params/delay"] == ("delay [ms] (integrator-lag)", "TimeSeries")
    assert origins["/uav1/roll/model/physical"][1] == "TextLog"
    assert origins["/uav1/roll/params/bandwidth_hz"][0] == "bandwidth (−3 dB) [Hz]"
    # A known (fixed) parameter is a constant: no plot of it.
    fixed = dataclasses.replace(models[0].physical, fixed=("delay",))
    assert [v.name for v in viz.param_views(models[0].with_(physical=fixed))] == ["gain", "tau"]


def test_an_interval_is_drawn_within_a_decade_of_its_value():
    """One wild replicate (a bandwidth interval of 7 decades) must not flatten every other model's plot."""
    assert viz.shown_interval(5.0, 4.0, 6.0) == (4.0, 6.0)
    assert viz.shown_interval(115.0, 7e-4, 1.8e7) == (11.5, 1150.0)
    assert viz.shown_interval(20.0, -2e4, 2e4) == (-180.0, 220.0)
    assert viz.shown_interval(0.0, 0.0, 2.5, floor=1.0) == (0.0, 2.5)  # a delay at 0 ms keeps its interval


def test_the_recording_errors_tool_reads_each_windows_error_against_the_truth_back(tmp_path):
    """tools/recording_errors.py: per window, the status published last and the drawn Bode curves' error
    against the truth — the same, to float32 drawing precision, as the models' own responses give."""
    spec = dataclasses.replace(plant("servo"), output_noise_std=0.05, input_noise_std=0.01)
    path = tmp_path / "truth.rrd"
    pipeline = Pipeline(PipelineConfig(window_s=4.0, update_s=1.0))
    rec = viz.open_service_recording(rrd=path, connect_url=None, recording_id="errors")
    recorder = viz.Recorder(rec, display_hz=20.0, truths={("bench", "servo3"): spec.truth})
    updates = {}
    data = simulate_closed_loop(spec, 3000, np.random.default_rng(4)).signals
    for b in to_batches(data, "bench", "servo3", 200):
        recorder.on_batch(b)
        for update in pipeline.on_batch(b, now=0.0).models:
            recorder.on_model(update)
            updates[update.window.end] = update
    recorder.close()

    rows = load_script("tools", "recording_errors").window_errors(path)
    assert [r.end_s for r in rows] == pytest.approx(sorted(updates)) and {r.stream for r in rows} == {"/bench/servo3"}
    checked = 0
    for row in rows:
        model = updates[min(updates, key=lambda end: abs(end - row.end_s))].model
        assert row.status.startswith(f"{model.status}: order {model.order}"), (row.status, model.status)
        if row.bode_error is None:  # drawn on another grid than the truth's (a band's)
            continue
        freqs = viz.bode_curves(model)[0]
        g, truth = model.frequency_response(freqs)[:, 0, 0], spec.truth.frequency_response(freqs)[:, 0, 0]
        assert row.bode_error == pytest.approx(np.linalg.norm(g - truth) / np.linalg.norm(truth), rel=1e-3, abs=1e-4)
        checked += 1
    assert checked >= 5, rows


def test_a_fleet_records_every_kth_model_each_change_of_status_and_the_last(tmp_path, monkeypatch):
    """Beyond ``DETAIL_STREAMS`` actuators each one's every k-th model is recorded, and every model whose status
    differs from the last recorded, and its last at the close; their signals all reach the recording."""
    from servoid.core.model import Model
    from servoid.service.pipeline import ModelUpdate, WindowInfo

    monkeypatch.setattr(viz, "DETAIL_STREAMS", 1)  # two actuators: every second model
    ok = Model(np.array([[0.9]]), np.array([[0.1]]), np.array([[1.0]]), np.zeros((1, 1)), 0.005)
    uncertain = Model.failed("uncertain", "why", ts=0.005, n_u=1, n_y=1, method="corr")
    statuses = {("uav1", "roll"): [ok, ok, ok, uncertain, uncertain, ok, ok], ("uav2", "yaw"): [ok] * 6}
    path = tmp_path / "fleet.rrd"
    recorder = viz.Recorder(viz.open_service_recording(rrd=path, connect_url=None, recording_id="fleet"),
                            display_hz=50.0)
    for k in range(7):
        for (vehicle, actuator), models in statuses.items():
            if k >= len(models):
                continue
            data = simulate_closed_loop(plant("servo"), 200, np.random.default_rng(k)).signals
            for b in to_batches(data, vehicle, actuator, 100, t0_us=k * 1_000_000):
                recorder.on_batch(b)
            recorder.on_model(ModelUpdate(vehicle, actuator, models[k], WindowInfo(0.0, k + 1.0, 200 * (k + 1), 1,
                                                                                     200.0 * (k + 1), "sliding"),
                                          k, 0.0))
    recorder.close()
    paths = chunks_by_path(path)
    recorded = {stream: sorted(np.round(seconds(table(paths[f"/{stream[0]}/{stream[1]}/model/status"])), 6))
                for stream in statuses}
    # roll: models 1, 3, 5, 7 and the changes at 4 (uncertain) and 6 (ok); yaw: 1, 3, 5 and its last, 6
    assert recorded == {("uav1", "roll"): [1.0, 3.0, 4.0, 5.0, 6.0, 7.0], ("uav2", "yaw"): [1.0, 3.0, 5.0, 6.0]}
    for vehicle, actuator in statuses:
        t = seconds(table(paths[f"/{vehicle}/{actuator}/signals/u"]))
        assert len(t) == 50 * len(statuses[(vehicle, actuator)])  # a second of data per model, shown at 50 Hz
