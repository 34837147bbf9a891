"""Hostile documents and state: nested TOML/JSON, FIFOs, huge cells, decompression bombs, random
state files, absurd rates and windows — each a one-line error (exit 2) or a skipped file, never a
traceback, a hang or a blown memory (docs/resources.md, "Files" and "State directory")."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hostile_bound import time_bound
from servoid.core.errors import DataFileError
from servoid.core.model import Model
from servoid.core.wire import DecodeError, SampleBatch
from servoid.edge import files
from servoid.edge.documents import MAX_DEPTH, DocumentError, loads_json, loads_toml, read_text
from servoid.service.state import ModelStore

FUZZ = settings(derandomize=True, database=None, deadline=None, max_examples=120)


def one_line_exit_2(*args: str, timeout: float = 60) -> str:
    proc = subprocess.run([sys.executable, "-m", "servoid.cli", *args], capture_output=True, text=True,
                          timeout=timeout)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return lines[0]


def nested_json(depth: int) -> str:
    return '{"a":' * depth + "1" + "}" * depth


def nested_toml(depth: int) -> str:
    return "x = " + "[" * depth + "1" + "]" * depth + "\n"


@FUZZ
@given(st.integers(1, 3000), st.sampled_from(["json", "toml"]))
def test_nesting_is_bounded_at_any_depth(depth, kind):
    text, loads = (nested_json(depth), loads_json) if kind == "json" else (nested_toml(depth), loads_toml)
    with time_bound(5.0):
        if depth + (kind == "toml") <= MAX_DEPTH:
            loads(text, "doc")
        else:
            with pytest.raises(DocumentError, match="nested deeper"):
                loads(text, "doc")


def test_a_fifo_is_refused_not_waited_on(tmp_path):
    fifo = tmp_path / "m.toml"
    os.mkfifo(fifo)
    with time_bound(5.0), pytest.raises(DocumentError, match="not a regular file"):
        read_text(fifo, "mapping file")
    assert "not a regular file" in one_line_exit_2("identify", str(tmp_path / "x.tlog"), "--mapping", str(fifo),
                                                   timeout=30)


@pytest.mark.parametrize("what", ["mapping", "serve-config", "truth"])
def test_deeply_nested_documents_on_the_command_line(tmp_path, what):
    if what == "truth":
        path = tmp_path / "truth.json"
        path.write_text(nested_json(100_000))
        line = one_line_exit_2("serve", "--truth", str(path))
    else:
        path = tmp_path / "doc.toml"
        path.write_text(nested_toml(100_000))
        line = (one_line_exit_2("identify", str(tmp_path / "x.tlog"), "--mapping", str(path)) if what == "mapping"
                else one_line_exit_2("serve", "--config", str(path)))
    assert "nested deeper" in line


def test_a_csv_cell_over_the_field_limit(tmp_path):
    path = tmp_path / "big.csv"
    path.write_text("t,r,u,y\n0," + "1" * (200 << 10) + ",1,1\n")
    assert "not a readable CSV" in one_line_exit_2("identify", str(path), "--r", "r", "--u", "u", "--y", "y")


def test_an_npz_is_bounded_by_what_its_members_really_decompress_to(tmp_path, monkeypatch):
    """Deflated zeros: 32 MiB of array in a few kB of file; refused while reading, past the bound."""
    path = tmp_path / "bomb.npz"
    np.savez_compressed(path, t=np.arange(10.0), y=np.zeros(4 << 20))
    assert path.stat().st_size < 100_000
    monkeypatch.setattr(files, "MAX_NPZ_BYTES", 8 << 20)
    with pytest.raises(DataFileError, match="decompresses to more than 8 MiB"):
        files.read_columns(path)
    monkeypatch.setattr(files, "MAX_NPZ_BYTES", 64 << 20)
    assert len(files.read_columns(path).data["y"]) == 4 << 20


def test_a_zip_size_field_that_lies_does_not_pass_the_check(tmp_path):
    """The member's declared size is rewritten larger than its data: the shape check uses what is read."""
    path = tmp_path / "liar.npz"
    np.savez(path, y=np.zeros(10))
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("y.npy")
    assert info.file_size > 0
    with pytest.raises(DataFileError):
        files.read_columns(_with_header_shape(path, tmp_path / "liar2.npz", (10**9,)))


