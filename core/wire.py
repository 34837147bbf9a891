"""The bus contract, defined once: keys, wildcards, the name rule, the sample-batch codec and the
status payloads (docs/contracts.md).

Drivers and the service never import each other; they meet here.

Keys: ``servoid/<vehicle>/<actuator>/samples|model|status``, ``servoid/<vehicle>/link/status``,
liveliness ``servoid/@live/<role>/<id>``. Names (vehicle, actuator, role, id) are one key chunk each:
:func:`check_name`. Payloads: sample batches (below), models (``servoid.model/1``,
:func:`servoid.core.model.model_json`), a stream's health (:class:`StreamStatus`, ``servoid.status/1``)
and a link's health (:class:`LinkStatus`, ``servoid.link_status/1``).

Sample batch encoding ``application/x-servoid-samplebatch;v=1`` — little-endian, no pickle::

    offset size  field
    0      4     magic b"SVSB"
    4      2     version (uint16) = 1
    6      2     flags (uint16), reserved = 0
    8      4     n samples (uint32)
    12     2     n_r (uint16)
    14     2     n_u (uint16)
    16     2     n_y (uint16)
    18     2     name bytes: len(vehicle) (uint8) | len(actuator) (uint8)
    20     8     segment id (uint64) — changes across gaps
    28     8     batch sequence number (uint64) — per stream, +1 per batch
    36     8     rate_hz (float64)
    44     …     vehicle, actuator (UTF-8)
    …      8·n   t_us (uint64) — vehicle clock [µs]
    …      8·n·(n_r+n_u+n_y)  values (float64), row-major [r | u | y]; NaN = missing

Vehicle bundle ``application/x-servoid-samplebundle;v=1`` on ``servoid/<vehicle>/@all/samples`` — one zenoh sample
carrying sample batches of one vehicle's actuators (a driver's ``--bundle``: one put per vehicle and read instead of
one per actuator; docs/resources.md, "Vehicle bundles")::

    offset size  field
    0      4     magic b"SVBN"
    4      2     version (uint16) = 1
    6      2     count (uint16), 1 … MAX_BUNDLE
    8      …     ``count`` sample batches back to back, each as above (its header gives its length)

``@all`` is a verbatim chunk: ``servoid/**`` and ``servoid/*/*/samples`` never match it, so a subscriber to the
per-actuator keys neither sees bundles nor counts them twice.
"""

from __future__ import annotations

import functools
import json
import re
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from servoid.core.errors import DataShapeError

ENCODING = "application/x-servoid-samplebatch;v=1"
MAGIC = b"SVSB"
VERSION = 1
HEADER = struct.Struct("<4sHHIHHHBBQQd")
#: Decoding refuses batches larger than this (a hostile length field must not allocate gigabytes).
MAX_SAMPLES = 1_000_000
MAX_CHANNELS = 64
#: Sample rates a stream may declare [Hz]: one sample per 1 000 s to 1 MHz (a rate of 5e-324 Hz
#: would make a sampling period of 1e308 µs, and every time computed from it overflow).
MIN_RATE_HZ, MAX_RATE_HZ = 1e-3, 1e6
_NAME = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
BUNDLE_ENCODING = "application/x-servoid-samplebundle;v=1"
BUNDLE_MAGIC = b"SVBN"
BUNDLE_HEADER = struct.Struct("<4sHH")
#: Batches one bundle may carry (a vehicle's actuators, each with a few batches of one read).
MAX_BUNDLE = 4096
#: The key chunk of a vehicle's bundles, in place of an actuator's name.
BUNDLE_CHUNK = "@all"


#: What the service subscribes to (intersected with its ``--keys``) and answers ``get`` on.
SAMPLES_KEYS = "servoid/*/*/samples"
MODEL_KEYS = "servoid/*/*/model"
STATUS_KEYS = "servoid/*/*/status"
LINK_STATUS_KEYS = "servoid/*/link/status"
STATUS_SCHEMA = "servoid.status/1"
LINK_STATUS_SCHEMA = "servoid.link_status/1"


class DecodeError(DataShapeError):
    """Bytes that are not a valid sample batch."""


