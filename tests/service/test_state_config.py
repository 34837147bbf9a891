"""State directory (atomic, validated names) and ``servoid serve`` option parsing (no bus)."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

from servoid.core.model import Model
from servoid.service.app import main
from servoid.service.config import ConfigError, from_args
from servoid.service.state import ModelStore, StateError, atomic_write


def model_body(vehicle: str, actuator: str, status: str = "ok") -> str:
    if status == "ok":
        m = Model(np.array([[0.9]]), np.array([[0.1]]), np.array([[1.0]]), np.zeros((1, 1)), 0.005)
    else:
        m = Model.failed(status, "why", ts=0.005, n_u=1, n_y=1, method="corr")
    return m.to_json(vehicle=vehicle, actuator=actuator, window={"start": 0.0, "end": 1.0, "samples": 200})


def test_store_round_trip_latest_and_ok(tmp_path):
    store = ModelStore(tmp_path / "state")
    store.save("uav1", "roll", model_body("uav1", "roll"), ok=True)
    store.save("uav1", "roll", model_body("uav1", "roll", "insufficient_excitation"), ok=False)
    found = {(s.vehicle, s.actuator, s.ok_only): json.loads(s.body)["status"] for s in store.load()}
    assert found == {("uav1", "roll", False): "insufficient_excitation", ("uav1", "roll", True): "ok"}
    assert not list((tmp_path / "state" / "uav1").glob("*.tmp"))


def test_store_skips_foreign_corrupt_and_mismatched_files(tmp_path):
    store = ModelStore(tmp_path)
    (tmp_path / "uav1").mkdir()
    (tmp_path / "uav1" / "roll.json").write_text("{not json")
    (tmp_path / "uav1" / "pitch.json").write_text(model_body("uav9", "pitch"))  # names inside differ
    (tmp_path / "bad name").mkdir()
    (tmp_path / "bad name" / "x.json").write_text(model_body("uav1", "x"))
    (tmp_path / "uav1" / "yaw.json").write_text(model_body("uav1", "yaw"))
    assert [(s.vehicle, s.actuator) for s in store.load()] == [("uav1", "yaw")]


def test_store_refuses_names_that_could_leave_the_directory(tmp_path):
    store = ModelStore(tmp_path)
    with pytest.raises(ValueError, match="vehicle"):
        store.save("..", "roll", "{}", ok=False)
    with pytest.raises(ValueError, match="actuator"):
        store.save("uav1", "../../etc", "{}", ok=False)


def test_unusable_state_dir_is_a_clear_error(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(StateError, match="not writable"):
        ModelStore(tmp_path / "file" / "state")


def test_atomic_write_replaces_whole_files(tmp_path):
    path = tmp_path / "a" / "m.json"
    atomic_write(path, "one")
    atomic_write(path, "two")
    assert path.read_text() == "two" and [p.name for p in path.parent.iterdir()] == ["m.json"]


def test_store_follows_no_symbolic_link_and_reads_only_regular_files(tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "roll.json").write_text(model_body("uav1", "roll"))
    root = tmp_path / "state"
    store = ModelStore(root)
    (root / "uav1").symlink_to(outside, target_is_directory=True)
    (root / "uav2").mkdir()
    os.mkfifo(root / "uav2" / "roll.json")  # would block a plain open() forever
    (root / "uav2" / "pitch.json").symlink_to(outside / "roll.json")
    (root / "uav2" / "yaw.json").write_text(model_body("uav2", "yaw"))
    assert [(s.vehicle, s.actuator) for s in store.load()] == [("uav2", "yaw")]
    with pytest.raises(OSError):  # a write never lands outside the state dir through the link
        store.save("uav1", "roll", model_body("uav1", "roll"), ok=True)
    assert (outside / "roll.json").read_text() == model_body("uav1", "roll") and store.write_errors == 1
    assert sorted(p.name for p in outside.iterdir()) == ["roll.json"]


def test_store_skips_deep_and_huge_files_and_removes_stale_temporaries(tmp_path):
    store = ModelStore(tmp_path)
    (tmp_path / "uav1").mkdir()
    (tmp_path / "uav1" / "deep.json").write_text("[" * 200_000 + "]" * 200_000)
    (tmp_path / "uav1" / "wide.json").write_text('{"pad": "' + "x" * (5 << 20) + '"}')
    stale = tmp_path / "uav1" / ".roll.json.0123456789ab.tmp"
    stale.write_text("half a wri")
    (tmp_path / "uav1" / "roll.json").write_text(model_body("uav1", "roll"))
    assert [(s.vehicle, s.actuator) for s in store.load()] == [("uav1", "roll")]
    assert not stale.exists()


def test_options_from_command_line_and_file(tmp_path):
    toml = tmp_path / "serve.toml"
    toml.write_text('[serve]\nwindow_s = 30\nupdate_s = 2\norder = 2\nstate_dir = "st"\n'
                    '[[actuator]]\nvehicle = "uav1"\nname = "roll"\nrate_hz = 100\nhorizon = 16\n')
    cfg = from_args(["--config", str(toml), "--update-s", "3", "--keys", "servoid/fleet-a/**"])
    p = cfg.pipeline
    # No horizon anywhere: chosen from the data; the actuator's own table fixes it.
    assert (p.window_s, p.update_s, p.identification.order, p.identification.horizon) == (30, 3, 2, None)
    assert p.options("uav1", "roll").horizon == 16 and p.options("uav1", "roll").order == 2
    assert cfg.state_dir == tmp_path / "st" and cfg.actuators == (("uav1", "roll"),)
    assert cfg.listen == ("tcp/127.0.0.1:7447",) and cfg.keys == "servoid/fleet-a/**"
    assert from_args(["--forgetting", "0.999"]).pipeline.mode == "forgetting"


def test_recording_segments_from_command_line_and_file(tmp_path):
    assert from_args([]).rrd_segment_bytes == 1 << 30
    assert from_args(["--rrd-segment-mib", "0.5"]).rrd_segment_bytes == 512 << 10
    assert from_args(["--rrd-segment-mib", "0"]).rrd_segment_bytes is None  # one file
    toml = tmp_path / "serve.toml"
    toml.write_text('[serve]\nrrd = "run.rrd"\nrrd_segment_mib = 64\n')
    cfg = from_args(["--config", str(toml)])
    assert cfg.rrd == tmp_path / "run.rrd" and cfg.rrd_segment_bytes == 64 << 20


@pytest.mark.parametrize("argv, match", [
    (["--rrd-segment-mib", "-1"], "--rrd-segment-mib must be"),
    (["--listen", "tcp/0.0.0.0:7447"], "refused"),
    (["--window-s", "10", "--forgetting", "0.99"], "exclude each other"),
    (["--order", "two"], "order must be"),
    (["--order", "12", "--horizon", "10"], "smaller than horizon"),
    (["--order", "60"], "smaller than the largest horizon"),
    (["--window-s", "-1"], "must be positive"),
    (["--keys", "servoid/*/*/model"], "matches no sample stream"),
    (["--rerun-connect", "rerun+http://10.1.2.3:9876/proxy"], "loopback"),
    (["--id", "a/b"], "--id"),
    (["--config", "/nonexistent/serve.toml"], "No such file"),
    (["--bogus"], "unrecognized"),
])
def test_bad_options_exit_2_with_one_line(argv, match, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert match in err and err.count("\n") == 1 and err.startswith("servoid serve: ")


def test_bad_toml_is_a_config_error(tmp_path):
    toml = tmp_path / "serve.toml"
    toml.write_text("[serve]\nwindow = 3\n")
    with pytest.raises(ConfigError, match="unknown"):
        from_args(["--config", str(toml)])


def test_deferred_writes_keep_the_latest_body_once_per_period_and_never_overwrite_a_newer_one(tmp_path):
    """``save_later`` (a tracked update repeating its verdict): one write per stream and period, the latest body;
    a ``save`` meanwhile wins over what waits; ``close`` writes what is left, so a clean stop loses nothing."""
    store = ModelStore(tmp_path, repeat_period_s=3600.0)  # nothing comes due while the test runs
    bodies = [model_body("uav1", "roll").replace('"samples": 200', f'"samples": {n}') for n in (201, 202, 203)]
    assert len(set(bodies)) == 3
    store.save("uav1", "roll", bodies[0], ok=True)
    for body in bodies[1:]:
        store.save_later("uav1", "roll", body, ok=True)
    store.save_later("uav1", "pitch", model_body("uav1", "pitch"), ok=True)
    assert (tmp_path / "uav1" / "roll.json").read_text() == bodies[0]  # not yet: the writer waits for the period
    newer = model_body("uav1", "pitch", "uncertain")
    store.save("uav1", "pitch", newer, ok=False)  # a new verdict: written now, the waiting body dropped
    store.close()
    assert (tmp_path / "uav1" / "roll.json").read_text() == bodies[2]
    assert (tmp_path / "uav1" / "roll.ok.json").read_text() == bodies[2]
    assert (tmp_path / "uav1" / "pitch.json").read_text() == newer and store.deferred_writes == 1
    # A body the writer took before a newer save landed is not written over it afterwards.
    store._write(("uav1", "pitch"), model_body("uav1", "pitch"), True, sequence=1)
    assert (tmp_path / "uav1" / "pitch.json").read_text() == newer


def test_the_writer_thread_writes_a_deferred_body_when_it_comes_due(tmp_path):
    store = ModelStore(tmp_path, repeat_period_s=0.05)
    store.save_later("uav1", "roll", model_body("uav1", "roll"), ok=False)
    deadline = time.monotonic() + 30
    while store.deferred_writes == 0 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert (tmp_path / "uav1" / "roll.json").read_text() == model_body("uav1", "roll")
    assert not (tmp_path / "uav1" / "roll.ok.json").exists()
    store.close()
    assert store.deferred_writes == 1


def test_an_update_between_judgements_repeats_its_judgements_verdict_and_a_new_judgement_does_not():
    """What the service writes before the put and what it defers (``_verdict``): on a real stream, each tracked
    update has the verdict of the judgement it tracks (only its window's counts differ), every judgement a new one."""
    from servoid.service.app import _verdict
    from servoid.service.pipeline import Pipeline, PipelineConfig
    from servoid.sim import simulate_closed_loop
    from service_helpers import quiet, to_batches

    servo = quiet("servo")
    data = simulate_closed_loop(servo, 30_000, np.random.default_rng(4)).signals
    pipeline = Pipeline(PipelineConfig(window_s=50.0, update_s=10.0))
    updates = [u for k, b in enumerate(to_batches(data, "uav1", "roll", 500))
               for u in pipeline.on_batch(b, now=2.5 * k).models]
    by_block = {u.block: u for u in updates}
    judged: dict[int, tuple] = {}
    kinds = set()
    for u in updates:
        if "judged_at_block" in u.model.info:
            kinds.add("between")
            assert _verdict(u.model) == judged[u.model.info["judged_at_block"]]
            assert u.to_json(identified_at=0.0) != by_block[u.model.info["judged_at_block"]].to_json(identified_at=0.0)
        else:
            kinds.add("judged")
            assert _verdict(u.model) not in judged.values()
            judged[u.block] = _verdict(u.model)
    assert kinds == {"between", "judged"} and len(judged) >= 3
