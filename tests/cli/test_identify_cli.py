"""``servoid identify`` and ``servoid sim dataset``: the CLI contracts of docs/contracts.md."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from servoid.cli import main as cli_main
from servoid.core import Model, frequency_response_error
from servoid.sim import plant


@pytest.fixture(scope="module")
def servo_csv(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    out, truth = d / "servo.csv", d / "truth.json"
    rc = cli_main(["sim", "dataset", "--plant", "servo", "--samples", "40000", "--seed", "3",
                   "--out", str(out), "--truth", str(truth)])
    assert rc == 0
    return out, truth


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "servoid.cli", *args], capture_output=True, text=True, timeout=120)


def test_dataset_and_identify_json_round_trip(servo_csv):
    """Subprocess, as a user runs it: one JSON object on stdout, model close to the truth."""
    csv_path, truth_path = servo_csv
    proc = run_cli("identify", str(csv_path), "--order", "2", "--json")
    assert proc.returncode == 0, proc.stderr
    obj = json.loads(proc.stdout)  # exactly one object: json.loads rejects trailing data
    assert obj["schema"] == "servoid.model/1" and obj["status"] == "ok" and obj["order"] == 2
    assert obj["ts"] == 0.005  # not 0.004999999999999005: rounded to the digits the t column supports
    assert set(obj) >= {"method", "a", "b", "c", "d", "poles", "singular_values", "fit"}
    model, truth = Model.from_dict(obj), Model.from_json(truth_path.read_text())
    assert frequency_response_error(model, truth) < 0.15
    assert obj["fit"]["correlation_fit_pct"] > 80


def test_truth_file_is_the_registered_plant(servo_csv):
    truth = Model.from_json(servo_csv[1].read_text())
    np.testing.assert_allclose(np.sort_complex(truth.poles()), np.sort_complex(plant("servo").truth.poles()))


def test_human_report_with_truth_and_holdout(servo_csv, capsys):
    csv_path, truth_path = servo_csv
    assert cli_main(["identify", str(csv_path), "--order", "2", "--holdout", "0.25",
                     "--truth", str(truth_path)]) == 0
    out = capsys.readouterr().out
    assert re.search(r"wn=(7\.[6-9]|8\.[0-4])\d* Hz, zeta=0\.[23]", out), out
    assert "true pole" in out and "holdout_correlation_fit_pct" in out
    assert "structure: horizon" in out and "95 % band" in out and "truth inside the 95 % band" in out
    err = float(out.split("frequency-response error vs truth:")[1].split()[0])
    assert err < 0.2


def test_npz_input_and_mimo_names(tmp_path, capsys):
    out = tmp_path / "mimo.npz"
    assert cli_main(["sim", "dataset", "--plant", "mimo2x2", "--samples", "30000", "--out", str(out)]) == 0
    capsys.readouterr()
    assert cli_main(["identify", str(out), "--r", "r1,r2", "--u", "u1,u2", "--y", "y1,y2",
                     "--order", "4", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["order"] == 4 and np.array(obj["b"]).shape == (4, 2) and np.array(obj["c"]).shape == (2, 4)


def write(path, text):
    path.write_text(text)
    return path


def _csv(rows: int, r=lambda k: np.sin(0.3 * k), extra_row: str = "") -> str:
    lines = ["t,r,u,y"] + [f"{0.01 * k},{r(k)},{np.cos(0.1 * k)},{np.sin(0.2 * k + 1)}" for k in range(rows)]
    return "\n".join(lines) + ("\n" + extra_row if extra_row else "") + "\n"


BAD_INPUTS = {
    "missing file": (None, "no such file"),
    "missing column": ("t,r,u\n0,1,2\n0.01,2,3\n", "column(s) y for y not found; available: t, r, u"),
    "non-numeric cell": (_csv(50, extra_row="0.5,abc,1,2"), "non-numeric cell 'abc'"),
    "nan cell": (_csv(50, extra_row="0.5,nan,1,2"), "non-finite"),
    "ragged row": (_csv(50, extra_row="0.5,1,2"), "3 cells, header has 4"),
    "time going backwards": ("t,r,u,y\n0,1,2,3\n0.02,1,2,3\n0.01,1,2,3\n", "does not increase"),
    "too few samples": (_csv(60), "insufficient_data"),
    "constant r": (_csv(3000, r=lambda k: 1.0), "insufficient_excitation"),
    "empty file": ("", "empty file"),
    "wrong extension": ("x", "unsupported file type"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS), ids=list(BAD_INPUTS))
def test_bad_input_exit_2_one_line(case, tmp_path, capsys):
    text, expected = BAD_INPUTS[case]
    name = "data.txt" if case == "wrong extension" else "data.csv"
    path = tmp_path / name if text is None else write(tmp_path / name, text)
    rc = cli_main(["identify", str(path)])
    captured = capsys.readouterr()
    assert rc == 2
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in captured.err
    assert expected in lines[0]


def test_mismatched_lengths_in_npz(tmp_path, capsys):
    path = tmp_path / "bad.npz"
    np.savez(path, r=np.zeros(100), u=np.zeros(90), y=np.zeros(100))
    assert cli_main(["identify", str(path), "--ts", "0.01"]) == 2
    assert "same number of samples" in capsys.readouterr().err


def test_status_json_still_printed_on_failure(tmp_path, capsys):
    path = write(tmp_path / "c.csv", _csv(3000, r=lambda k: 1.0))
    assert cli_main(["identify", str(path), "--json"]) == 2
    captured = capsys.readouterr()
    obj = json.loads(captured.out)
    assert obj["status"] == "insufficient_excitation" and obj["message"]
    assert obj["order"] == 0


def test_bad_flags_exit_2_without_traceback():
    proc = run_cli("identify", "x.csv", "--order", "zero")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "order must be a positive integer or 'auto'" in proc.stderr


def test_unknown_command_and_help(capsys):
    assert cli_main(["frobnicate"]) == 2
    assert "unknown command" in capsys.readouterr().err
    assert cli_main([]) == 0
    assert "identify" in capsys.readouterr().out


def test_gap_in_time_column_becomes_a_segment(tmp_path, capsys):
    """A jump in ``t`` splits the data into segments instead of pairing samples across the gap."""
    from servoid.edge.files import load_signals

    rows = ["t,r,u,y"] + [f"{0.01 * k + (5.0 if k >= 100 else 0.0)},{k % 7},{k % 5},{k % 3}" for k in range(200)]
    path = write(tmp_path / "gap.csv", "\n".join(rows) + "\n")
    sig = load_signals(path, r=["r"], u=["u"], y=["y"])
    assert sig.ts == pytest.approx(0.01)
    assert sig.segment_bounds() == [(0, 100), (100, 200)]


def test_sample_period_from_a_t_column_keeps_only_supported_digits():
    from pathlib import Path

    from servoid.edge.files import sample_period

    rng = np.random.default_rng(5)
    exact = np.arange(5000) * 0.005  # steps like 0.004999999999999005 after the subtraction
    assert sample_period(exact, Path("x.csv"))[0] == 0.005
    jittered = exact + rng.normal(0.0, 2e-6, exact.size)  # a logger's µs jitter: four digits are real
    ts = sample_period(jittered, Path("x.csv"))[0]
    assert ts == pytest.approx(0.005, rel=1e-5) and len(repr(ts)) <= len("0.005001")
    odd = np.arange(300) * 0.0123456789  # every digit of an odd period survives
    assert sample_period(odd, Path("x.csv"))[0] == 0.0123456789