def _with_header_shape(src: Path, dst: Path, shape: tuple[int, ...]) -> Path:
    """A copy whose ``y`` member's npy header claims ``shape`` (data unchanged)."""
    with zipfile.ZipFile(src) as z:
        data = z.read("y.npy")
    body = data[data.index(b"\n", 10) + 1:]
    with zipfile.ZipFile(dst, "w") as z, z.open("y.npy", "w") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<f8", "fortran_order": False, "shape": shape})
        f.write(body)
    return dst


@pytest.mark.parametrize("window", ["0:inf", "0:1e308", "nan:1", "1e300:1e301"])
def test_windows_that_overflow_are_usage_errors(tmp_path, window):
    path = tmp_path / "ok.csv"
    t = np.arange(500) * 0.01
    np.savetxt(path, np.c_[t, t, t, t], delimiter=",", header="t,r,u,y", comments="")
    assert "--window" in one_line_exit_2("identify", str(path), "--window", window, "--r", "r", "--u", "u",
                                         "--y", "y")


@pytest.mark.parametrize("rate", [5e-324, 1e-4, 1e7, float("inf"), float("nan"), -200.0])
def test_absurd_rates_on_the_wire_are_decode_errors(rate):
    good = SampleBatch.of("uav1", "roll", 0, 0, 200.0, np.arange(4) * 5000, *(np.zeros(4) for _ in range(3)))
    data = bytearray(good.encode())
    struct.pack_into("<d", data, 36, rate)  # rate_hz, at byte 36 of the header
    with pytest.raises(DecodeError, match="rate_hz"):
        SampleBatch.decode(bytes(data))


def model_json(vehicle: str, actuator: str) -> str:
    m = Model(np.array([[0.9]]), np.array([[0.1]]), np.array([[1.0]]), np.zeros((1, 1)), 0.005)
    return m.to_json(vehicle=vehicle, actuator=actuator, window={"start": 0.0, "end": 1.0, "samples": 200})


@settings(FUZZ, max_examples=80)
@given(st.dictionaries(st.sampled_from(["roll.json", "roll.ok.json", "pitch.json", ".roll.json.abc.tmp", "x.json"]),
                       st.one_of(st.binary(max_size=300), st.sampled_from([b"", b"[" * 5000, b"{}", b"null"]),
                                 st.just(model_json("uav1", "yaw").encode())), max_size=5))
def test_random_state_files_are_skipped_or_loaded_never_fatal(tmp_path_factory, contents):
    root = tmp_path_factory.mktemp("state")
    store = ModelStore(root)
    (root / "uav1").mkdir()
    for name, data in contents.items():
        (root / "uav1" / name).write_bytes(data)
    (root / "uav1" / "good.json").write_text(model_json("uav1", "good"))
    with time_bound(10.0):
        loaded = store.load()
    assert ("uav1", "good") in {(s.vehicle, s.actuator) for s in loaded}
    for s in loaded:
        assert json.loads(s.body)["actuator"] == s.actuator
    assert not any(p.name.endswith(".tmp") for p in (root / "uav1").iterdir())


def test_a_closed_stdout_is_one_line_not_a_traceback(tmp_path):
    """``servoid identify … --json | head -c0``: every command, not only the service, stops with one line."""
    path = tmp_path / "ok.csv"
    t = np.arange(2000) * 0.005
    square = np.sign(np.sin(t * 3))
    np.savetxt(path, np.c_[t, square, square, square], delimiter=",", header="t,r,u,y", comments="")
    proc = subprocess.Popen([sys.executable, "-m", "servoid.cli", "identify", str(path), "--r", "r", "--u", "u",
                             "--y", "y", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()
    code = proc.wait(timeout=60)
    err = proc.stderr.read().decode()
    proc.stderr.close()
    assert code == 1 and err.strip().splitlines() == ["servoid identify: output closed; stopped"], err
