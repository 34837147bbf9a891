"""Hostile CSV/NPZ data files: random bytes, bad cells, ragged rows, odd arrays → DataFileError/DataShapeError."""

from __future__ import annotations

import io
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hostile_bound import time_bound
from servoid.core import DataShapeError
from servoid.edge.files import DataFileError, load_signals, read_columns

FUZZ = settings(derandomize=True, database=None, deadline=None, max_examples=120)
CELLS = ["0", "1.5", "-2", "nan", "NaN", "inf", "-inf", "1e308", "-1e308", "1e999", "abc", "", " ", "0x10",
         "1_000", "True", '"3"', "\x00", "1e-320", "9" * 400, "١", "−1"]


def load_only_clear_errors(name: str, data: bytes, *, ts=None) -> None:
    with tempfile.TemporaryDirectory() as d, time_bound(10):
        path = Path(d) / name
        path.write_bytes(data)
        try:
            read_columns(path)
            load_signals(path, r=["r"], u=["u"], y=["y"], ts=ts)
        except (DataFileError, DataShapeError) as exc:  # the file, or the Signals checks
            assert "\n" not in str(exc).strip(), exc


@FUZZ
@given(st.binary(max_size=600), st.sampled_from(["x.csv", "x.npz"]))
def test_random_bytes(data, name):
    load_only_clear_errors(name, data)


@FUZZ
@given(st.binary(max_size=300))
def test_random_bytes_behind_a_zip_header(data):
    load_only_clear_errors("x.npz", b"PK\x03\x04" + data)


header = st.lists(st.sampled_from(["t", "r", "u", "y", "r", "", " t", "x"]), min_size=1, max_size=6)
rows = st.lists(st.lists(st.sampled_from(CELLS), min_size=0, max_size=7), max_size=30)


@FUZZ
@given(header, rows, st.sampled_from([None, 0.01, 0.0, -1.0, float("nan"), float("inf")]))
def test_random_csv_text(names, body, ts):
    text = ",".join(names) + "\n" + "\n".join(",".join(r) for r in body)
    load_only_clear_errors("x.csv", text.encode("utf-8", "surrogatepass"), ts=ts)


@FUZZ
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=40), st.booleans())
def test_csv_with_extreme_numbers(values, jitter):
    t = np.arange(len(values)) * 0.01
    if jitter:
        t = np.asarray(values, dtype=float)
    body = "\n".join(f"{ti!r},{v!r},{v!r},{v!r}" for ti, v in zip(t, values))
    load_only_clear_errors("x.csv", ("t,r,u,y\n" + body).encode())


ARRAYS = {
    "float": lambda n: np.linspace(0, 1, n),
    "object": lambda n: np.array([None] * n, dtype=object),
    "str": lambda n: np.array(["a"] * n),
    "complex": lambda n: np.ones(n, complex),
    "bool": lambda n: np.ones(n, bool),
    "float16": lambda n: np.full(n, np.inf, np.float16),
    "datetime": lambda n: np.zeros(n, "datetime64[s]"),
    "structured": lambda n: np.zeros(n, [("a", "f8"), ("b", "i4")]),
    "scalar": lambda n: np.float64(3.0),
    "3d": lambda n: np.zeros((n, 2, 2)),
    "2d": lambda n: np.zeros((n, 3)),
    "empty2d": lambda n: np.zeros((n, 0)),
    "uint64max": lambda n: np.full(n, 2**64 - 1, np.uint64),
}


def npz_bytes(members: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **members)
    return buf.getvalue()


def npy_with_header(shape: tuple, dtype: str = "<f8", payload: bytes = b"\0" * 64) -> bytes:
    head = np.lib.format.header_data_from_array_1_0(np.zeros(0))
    head.update(shape=shape, descr=dtype)
    out = io.BytesIO()
    np.lib.format.write_array_header_1_0(out, head)
    return out.getvalue() + payload


@FUZZ
@given(st.dictionaries(st.sampled_from(["t", "r", "u", "y", "x"]), st.tuples(st.sampled_from(sorted(ARRAYS)),
                                                                              st.integers(0, 12)), max_size=5))
def test_npz_with_odd_arrays(spec):
    load_only_clear_errors("x.npz", npz_bytes({k: ARRAYS[kind](n) for k, (kind, n) in spec.items()}))


@settings(FUZZ, max_examples=40)
@given(st.sampled_from(["t", "r", "u", "y"]),
       st.lists(st.sampled_from([0, 1, 3, 5000, 10**6, 10**12, 2**40, 2**62, 2**63]), min_size=1, max_size=3),
       st.sampled_from(["<f8", "<i8", "|u1", "<c16", "|O", "<U10", "|V8"]))
def test_npz_member_claiming_a_huge_shape(name, shape, dtype):
    """A member whose header claims more data than it holds must not allocate it."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr(name + ".npy", npy_with_header(tuple(shape), dtype))
    load_only_clear_errors("x.npz", buf.getvalue())


def test_regression_huge_npz_shape_is_a_data_file_error():
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("t.npy", npy_with_header((10**12,)))
    with tempfile.TemporaryDirectory() as d, time_bound(10):
        path = Path(d) / "huge.npz"
        path.write_bytes(buf.getvalue())
        with pytest.raises(DataFileError, match=r"array 't' claims shape \(1000000000000,\).*holds less data"):
            read_columns(path)


def test_regression_empty_array_with_a_huge_second_dimension_does_not_hang():
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("t.npy", npy_with_header((0, 10**12), payload=b""))
        z.writestr("r.npy", npy_with_header((0, 2**63), payload=b""))
    load_only_clear_errors("x.npz", buf.getvalue())


def test_regression_a_non_zip_npz_does_not_leak_its_file_handle():
    load_only_clear_errors("x.npz", b"PK\x03\x04 not a zip")  # an unclosed file is an error under -W error