def check_name(name: str, what: str) -> str:
    """A vehicle/actuator/role/id usable as one key chunk: letters, digits, ``_`` and ``-``."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise DataShapeError(f"{what} {name!r} must be 1-64 characters of [A-Za-z0-9_-]")
    return name


#: Characters a name may end with, in the order shards take them (:func:`shard_keys`).
NAME_CHARACTERS = "0123456789abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ_-"


def shard_of(vehicle: str, shards: int) -> int:
    """The shard (of ``shards``) that serves ``vehicle``: by the last character of its name, so that
    ``uav1 … uav40`` spread evenly and a vehicle's actuators stay together."""
    return NAME_CHARACTERS.index(vehicle[-1]) % shards


def shard_keys(shard: int, shards: int) -> tuple[str, ...]:
    """The sample key expressions of shard ``shard`` of ``shards`` (docs/contracts.md, "Shards"):
    ``servoid/$*<c>/*/samples`` for every last character ``c`` of a vehicle name it serves. Shards
    share the key space through zenoh alone: each subscribes to its own expressions."""
    if not (isinstance(shards, int) and 1 <= shards <= len(NAME_CHARACTERS) and 0 <= shard < shards):
        raise DataShapeError(f"shard must be k/n with 0 <= k < n <= {len(NAME_CHARACTERS)}, got {shard}/{shards}")
    if shards == 1:
        return (SAMPLES_KEYS,)
    return tuple(f"servoid/$*{c}/*/samples" for i, c in enumerate(NAME_CHARACTERS) if i % shards == shard)


def samples_key(vehicle: str, actuator: str) -> str:
    return f"servoid/{check_name(vehicle, 'vehicle')}/{check_name(actuator, 'actuator')}/samples"


def model_key(vehicle: str, actuator: str) -> str:
    return f"servoid/{check_name(vehicle, 'vehicle')}/{check_name(actuator, 'actuator')}/model"


def status_key(vehicle: str, actuator: str) -> str:
    return f"servoid/{check_name(vehicle, 'vehicle')}/{check_name(actuator, 'actuator')}/status"


def bundle_key(vehicle: str) -> str:
    return f"servoid/{check_name(vehicle, 'vehicle')}/{BUNDLE_CHUNK}/samples"


