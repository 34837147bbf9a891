"""Vehicle bundles (``servoid/<vehicle>/@all/samples``): the framing, the keys a receiver subscribes to, and what
zenoh's own key matching makes of them (docs/contracts.md, "Zenoh")."""

from __future__ import annotations

import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from servoid.core.errors import DataShapeError
from servoid.core.wire import (BUNDLE_HEADER, SAMPLES_KEYS, DecodeError, SampleBatch, bundle_key, bundle_parts,
                               bundle_subscriptions, bundle_vehicle, encode_bundle, peek, shard_keys)


def batches(vehicle="uav1", actuators=("roll", "pitch", "yaw"), n=40, seq=5) -> list[SampleBatch]:
    rng = np.random.default_rng(len(actuators) * 100 + n)
    t = np.arange(n, dtype=np.uint64) * 1000 + 2**33
    return [SampleBatch.of(vehicle, a, 2, seq + k, 1000.0, t, *rng.standard_normal((3, n, k + 1)))
            for k, a in enumerate(actuators)]


def test_a_bundle_gives_back_its_batches_in_order_byte_for_byte():
    parts = batches()
    bundle = encode_bundle(parts)
    out = bundle_parts(bundle)
    assert out == [b.encode() for b in parts]
    assert [peek(p).actuator for p in out] == ["roll", "pitch", "yaw"]
    decoded = SampleBatch.decode(out[2])
    np.testing.assert_array_equal(decoded.values, parts[2].values)
    assert decoded.channels == (3, 3, 3) and len(bundle) == BUNDLE_HEADER.size + sum(len(p) for p in out)


def test_a_bundle_of_one_empty_batch_round_trips():
    (empty,) = batches(actuators=("roll",), n=0)
    assert bundle_parts(encode_bundle([empty])) == [empty.encode()]


@pytest.mark.parametrize("mutate, match", [
    (lambda b: b[:5], "truncated"),
    (lambda b: b"SVSB" + b[4:], "not a sample bundle"),
    (lambda b: b[:4] + (2).to_bytes(2, "little") + b[6:], "version 2"),
    (lambda b: b[:6] + (0).to_bytes(2, "little") + b[8:], "count 0"),
    (lambda b: b[:6] + (4).to_bytes(2, "little") + b[8:], "truncated in batch 4 of 4"),
    (lambda b: b[:6] + (2).to_bytes(2, "little") + b[8:], "bytes after its 2 batches"),
    (lambda b: b[:-1], "truncated in batch 3 of 3"),
    (lambda b: b + b"\0", "1 bytes after"),
    (lambda b: b[:8 + 12] + (0).to_bytes(2, "little") + b[8 + 14:], "too large or empty"),  # n_r of batch 1 = 0
])
def test_broken_framing_is_a_decode_error(mutate, match):
    with pytest.raises(DecodeError, match=match):
        bundle_parts(mutate(encode_bundle(batches())))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_random_bytes_never_crash_the_framing(data):
    try:
        parts = bundle_parts(b"SVBN\x01\x00" + data)
    except DecodeError:
        return
    assert sum(len(p) for p in parts) == len(data) - 2


def test_an_empty_or_oversized_bundle_is_refused_when_made():
    with pytest.raises(DataShapeError, match="1 … 4096"):
        encode_bundle([])
    with pytest.raises(DataShapeError, match="1 … 4096"):
        encode_bundle([batches(actuators=("roll",), n=1)[0]] * 4097)


def test_bundle_keys_name_the_vehicle_and_only_it():
    assert bundle_key("uav-7") == "servoid/uav-7/@all/samples"
    assert bundle_vehicle("servoid/uav-7/@all/samples") == "uav-7"
    for key in ("servoid/uav1/roll/samples", "servoid/uav1/@all/model", "servoid/*/@all/samples", "x/uav1/@all/samples",
                "servoid/uav1/@all/samples/more"):
        assert bundle_vehicle(key) is None, key
    with pytest.raises(DataShapeError):
        bundle_key("uav/1")


def test_zenoh_keeps_bundles_away_from_per_actuator_subscribers_and_finds_them_for_the_service():
    """``@all`` is a verbatim chunk: zenoh matches it only literally (the contract rests on that)."""
    key = zenoh.KeyExpr(bundle_key("uav1"))
    for expr in ("servoid/**", SAMPLES_KEYS, "servoid/uav1/**", "**"):
        assert not zenoh.KeyExpr(expr).intersects(key), expr
    for expr in ("servoid/*/@all/samples", "servoid/uav1/@all/samples", "servoid/$*1/@all/samples"):
        assert zenoh.KeyExpr(expr).intersects(key), expr


@pytest.mark.parametrize("expressions, expected", [
    (["servoid/**"], ("servoid/*/@all/samples",)),
    ([SAMPLES_KEYS], ("servoid/*/@all/samples",)),
    (["servoid/uav1/roll/samples"], ("servoid/uav1/@all/samples",)),
    (["**/samples", "servoid/**/roll/samples"], ("servoid/*/@all/samples",)),
    (["servoid/$*1/*/samples", "servoid/$*3/*/samples"], ("servoid/$*1/@all/samples", "servoid/$*3/@all/samples")),
])
def test_bundle_subscriptions_keep_the_vehicle_chunk_or_widen_to_every_vehicle(expressions, expected):
    assert bundle_subscriptions(expressions) == expected


@pytest.mark.parametrize("shards", [2, 3, 7])
def test_a_shards_bundle_keys_take_exactly_its_vehicles(shards):
    vehicles = [f"uav{k}" for k in range(40)] + ["rover-a", "x_"]
    for vehicle in vehicles:
        takers = [k for k in range(shards) if any(zenoh.KeyExpr(e).intersects(zenoh.KeyExpr(bundle_key(vehicle)))
                                                  for e in bundle_subscriptions(shard_keys(k, shards)))]
        roll = zenoh.KeyExpr(f"servoid/{vehicle}/roll/samples")
        per_actuator = [k for k in range(shards)
                        if any(zenoh.KeyExpr(e).intersects(roll) for e in shard_keys(k, shards))]
        assert takers == per_actuator and len(takers) == 1, vehicle
