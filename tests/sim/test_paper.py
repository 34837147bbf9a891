"""The paper's studies (sim/paper.py, servoid/paper_cmd.py): machinery only, never the long-study
numbers (those are in docs/REPORT.md and regenerate with ``servoid paper montecarlo`` / ``table1``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from servoid.core.lti import from_continuous
from servoid.sim.studies import paper
from servoid.sim.plants.closed_loop import simulate_closed_loop
from servoid.sim.plants.flight import induction_motor_matrices

from servoid import paper_cmd


def test_montecarlo_command_writes_figures_summary_and_recording(tmp_path, capsys):
    out = tmp_path / "mc"
    assert paper_cmd.montecarlo_main(["--runs", "3", "--samples", "4000", "--out", str(out)]) == 0
    for name in ("bode_tracking.png", "bode_compare.png", "poles.png", "summary.json", "summary.md",
                 "montecarlo.rrd"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"] == 3 and summary["samples"] == 4000 and summary["seeds"] == [0, 1, 2]
    assert list(summary["methods"]) == list(paper.MC_METHODS)
    for s in summary["methods"].values():
        assert s["runs"] == 3 and len(s["fr_error_runs"]) == 3 and len(s["pole_error_runs"]) == 3
        for key in ("fr_error_median", "fr_error_p90", "pole_error_median", "pole_error_p90"):
            assert key in s
    printed = capsys.readouterr().out
    assert "| method |" in printed and all(f"| {m} |" in printed for m in paper.MC_METHODS)
    # The recording: the truth and every method's Bode curves per 1-based pair, and a layout (one tab per method).
    from rerun.chunk import RrdReader

    reader = RrdReader(str(out / "montecarlo.rrd"))
    paths = {c.entity_path for c in reader.stream().to_chunks()}
    pairs = {f"y{i}_u{j}" for i in (1, 2) for j in (1, 2)}
    assert {f"/truth/bode/magnitude_db/{p}" for p in pairs} <= paths
    assert {f"/{m}/bode/magnitude_db/{p}" for m in paper.MC_METHODS for p in pairs} <= paths
    assert not any("y0_" in p or "_u0" in p for p in paths)
    tabs = [c for store in reader.blueprints() for c in reader.stream(store=store).to_chunks()
            if c.entity_path.startswith("/container/")]
    names = {n[0] for c in tabs for f in c.to_record_batch().schema if f.name.endswith("display_name")
             for n in c.to_record_batch().column(f.name).to_pylist()}
    assert set(paper.MC_METHODS) <= names


def test_montecarlo_is_deterministic_and_run_k_uses_seed_k():
    a = paper.monte_carlo(2, samples=3000, methods=("corr",), settings={"corr": {"horizon": 20}})
    b = paper.monte_carlo(1, samples=3000, methods=("corr",), settings={"corr": {"horizon": 20}}, first_seed=1)
    assert a.seeds == (0, 1) and b.seeds == (1,)
    assert a.methods["corr"].fr_error[1] == b.methods["corr"].fr_error[0]
    np.testing.assert_array_equal(a.methods["corr"].amplitude[1], b.methods["corr"].amplitude[0])
    assert a.methods["corr"].poles.shape == (2, 4)


def test_table1_json_prints_exactly_the_contract(capsys):
    assert paper_cmd.table1_main(["--json"]) == 0
    out = capsys.readouterr().out
    obj = json.loads(out)
    assert list(obj) == ["t", "rr_error_pct", "lm_error_pct"]
    assert obj["t"] == [9, 13, 17, 21]
    for key in ("rr_error_pct", "lm_error_pct"):
        assert len(obj[key]) == 4 and all(isinstance(v, float) and v >= 0 for v in obj[key])
    assert out.strip() == json.dumps(obj)


@pytest.mark.parametrize("rpm", [750.0, 1200.0])
def test_grey_box_recovers_rr_and_lm_from_the_true_model(rpm):
    w = paper.rpm_to_rad_s(rpm)
    p = paper.physical_parameters(paper.induction_motor_spec(w).truth, w)
    assert p["rr_error_pct"] < 1e-6 and p["lm_error_pct"] < 1e-6 and p["residual"] < 1e-9


def test_speed_step_plant_changes_the_electrical_speed():
    """The plant at speed ω is the paper's model with p ω (pole pairs 2) in A, sampled at ts."""
    for rpm in (750.0, 1200.0):
        w = paper.rpm_to_rad_s(rpm)
        a, b, c = induction_motor_matrices(omega_r=w, pole_pairs=2)
        assert a[3, 2] == pytest.approx(2 * w) and a[2, 3] == pytest.approx(-2 * w)
        want = from_continuous(a, b, c, np.zeros((2, 2)), 1e-4)
        np.testing.assert_allclose(paper.induction_motor_spec(w).truth.a, want.a, rtol=1e-12, atol=1e-15)
    assert paper.rpm_to_rad_s(1500.0) == pytest.approx(157.08, abs=1e-3)  # the paper's §4.1 speed


def test_speed_step_without_a_change_equals_the_batch_simulator():
    spec = paper.induction_motor_spec()
    step = paper.simulate_speed_step(spec, spec, 1234, 5000, np.random.default_rng(3))
    batch = simulate_closed_loop(spec, 5000, np.random.default_rng(3)).signals
    np.testing.assert_allclose(step.y, batch.y, rtol=0, atol=1e-12 * np.abs(batch.y).max())
    np.testing.assert_allclose(step.u, batch.u, rtol=0, atol=1e-12 * np.abs(batch.u).max())
    np.testing.assert_array_equal(step.r, batch.r)


def test_speed_step_carries_the_state_across_the_switch():
    """Switching at sample n = simulating the new loop from the old loop's state at n (no jump)."""
    before = paper.induction_motor_spec(paper.rpm_to_rad_s(750))
    after = paper.induction_motor_spec(paper.rpm_to_rad_s(1200))
    sig = paper.simulate_speed_step(before, after, 2000, 4000, np.random.default_rng(0))
    jump = np.abs(np.diff(sig.y, axis=0))
    assert jump[1999].max() < 5 * np.median(jump.max(axis=1))  # nothing special at the switch


def test_table1_machinery_with_the_restart_strategy_counts_samples_since_the_step():
    cfg = paper.Table1Config(times=(8.5, 9.0), horizon=20)
    res = paper.table1_experiment(cfg)
    assert res.samples_used == (5000, 10000) and res.status == ("ok", "ok")
    assert all(np.isfinite(res.rr_error_pct)) and all(np.isfinite(res.lm_error_pct))


def test_cramer_rao_bound_falls_as_one_over_root_n():
    a, b = paper.rr_lm_information(10_000, points=500), paper.rr_lm_information(40_000, points=500)
    assert b["rr_std_pct"] == pytest.approx(a["rr_std_pct"] / 2, rel=1e-9)
    assert b["lm_std_pct"] == pytest.approx(a["lm_std_pct"] / 2, rel=1e-9)


@pytest.mark.parametrize("main,argv", [
    (paper_cmd.montecarlo_main, ["--runs", "0"]),
    (paper_cmd.montecarlo_main, ["--methods", "corr,bogus"]),
    (paper_cmd.montecarlo_main, ["--samples", "many"]),
    (paper_cmd.table1_main, ["--strategy", "guess"]),
    (paper_cmd.table1_main, ["--sensor-noise", "-1"]),
    (paper_cmd.table1_main, ["--unknown"]),
])
def test_bad_arguments_exit_2_with_one_line(main, argv, capsys):
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert len(captured.err.strip().splitlines()) == 1