def bundle_vehicle(key: str) -> str | None:
    """The vehicle of a bundle key ``servoid/<vehicle>/@all/samples``; ``None`` for any other key."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != "servoid" or parts[2] != BUNDLE_CHUNK or parts[3] != "samples":
        return None
    return parts[1] if _NAME.match(parts[1]) else None


def bundle_subscriptions(expressions) -> tuple[str, ...]:
    """The bundle keys to subscribe to beside per-actuator sample expressions ``servoid/<V>/…``: the vehicle chunk
    ``<V>`` kept (a shard's ``$*<c>``, a named vehicle), anything else (``**``, a key outside ``servoid/``)
    widened to every vehicle, ``servoid/*/@all/samples``. The receiver filters the batches inside by the
    original expressions (a bundle may carry actuators they leave out)."""
    out: list[str] = []
    for expr in expressions:
        parts = str(expr).split("/")
        vehicle = parts[1] if len(parts) > 2 and parts[0] == "servoid" and parts[1] != "**" else "*"
        key = f"servoid/{vehicle}/{BUNDLE_CHUNK}/samples"
        if key not in out:
            out.append(key)
    return tuple(out)


def link_status_key(vehicle: str) -> str:
    return f"servoid/{check_name(vehicle, 'vehicle')}/link/status"


def liveliness_key(role: str, ident: str) -> str:
    return f"servoid/@live/{check_name(role, 'role')}/{check_name(ident, 'id')}"


def parse_stream_key(key: str) -> tuple[str, str, str]:
    """``servoid/<vehicle>/<actuator>/<kind>`` → ``(vehicle, actuator, kind)``."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != "servoid":
        raise DataShapeError(f"not a servoid stream key: {key!r}")
    return check_name(parts[1], "vehicle"), check_name(parts[2], "actuator"), parts[3]


def _frozen(data, dtype) -> np.ndarray:
    """``data`` as a read-only array of ``dtype``: a read-only array (a decoded payload) is used as is,
    anything else is copied (a caller's array may change after the batch is built)."""
    if isinstance(data, np.ndarray) and data.dtype == dtype and not data.flags.writeable:
        return data
    out = np.array(data, dtype=dtype)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, slots=True, eq=False)
class SampleBatch:
    """Uniformly sampled values of one actuator stream, in the one row layout of servoid.

    t_us : (n,) uint64 — vehicle clock [µs]; values : (n, n_r + n_u + n_y) float64, rows ``[r | u | y]``
    (the layout of the aligner, the wire and the correlation sums), NaN = missing; n_r, n_u : channel
    counts of ``r`` and ``u`` (``y`` takes the rest). ``r``, ``u``, ``y`` are views of ``values``.
    batches : consecutive wire batches this one joins (:meth:`join`), numbered ``seq … seq + batches − 1``;
    the wire carries one at a time.
    """

    vehicle: str
    actuator: str
    segment_id: int
    seq: int
    rate_hz: float
    t_us: np.ndarray
    values: np.ndarray
    n_r: int
    n_u: int
    batches: int = 1

    @classmethod
    def of(cls, vehicle: str, actuator: str, segment_id: int, seq: int, rate_hz: float, t_us, r, u, y) -> "SampleBatch":
        """A batch from separate ``r``, ``u``, ``y`` arrays ``(n,)`` or ``(n, k)`` (simulations, tests)."""
        arrays = []
        for name, a in (("r", r), ("u", u), ("y", y)):
            a = np.array(a, dtype=np.float64)
            a = a.reshape(len(a), -1) if a.ndim == 1 else a
            if a.ndim != 2 or not 1 <= a.shape[1] <= MAX_CHANNELS:
                raise DataShapeError(f"{name}: expected (n, 1..{MAX_CHANNELS}), got {a.shape}")
            arrays.append(a)
        if not len(arrays[0]) == len(arrays[1]) == len(arrays[2]):
            raise DataShapeError(f"r, u, y lengths differ: {[len(a) for a in arrays]}")
        return cls(vehicle, actuator, segment_id, seq, rate_hz, t_us, np.hstack(arrays), arrays[0].shape[1],
                   arrays[1].shape[1])

    def __post_init__(self) -> None:
        check_name(self.vehicle, "vehicle")
        check_name(self.actuator, "actuator")
        t, values = _frozen(self.t_us, np.uint64).reshape(-1), _frozen(self.values, np.float64)
        n_r, n_u = int(self.n_r), int(self.n_u)
        n_y = (values.shape[1] if values.ndim == 2 else 0) - n_r - n_u
        if values.ndim != 2 or len(values) != len(t) or not all(1 <= c <= MAX_CHANNELS for c in (n_r, n_u, n_y)):
            raise DataShapeError(f"values: expected ({len(t)}, n_r + n_u + n_y) with 1..{MAX_CHANNELS} channels "
                                 f"each, got {values.shape} for n_r={n_r}, n_u={n_u}")
        if not (np.isfinite(self.rate_hz) and MIN_RATE_HZ <= self.rate_hz <= MAX_RATE_HZ):
            raise DataShapeError(f"rate_hz must be in [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}], got {self.rate_hz}")
        if not (0 <= int(self.segment_id) < 2**64 and 0 <= int(self.seq) < 2**64):
            raise DataShapeError("segment_id and seq must fit in uint64")
        if not (isinstance(self.batches, int) and 1 <= self.batches <= 2**64 - int(self.seq)):
            raise DataShapeError(f"batches must be a positive count of sequence numbers, got {self.batches!r}")
        for name, value in (("t_us", t), ("values", values), ("n_r", n_r), ("n_u", n_u),
                            ("rate_hz", float(self.rate_hz)), ("segment_id", int(self.segment_id)),
                            ("seq", int(self.seq))):
            object.__setattr__(self, name, value)

    @property
    def n_y(self) -> int:
        return self.values.shape[1] - self.n_r - self.n_u

    @property
    def channels(self) -> tuple[int, int, int]:
        """``(n_r, n_u, n_y)``."""
        return self.n_r, self.n_u, self.n_y

    @property
    def r(self) -> np.ndarray:
        return self.values[:, :self.n_r]

    @property
    def u(self) -> np.ndarray:
        return self.values[:, self.n_r:self.n_r + self.n_u]

    @property
    def y(self) -> np.ndarray:
        return self.values[:, self.n_r + self.n_u:]

    @property
    def last_seq(self) -> int:
        return self.seq + self.batches - 1

    def __len__(self) -> int:
        return len(self.t_us)

    def encode(self) -> bytes:
        if self.batches != 1:
            raise DataShapeError(f"a batch joining {self.batches} wire batches has no wire form: encode its parts")
        v, a = self.vehicle.encode(), self.actuator.encode()
        head = HEADER.pack(MAGIC, VERSION, 0, len(self), self.n_r, self.n_u, self.n_y,
                            len(v), len(a), self.segment_id, self.seq, self.rate_hz)
        values = self.values.astype("<f8", copy=False)
        return b"".join([head, v, a, self.t_us.astype("<u8", copy=False).tobytes(), values.tobytes()])

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> "SampleBatch":
        """Parse and validate; any malformation raises :class:`DecodeError`."""
        buf = data if isinstance(data, bytes) else bytes(data)
        return cls.join(((peek(buf), buf),))

    @classmethod
    def join(cls, parts) -> "SampleBatch":
        """One batch of the wire batches ``parts`` (``(header, payload)`` pairs, :func:`peek`), which must
        follow each other: one stream and segment, consecutive ``seq``. Their rows are concatenated as they
        are: whether the clock runs on evenly across them is the reader's to check."""
        first = parts[0][0]
        width = sum(first.channels)
        for k, (h, _) in enumerate(parts[1:], 1):
            if ((h.vehicle, h.actuator, h.segment_id, h.channels, h.rate_hz) != (first.vehicle, first.actuator,
                                                                                  first.segment_id, first.channels,
                                                                                  first.rate_hz)
                    or h.seq != first.seq + k):
                raise DataShapeError(f"batch {h.seq} does not follow batch {first.seq + k - 1} of its stream")
        t_us = [np.frombuffer(buf, dtype="<u8", count=h.n, offset=h.offset) for h, buf in parts]
        values = [np.frombuffer(buf, dtype="<f8", count=h.n * width, offset=h.offset + 8 * h.n) for h, buf in parts]
        if len(parts) > 1:  # read-only, as a single payload's views are: the batch keeps them without a copy
            t_us, values = [np.concatenate(t_us)], [np.concatenate(values)]
            t_us[0].setflags(write=False)
            values[0].setflags(write=False)
        try:
            return cls(first.vehicle, first.actuator, first.segment_id, first.seq, first.rate_hz, t_us[0],
                       values[0].reshape(-1, width), first.channels[0], first.channels[1], len(parts))
        except DataShapeError as exc:
            raise DecodeError(f"invalid sample batch: {exc}") from None


class BatchHeader(NamedTuple):
    """What :func:`peek` reads of an encoded sample batch, without building its arrays.

    channels : ``(n_r, n_u, n_y)``; first_us, last_us : the first and last sample's time (``None`` when
    it has none); offset : where its times start in the payload.
    """

    vehicle: str
    actuator: str
    segment_id: int
    seq: int
    rate_hz: float
    n: int
    channels: tuple[int, int, int]
    first_us: int | None
    last_us: int | None
    offset: int


_U64 = struct.Struct("<Q")


@functools.lru_cache(maxsize=4096)
def _names(raw: bytes, split: int) -> tuple[str, str]:
    """A batch's vehicle and actuator from their bytes, validated once per pair of names seen."""
    try:
        vehicle, actuator = raw[:split].decode(), raw[split:].decode()
    except UnicodeDecodeError:
        raise DecodeError("sample batch names are not UTF-8") from None
    try:
        return check_name(vehicle, "vehicle"), check_name(actuator, "actuator")
    except DataShapeError as exc:
        raise DecodeError(f"invalid sample batch: {exc}") from None


def peek(data: bytes) -> BatchHeader:
    """The header of an encoded sample batch, checked as :meth:`SampleBatch.decode` checks it (the values
    are not read: NaN is a valid value). Any malformation raises :class:`DecodeError`."""
    buf = data
    if len(buf) < HEADER.size:
        raise DecodeError(f"sample batch truncated: {len(buf)} bytes < header {HEADER.size}")
    magic, version, _flags, n, n_r, n_u, n_y, lv, la, seg, seq, rate = HEADER.unpack_from(buf)
    if magic != MAGIC:
        raise DecodeError(f"not a sample batch (magic {magic!r})")
    if version != VERSION:
        raise DecodeError(f"unsupported sample batch version {version} (this build reads {VERSION})")
    if n > MAX_SAMPLES or not all(1 <= c <= MAX_CHANNELS for c in (n_r, n_u, n_y)):
        raise DecodeError(f"sample batch too large or empty: n={n}, channels=({n_r}, {n_u}, {n_y})")
    pos = HEADER.size + lv + la
    expected = pos + 8 * n + 8 * n * (n_r + n_u + n_y)
    if len(buf) != expected:
        raise DecodeError(f"sample batch length {len(buf)} != {expected} from its header")
    vehicle, actuator = _names(buf[HEADER.size:pos], lv)
    if not (MIN_RATE_HZ <= rate <= MAX_RATE_HZ):  # also false for NaN
        raise DecodeError(f"invalid sample batch: rate_hz must be in [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}], got {rate}")
    first = _U64.unpack_from(buf, pos)[0] if n else None
    last = _U64.unpack_from(buf, pos + 8 * (n - 1))[0] if n else None
    return BatchHeader(vehicle, actuator, seg, seq, rate, n, (n_r, n_u, n_y), first, last, pos)


def encode_bundle(batches) -> bytes:
    """One vehicle bundle of ``batches`` (encoded :class:`SampleBatch` or their bytes), in the order given."""
    parts = [b if isinstance(b, (bytes, bytearray)) else b.encode() for b in batches]
    if not 1 <= len(parts) <= MAX_BUNDLE:
        raise DataShapeError(f"a bundle carries 1 … {MAX_BUNDLE} batches, got {len(parts)}")
    return b"".join([BUNDLE_HEADER.pack(BUNDLE_MAGIC, VERSION, len(parts)), *parts])


def bundle_parts(data: bytes) -> list[bytes]:
    """The encoded batches of a vehicle bundle, each to be read with :func:`peek`; a bundle whose framing is broken
    (magic, version, count, a batch running past its end, bytes left over) raises :class:`DecodeError`. Only the
    framing is read here: each part's own checks are :func:`peek`'s."""
    if len(data) < BUNDLE_HEADER.size:
        raise DecodeError(f"sample bundle truncated: {len(data)} bytes < header {BUNDLE_HEADER.size}")
    magic, version, count = BUNDLE_HEADER.unpack_from(data)
    if magic != BUNDLE_MAGIC:
        raise DecodeError(f"not a sample bundle (magic {magic!r})")
    if version != VERSION:
        raise DecodeError(f"unsupported sample bundle version {version} (this build reads {VERSION})")
    if not 1 <= count <= MAX_BUNDLE:
        raise DecodeError(f"sample bundle count {count} outside 1 … {MAX_BUNDLE}")
    parts, pos = [], BUNDLE_HEADER.size
    for k in range(count):
        if len(data) - pos < HEADER.size:
            raise DecodeError(f"sample bundle truncated in batch {k + 1} of {count}")
        _, _, _, n, n_r, n_u, n_y, lv, la, _, _, _ = HEADER.unpack_from(data, pos)
        if n > MAX_SAMPLES or not all(1 <= c <= MAX_CHANNELS for c in (n_r, n_u, n_y)):
            raise DecodeError(f"sample bundle: batch {k + 1} too large or empty: n={n}, channels=({n_r}, {n_u}, {n_y})")
        end = pos + HEADER.size + lv + la + 8 * n * (1 + n_r + n_u + n_y)
        if end > len(data):
            raise DecodeError(f"sample bundle truncated in batch {k + 1} of {count}")
        parts.append(data[pos:end])
        pos = end
    if pos != len(data):
        raise DecodeError(f"sample bundle has {len(data) - pos} bytes after its {count} batches")
    return parts


# --- status payloads ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class StreamStatus:
    """Health of one stream as the service sees it, published on ``servoid/<vehicle>/<actuator>/status``.

    counters : monotonic counts (batches, samples, lost batches, gaps, models, …), flattened into the
    JSON object; the ``last_*`` times are seconds (``*_host``: UNIX time, others: the vehicle clock);
    judgement_age : updates between the latest model's window and the window its verdict was judged on
    (``None`` before the first model; since the first model while none has been judged).
    """

    vehicle: str
    actuator: str
    rate_hz: float
    mode: str
    counters: Mapping[str, int]
    last_sample_time: float | None
    last_batch_host: float | None
    last_update_host: float | None
    last_update_time: float | None
    model_status: str | None
    model_message: str
    window: Mapping[str, Any] | None
    judgement_age: int | None = None

    def to_dict(self, **extra) -> dict[str, Any]:
        out = {"schema": STATUS_SCHEMA, "vehicle": self.vehicle, "actuator": self.actuator,
               "rate_hz": self.rate_hz, "mode": self.mode, **self.counters,
               "last_sample_time": self.last_sample_time, "last_batch_host": self.last_batch_host,
               "last_update_host": self.last_update_host, "last_update_time": self.last_update_time,
               "model_status": self.model_status, "model_message": self.model_message,
               "window": None if self.window is None else dict(self.window),
               "judgement_age_updates": self.judgement_age}
        out.update(extra)
        return out


@dataclass(frozen=True, slots=True)
class ActuatorLinkStatus:
    """One actuator's stream inside a link status: what its aligner emitted and dropped.

    seq : batches emitted so far (the next batch's number); segment : the last batch's segment id;
    gaps : segment changes (gaps in the data, clock resets, link losses); counters : what the
    protocol counts on top (MAVLink: ``messages``, ``clock_resets``; CAN: ``transfers``, ``stale``, …).
    """

    samples: int
    seq: int
    segment: int | None
    gaps: int
    late: int
    duplicates: int
    non_finite: int
    rate_hz: float
    counters: Mapping[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"samples": self.samples, "seq": self.seq, "segment": self.segment, **self.counters,
                "late": self.late, "duplicates": self.duplicates, "non_finite": self.non_finite,
                "gaps": self.gaps, "rate_hz": self.rate_hz}


@dataclass(frozen=True, slots=True)
class LinkStatus:
    """Health of one vehicle's link, published by its driver on ``servoid/<vehicle>/link/status``.

    link : ``mavlink`` or ``dronecan``; messages : checked frames (MAVLink) or CAN frames received;
    bad_packets : undecodable data by kind; rejected_signatures : frames refused by the signing
    policy; gaps, resampled_samples : summed over the vehicle's actuators; counters : what the
    protocol counts on top (heartbeats and link losses, error frames, …), flattened into the JSON.
    """

    vehicle: str
    link: str
    messages: int
    bad_packets: Mapping[str, int]
    rejected_signatures: int
    actuators: Mapping[str, ActuatorLinkStatus]
    resampled_samples: int
    counters: Mapping[str, Any] = field(default_factory=dict)

    @property
    def gaps(self) -> int:
        return sum(a.gaps for a in self.actuators.values())

    def to_dict(self, **extra) -> dict[str, Any]:
        """The JSON object; ``extra`` adds fields (``time``, ``source``, ``final``)."""
        bad = dict(sorted(self.bad_packets.items()))
        return {"schema": LINK_STATUS_SCHEMA, "vehicle": self.vehicle, "link": self.link,
                "messages": self.messages, "bad_packets": bad, "bad_packets_total": sum(bad.values()),
                "rejected_signatures": self.rejected_signatures, **self.counters, "gaps": self.gaps,
                "resampled_samples": self.resampled_samples,
                "actuators": {name: a.to_dict() for name, a in self.actuators.items()}, **extra}

    def to_json(self, **extra) -> str:
        return json.dumps(self.to_dict(**extra), allow_nan=False)
