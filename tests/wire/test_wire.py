"""The sample-batch codec and key builders of ``servoid.core.wire``."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servoid.core.errors import DataShapeError
from servoid.core.wire import (DecodeError, SampleBatch, liveliness_key, link_status_key, model_key,
                               parse_stream_key, samples_key)


def batch(n=5, n_r=1, n_u=2, n_y=1, seg=3, seq=7) -> SampleBatch:
    rng = np.random.default_rng(n)
    t = (np.arange(n, dtype=np.uint64) * 4000 + 2**40)
    return SampleBatch.of("uav1", "roll", seg, seq, 250.0, t, rng.standard_normal((n, n_r)),
                       rng.standard_normal((n, n_u)), rng.standard_normal((n, n_y)))


def test_round_trip_keeps_everything_including_nan_and_large_timestamps():
    b = batch()
    y = b.y.copy()
    y[2] = np.nan
    b = SampleBatch.of(b.vehicle, b.actuator, b.segment_id, b.seq, b.rate_hz, b.t_us, b.r, b.u, y)
    d = SampleBatch.decode(b.encode())
    assert (d.vehicle, d.actuator, d.segment_id, d.seq, d.rate_hz) == ("uav1", "roll", 3, 7, 250.0)
    np.testing.assert_array_equal(d.t_us, b.t_us)
    assert d.t_us.dtype == np.uint64 and int(d.t_us[0]) == 2**40
    for name in ("r", "u", "y"):
        np.testing.assert_array_equal(getattr(d, name), getattr(b, name))


def test_empty_batch_round_trips():
    b = batch(n=0)
    assert len(SampleBatch.decode(b.encode())) == 0


@pytest.mark.parametrize("mutate, match", [
    (lambda raw: raw[:10], "truncated"),
    (lambda raw: b"XXXX" + raw[4:], "magic"),
    (lambda raw: raw[:4] + struct.pack("<H", 9) + raw[6:], "version 9"),
    (lambda raw: raw + b"\0", "length"),
    (lambda raw: raw[:-1], "length"),
    (lambda raw: raw[:8] + struct.pack("<I", 10**7) + raw[12:], "too large"),
])
def test_malformed_bytes_raise_decode_error(mutate, match):
    with pytest.raises(DecodeError, match=match):
        SampleBatch.decode(mutate(batch().encode()))


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(max_size=400))
def test_random_bytes_never_crash(data):
    try:
        SampleBatch.decode(data)
    except DecodeError:
        pass


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.integers(0, 200), st.integers(0, 2**64 - 1))
def test_bit_flips_are_rejected_or_decode_consistently(pos, value):
    raw = bytearray(batch().encode())
    raw[pos % len(raw)] = value % 256
    try:
        d = SampleBatch.decode(bytes(raw))
    except DecodeError:
        return
    assert len(d) == len(d.t_us) == len(d.r)


def test_keys_follow_design_and_reject_wildcards():
    assert samples_key("uav1", "roll") == "servoid/uav1/roll/samples"
    assert model_key("uav1", "roll") == "servoid/uav1/roll/model"
    assert link_status_key("uav1") == "servoid/uav1/link/status"
    assert liveliness_key("driver", "mavlink-1") == "servoid/@live/driver/mavlink-1"
    assert parse_stream_key("servoid/uav1/roll/samples") == ("uav1", "roll", "samples")
    for bad in ("*", "a/b", "", "x" * 65, "$x", "**"):
        with pytest.raises(DataShapeError):
            samples_key(bad, "roll")
