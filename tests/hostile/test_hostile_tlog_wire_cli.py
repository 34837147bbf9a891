"""Hostile tlogs (random bytes, a real flight mutated), structured wire-header mutations and
``servoid identify`` on hostile files: a clear error (exit 2, one stderr line) or a result, never a crash."""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from hostile_bound import time_bound
from servoid.core.errors import DataShapeError
from servoid.core.wire import HEADER, DecodeError, SampleBatch
from servoid.drivers.files.tlog import TlogError, TlogScan, load_tlog_signals, read_records

ROOT = Path(__file__).resolve().parents[2]
FLIGHT = ROOT / "tests" / "data" / "flight" / "px4-auav-x21-flight.tlog"
MAPPING = ROOT / "examples" / "px4-roll.toml"
FUZZ = settings(derandomize=True, database=None, deadline=None, max_examples=150)
#: A prefix of the real flight (whole records) keeps one example well under a second.
PREFIX = FLIGHT.read_bytes()[:60_000]


def tlog_only_clear_errors(data: bytes) -> None:
    with tempfile.TemporaryDirectory() as d, time_bound(20):
        path = Path(d) / "x.tlog"
        path.write_bytes(data)
        scan = TlogScan()
        records = list(read_records(path, scan))
        # Every byte is accounted for: in a record (stamp + frame), skipped while resynchronising, or truncated.
        assert sum(8 + len(r.frame) for r in records) + scan.skipped_bytes + scan.truncated_bytes == len(data)
        assert scan.records == len(records)
        try:
            load_tlog_signals(path, MAPPING)
        except (TlogError, DataShapeError) as exc:
            assert "\n" not in str(exc).strip(), exc


@FUZZ
@given(st.binary(max_size=2000))
def test_random_bytes_tlog(data):
    tlog_only_clear_errors(data)


@FUZZ
@given(st.lists(st.tuples(st.integers(0, len(PREFIX) - 1), st.integers(0, 255)), max_size=40),
       st.integers(0, len(PREFIX)))
def test_real_flight_with_flipped_bytes_and_truncation(flips, cut):
    raw = bytearray(PREFIX)
    for pos, value in flips:
        raw[pos] = value
    tlog_only_clear_errors(bytes(raw[:cut]))


def valid_batch() -> bytes:
    t = np.arange(4, dtype=np.uint64) * 10_000
    return SampleBatch.of("uav1", "roll", 0, 1, 100.0, t, np.zeros((4, 1)), np.ones((4, 2)), np.zeros((4, 1))).encode()


@settings(FUZZ, max_examples=300)
@given(st.sampled_from([0, 1, 4, 2**20, 1_000_000, 1_000_001, 2**32 - 1]),
       st.tuples(*[st.sampled_from([0, 1, 2, 64, 65, 2**16 - 1])] * 3),
       st.tuples(st.integers(0, 255), st.integers(0, 255)),
       st.sampled_from([100.0, 0.0, -1.0, float("nan"), float("inf"), 1e308]),
       st.integers(-64, 64), st.binary(max_size=8))
def test_structured_header_mutations(n, channels, names, rate, extra, name_bytes):
    raw = valid_batch()
    head = HEADER.pack(b"SVSB", 1, 0, n, *channels, *names, 0, 1, rate)
    body = raw[HEADER.size:]
    body = name_bytes + body[max(0, -extra):] if extra < 0 else name_bytes + body + b"\0" * extra
    with time_bound(5):
        try:
            d = SampleBatch.decode(head + body)
        except DecodeError:
            return
    assert len(d.t_us) == len(d.r) == len(d.u) == len(d.y)


HOSTILE_FILES = {
    "empty.csv": b"", "header.csv": b"t,r,u,y\n", "nan.csv": b"t,r,u,y\n0,nan,1,1\n0.01,inf,1,1\n",
    "ragged.csv": b"t,r,u,y\n0,1\n", "binary.csv": bytes(range(256)), "bad.npz": b"PK\x03\x04junk",
    "bad.tlog": bytes(range(256)) * 4, "cut.tlog": PREFIX[:5000], "nothing.txt": b"x",
}


def test_identify_cli_on_hostile_files_exits_2_with_one_line():
    with tempfile.TemporaryDirectory() as d:
        for name, data in HOSTILE_FILES.items():
            path = Path(d) / name
            path.write_bytes(data)
            args = [str(path), "--mapping", str(MAPPING)] if name.endswith(".tlog") else \
                [str(path), "--r", "r", "--u", "u", "--y", "y"]
            proc = subprocess.run([sys.executable, "-m", "servoid.cli", "identify", *args],
                                  capture_output=True, text=True, timeout=60)
            lines = proc.stderr.strip().splitlines()
            assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, (name, proc.stderr)
