"""``servoid identify`` / ``servoid replay`` on PX4 ULogs and ArduPilot DataFlash logs, as a user runs them.

Subprocesses, so that whatever pyulog and DFReader print (from Python or, for DFReader's C indexer,
straight to file descriptor 2) would show: stdout stays the one JSON object, stderr the one line.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data" / "flight"
ULOG, ULOG_MAPPING = DATA / "px4-sample.ulg", ROOT / "examples" / "px4-roll-ulog.toml"
SMALL_ULOG, ULOG_V2_MAPPING = DATA / "px4-sample-small.ulg", ROOT / "examples" / "px4-roll-ulog-v2.toml"
PLANE = DATA / "ardupilot-plane-fragment.bin"
PLANE_MAPPING = (ROOT / "examples" / "ardupilot-plane-roll.toml").read_text()


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "servoid.cli", *args], capture_output=True, text=True, timeout=120)


@pytest.fixture
def plane_mapping(tmp_path) -> Path:
    path = tmp_path / "plane.toml"
    path.write_text(PLANE_MAPPING)
    return path


@pytest.mark.parametrize("log, mapping, status", [
    (ULOG, ULOG_MAPPING, "output_not_excited"),
    (SMALL_ULOG, ULOG_V2_MAPPING, "output_not_excited"),
    (PLANE, None, "insufficient_excitation"),
], ids=["px4-sample", "px4-sample-small", "ardupilot-plane-fragment"])
def test_real_logs_give_one_json_object_and_one_status_line(plane_mapping, log, mapping, status):
    proc = run_cli("identify", str(log), "--mapping", str(mapping or plane_mapping), "--json")
    model = json.loads(proc.stdout)  # exactly one object: json.loads rejects anything else
    assert proc.returncode == 2 and model["status"] == status
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith(f"servoid identify: {status}: ")


def test_the_acceptance_flags_on_the_ulog(tmp_path):
    proc = run_cli("identify", str(ULOG), "--mapping", str(ULOG_MAPPING), "--window", "2:6.5", "--order", "2",
                   "--horizon", "5", "--holdout", "0.5")
    assert proc.returncode == 2 and "status insufficient_data" in proc.stdout and "225 samples" in proc.stdout


@pytest.mark.parametrize("name, content, needle", [
    ("cut.ulg", "ULOG_HEAD", "defines no topics"),
    ("notes.ulg", b"flight notes\n" * 50, "not a readable ULog"),
    ("empty.bin", b"", "empty file, not a DataFlash log"),
    ("headers.bin", b"\xa3\x95\x07\x00\x01" * 400, "no DataFlash messages"),
    ("ulog.bin", "ULOG", "no DataFlash messages"),
], ids=["cut-ulog", "text-ulg", "empty-bin", "bad-headers-bin", "ulog-as-bin"])
def test_unusable_files_exit_2_with_one_line_and_nothing_on_stdout(tmp_path, plane_mapping, name, content, needle):
    if content == "ULOG_HEAD":
        content = ULOG.read_bytes()[:100]
    elif content == "ULOG":
        content = SMALL_ULOG.read_bytes()
    path = tmp_path / name
    path.write_bytes(content)
    mapping = ULOG_MAPPING if name.endswith(".ulg") else plane_mapping
    for command in ("identify", "replay") if name in ("cut.ulg", "headers.bin") else ("identify",):
        proc = run_cli(command, str(path), "--mapping", str(mapping), *(["--json"] if command == "identify" else []))
        assert proc.returncode == 2 and proc.stdout == "", (command, proc.stdout)
        assert proc.stderr.count("\n") == 1 and needle in proc.stderr and "Traceback" not in proc.stderr, command


def test_a_mapping_for_another_format_is_a_one_line_error(plane_mapping):
    proc = run_cli("replay", str(ULOG), "--mapping", str(plane_mapping))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "'PIDR.Des'" in proc.stderr
    proc = run_cli("identify", str(PLANE), "--mapping", str(ULOG_MAPPING))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert "'vehicle_rates_setpoint.roll'" in proc.stderr and "no 'vehicle_rates_setpoint' message" in proc.stderr
