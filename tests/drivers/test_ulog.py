"""PX4 ULog input (``servoid.drivers.files.ulog``): selectors, clocks, dropouts, damage, and the real logs.

Synthetic logs are written here message by message in the ULog file format (header, ``F`` formats,
``A`` subscriptions, ``D`` data, ``O`` dropouts), so every stamp and value is known. The real PX4
flight ``px4-sample.ulg`` is the ULog the tlog ``px4-auav-x21-flight.tlog`` was converted from: both
routes must give the same samples and the same judgement.
"""

from __future__ import annotations

import json
import math
import struct
import threading
from pathlib import Path

import numpy as np
import pytest
from mavlink_bus_harness import Cli, Hub, arrays, assert_same_windows

from servoid import identify_cmd
from servoid.core import Signals, identify
from servoid.core.lti import frequency_response_error
from servoid.core.model import STATUSES
from servoid.drivers.files.canlog import CollectingPublisher
from servoid.drivers.files.fieldlog import publish_field_log
from servoid.drivers.files.tlog import read_tlog
from servoid.drivers.files.ulog import UlogError, load_ulog_signals, open_ulog, read_ulog_batches
from servoid.drivers.mapping import MappingError, load_mapping, parse_mapping
from servoid.drivers.mavlink.decode import build_streams
from servoid.drivers.stream import batches_to_arrays
from servoid.edge.ulog import read_ulog

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data" / "flight"
FLIGHT_ULOG = DATA / "px4-sample.ulg"
SMALL_ULOG = DATA / "px4-sample-small.ulg"
FLIGHT_TLOG = DATA / "px4-auav-x21-flight.tlog"
ULOG_MAPPING = ROOT / "examples" / "px4-roll-ulog.toml"
ULOG_V2_MAPPING = ROOT / "examples" / "px4-roll-ulog-v2.toml"
TLOG_MAPPING = ROOT / "examples" / "px4-roll.toml"

# --- a ULog writer (the file format, nothing more) ------------------------------------------------

_CODES = {"uint64_t": "Q", "int32_t": "i", "uint8_t": "B", "float": "f"}
FORMATS = {
    "vehicle_rates_setpoint": "uint64_t timestamp;float roll;float pitch;float yaw;",
    "actuator_controls_0": "uint64_t timestamp;float[4] control;",
    "vehicle_angular_velocity": "uint64_t timestamp;float[3] xyz;",
    "esc_report": "int32_t esc_rpm;float esc_voltage;",
    "esc_status": "uint64_t timestamp;uint8_t esc_count;uint8_t[3] _padding0;esc_report[2] esc;",
    "actuator_outputs": "uint64_t timestamp;float[2] output;",
    "battery_status": "uint64_t timestamp;float voltage_v;",
}
#: (topic, multi_id) subscribed, msg id = position.
TOPICS = [("vehicle_rates_setpoint", 0), ("actuator_controls_0", 0), ("vehicle_angular_velocity", 0),
          ("esc_status", 0), ("actuator_outputs", 0), ("actuator_outputs", 1), ("battery_status", 0)]
MAPPING = """
[[actuator]]
vehicle = "px4"
name = "roll"
rate_hz = 100
r = ["vehicle_rates_setpoint.roll"]
u = ["actuator_controls_0.control[0]"]
y = ["vehicle_angular_velocity.xyz[0]"]

[[actuator]]
vehicle = "px4"
name = "motor1"
rate_hz = 100
r = ["actuator_outputs[multi_id=1].output[1]"]
u = ["actuator_outputs.output[0]"]
y = [{ sel = "esc_status.esc[1].esc_rpm", scale = 0.001 }]
"""


def _message(kind: bytes, body: bytes) -> bytes:
    return struct.pack("<HB", len(body), kind[0]) + body


def _pack(topic: str, values: dict) -> bytes:
    """One record of ``topic``: its fields in format order (nested formats and arrays flattened)."""
    out = b""
    for field in FORMATS[topic].rstrip(";").split(";"):
        kind, name = field.split(" ")
        base, _, count = kind.partition("[")
        n = int(count.rstrip("]")) if count else 1
        if base in FORMATS:
            for i in range(n):
                out += _pack(base, values[f"{name}[{i}]"])
        elif name.startswith("_padding"):
            out += bytes(n)
        else:
            got = values[name]
            out += struct.pack("<" + _CODES[base] * n, *(got if count else [got]))
    return out


def ulog_bytes(records: list, *, start_us: int = 1_000_000) -> bytes:
    """A ULog of :data:`FORMATS` / :data:`TOPICS`; records ``(topic, multi_id, values)`` or ``("dropout", ms)``."""
    out = b"ULog\x01\x12\x35\x01" + struct.pack("<Q", start_us)
    out += _message(b"B", bytes(16) + bytes(24))  # flag bits: no flags, no appended data
    for name, fields in FORMATS.items():
        out += _message(b"F", f"{name}:{fields}".encode())
    for msg_id, (name, multi_id) in enumerate(TOPICS):
        out += _message(b"A", struct.pack("<BH", multi_id, msg_id) + name.encode())
    for rec in records:
        if rec[0] == "dropout":
            out += _message(b"O", struct.pack("<H", rec[1]))
        else:
            topic, multi_id, values = rec
            out += _message(b"D", struct.pack("<H", TOPICS.index((topic, multi_id))) + _pack(topic, values))
    return out


def roll_records(seconds: float, *, rate_hz: int = 100, start_us: int = 2_000_000,
                 dropout_at_s: float | None = None, lost_s: float = 0.05) -> list:
    """The roll loop and an ESC, every topic stamped on the 100 Hz grid; a dropout (and ``lost_s`` of
    data missing) at ``dropout_at_s``."""
    out = []
    period = 1_000_000 // rate_hz
    for k in range(int(seconds * rate_hz)):
        t_s = k / rate_hz
        if dropout_at_s is not None and dropout_at_s <= t_s < dropout_at_s + lost_s:
            if abs(t_s - dropout_at_s) < 1e-9:
                out.append(("dropout", int(lost_s * 1000)))
            continue
        t = start_us + k * period
        out += [("vehicle_rates_setpoint", 0, {"timestamp": t, "roll": math.sin(k / 7), "pitch": 0.0, "yaw": 0.0}),
                ("actuator_controls_0", 0, {"timestamp": t, "control": [0.2 * math.cos(k / 7), 0.0, 0.0, 0.0]}),
                ("vehicle_angular_velocity", 0, {"timestamp": t, "xyz": [math.sin(k / 7 - 1), 0.0, 0.0]}),
                ("actuator_outputs", 0, {"timestamp": t, "output": [1000.0 + k, 0.0]}),
                ("actuator_outputs", 1, {"timestamp": t, "output": [0.0, 2000.0 + k]}),
                ("esc_status", 0, {"timestamp": t, "esc_count": 2,
                                   "esc[0]": {"esc_rpm": 1, "esc_voltage": 16.0},
                                   "esc[1]": {"esc_rpm": 5000 + 10 * k, "esc_voltage": 16.0}})]
    return out


@pytest.fixture
def roll_ulog(tmp_path) -> Path:
    path = tmp_path / "roll.ulg"
    path.write_bytes(ulog_bytes(roll_records(3.0)))
    return path


@pytest.fixture
def mapping(tmp_path) -> Path:
    path = tmp_path / "roll.toml"
    path.write_text(MAPPING)
    return path


def read(path: Path, mapping_path: Path, actuator: str = "roll"):
    batches, counters = read_ulog_batches(path, load_mapping(mapping_path))
    return batches_to_arrays(batches[("px4", actuator)]), counters


def identify_json(capsys, *args: str) -> tuple[int, dict | None, str]:
    rc = identify_cmd.main([*args, "--json"])
    out, err = capsys.readouterr()
    return rc, (json.loads(out) if out.strip() else None), err


# --- selectors, clocks, segments -----------------------------------------------------------------


def test_selectors_read_fields_arrays_nested_structs_and_instances(roll_ulog, mapping):
    """Every grid point is a sample of the log (stamped on the grid): the values come back as written."""
    got, counters = read(roll_ulog, mapping)
    k = np.arange(len(got["t_us"])) + (got["t_us"][0] - 2_000_000) // 10_000
    assert len(k) >= 295 and np.all(np.diff(got["t_us"]) == 10_000)
    np.testing.assert_allclose(got["r"][:, 0], np.sin(k / 7), atol=1e-6)
    np.testing.assert_allclose(got["u"][:, 0], 0.2 * np.cos(k / 7), atol=1e-6)
    np.testing.assert_allclose(got["y"][:, 0], np.sin(k / 7 - 1), atol=1e-6)
    motor, _ = read(roll_ulog, mapping, "motor1")
    k = (motor["t_us"] - 2_000_000) // 10_000
    np.testing.assert_allclose(motor["r"][:, 0], 2000.0 + k)  # actuator_outputs instance 1
    np.testing.assert_allclose(motor["u"][:, 0], 1000.0 + k)  # instance 0 by default
    np.testing.assert_allclose(motor["y"][:, 0], (5000 + 10 * k) * 0.001)  # esc[1].esc_rpm, scaled
    assert counters["dropouts"] == 0 and counters["bad_packets"] == {}
    assert len(np.unique(got["segment"])) == 1


def test_a_dropout_ends_the_segment_of_every_actuator(tmp_path, mapping):
    path = tmp_path / "dropout.ulg"
    path.write_bytes(ulog_bytes(roll_records(3.0, dropout_at_s=1.5, lost_s=0.05)))
    for actuator in ("roll", "motor1"):
        got, counters = read(path, mapping, actuator)
        segments = np.unique(got["segment"])
        assert len(segments) == 2, actuator
        first = got["t_us"][got["segment"] == segments[0]]
        second = got["t_us"][got["segment"] == segments[1]]
        assert first[-1] < 3_500_000 and second[0] >= 3_550_000  # the lost 50 ms is never interpolated
    assert (counters["dropouts"], counters["dropout_ms"], counters["segment_breaks"]) == (1, 50, 1)
    status = counters["vehicles"]["px4"]
    assert status["link"] == "ulog" and status["dropouts"] == 1


def test_replay_publishes_what_identify_reads(roll_ulog, mapping):
    publisher = CollectingPublisher()
    log = open_ulog(roll_ulog, load_mapping(mapping))
    report = publish_field_log(log, publisher, speed=None, stop=threading.Event())
    offline, _ = read(roll_ulog, mapping)
    got = batches_to_arrays(publisher.batches[("px4", "roll")])
    assert_same_windows(got, offline, "replay vs offline")
    final = publisher.link_status["px4"][-1]
    assert final["final"] is True and final["source"] == "replay" and final["link"] == "ulog"
    assert report.batches == sum(len(b) for b in publisher.batches.values()) and not report.stopped
    assert report.samples == sum(len(b) for bs in publisher.batches.values() for b in bs)


@pytest.mark.parametrize("selector, needle", [
    ("vehicle_attitude.rollspeed", "no topic 'vehicle_attitude' (topics: actuator_controls_0, actuator_outputs"),
    ("vehicle_angular_velocity.xyz", "arrays need an index: xyz[i]"),
    ("vehicle_angular_velocity.xyz[3]", "has no field 'xyz[3]' (fields: xyz[0], xyz[1], xyz[2])"),
    ("esc_status.esc[2].esc_rpm", "has no field 'esc[2].esc_rpm'"),
    ("esc_status.esc[0].rpm", "has no field 'esc[0].rpm'"),
    ("esc_report.esc_rpm", "logged no data"),  # a nested format, never subscribed
    ("actuator_outputs[multi_id=2].output[0]", "no instance multi_id=2 (instances: 0, 1)"),
    ("actuator_outputs[id=1].output[0]", "filters only by [multi_id=k]"),
    ("ESC[1].RPM", "[multi_id=k]"),
    ("NAMED_VALUE_FLOAT:SID_R", "not MSG:NAME"),
    ("vehicle_angular_velocity.timestamp", "has no field 'timestamp'"),
])
def test_a_selector_the_log_cannot_satisfy_is_named(roll_ulog, tmp_path, capsys, selector, needle):
    bad = tmp_path / "bad.toml"
    bad.write_text(MAPPING.replace("vehicle_angular_velocity.xyz[0]", selector))
    with pytest.raises(MappingError) as exc:
        open_ulog(roll_ulog, parse_mapping(bad.read_text(), str(bad)))
    assert needle in str(exc.value) and selector in str(exc.value)
    rc, model, err = identify_json(capsys, str(roll_ulog), "--mapping", str(bad))
    assert rc == 2 and model is None and err.count("\n") == 1 and needle in err and "Traceback" not in err


def test_a_topic_the_log_defines_but_never_logged(roll_ulog, tmp_path, capsys):
    """battery_status is subscribed with no data: the mapping maps none of the log's messages."""
    bad = tmp_path / "none.toml"
    bad.write_text(MAPPING.replace('"vehicle_angular_velocity.xyz[0]"', '"battery_status.voltage_v"'))
    rc, model, err = identify_json(capsys, str(roll_ulog), "--mapping", str(bad))
    assert rc == 2 and model is None and err.count("\n") == 1
    assert "battery_status is in the log's formats but logged no data" in err


# --- damaged and foreign files --------------------------------------------------------------------


def test_truncated_logs_read_up_to_the_cut_or_fail_in_one_line(tmp_path, mapping, capsys):
    data = ulog_bytes(roll_records(6.0))
    full, _ = read(_write(tmp_path / "full.ulg", data), mapping)
    for cut in (5, 16, 60, 400, 900, len(data) // 3, len(data) // 2 + 7, len(data) - 3):
        path = _write(tmp_path / f"cut{cut}.ulg", data[:cut])
        try:
            got, _ = read(path, mapping)
        except (UlogError, MappingError) as exc:
            assert cut < 1000 and "\n" not in str(exc), (cut, exc)  # cut in the definitions
            assert str(path) in str(exc) or "no topic 'actuator_outputs'" in str(exc), (cut, exc)
        else:
            n = len(got["t_us"])
            assert 0 < n <= len(full["t_us"])
            np.testing.assert_array_equal(got["y"], full["y"][:n])
        rc, model, err = identify_json(capsys, str(path), "--mapping", str(mapping))
        assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err, (cut, err)


@pytest.mark.parametrize("content, needle", [
    (b"", "empty file, not a ULog"),
    (b"ULog\x01\x12\x35\x01" + bytes(8), "defines no topics"),
    (b"[[actuator]]\nname = 'roll'\n", "not a readable ULog"),
    (bytes(range(256)) * 40, "not a readable ULog"),
    ("DATAFLASH", "not a readable ULog"),
    ("TLOG", "not a readable ULog"),
], ids=["empty", "header-only", "text", "bytes", "dataflash", "tlog"])
def test_files_that_are_not_ulogs_are_one_line_errors(tmp_path, mapping, capsys, content, needle):
    if content == "DATAFLASH":
        content = (DATA / "ardupilot-plane-fragment.bin").read_bytes()
    elif content == "TLOG":
        content = FLIGHT_TLOG.read_bytes()[:20_000]
    path = _write(tmp_path / "flight.ulg", content)
    with pytest.raises(UlogError, match="flight.ulg"):
        load_ulog_signals(path, mapping)
    rc, model, err = identify_json(capsys, str(path), "--mapping", str(mapping))
    assert rc == 2 and model is None and err.count("\n") == 1 and needle in err and "Traceback" not in err


def test_seeded_byte_damage_never_escapes_as_a_traceback(tmp_path, mapping, rng):
    data = bytearray(ulog_bytes(roll_records(2.0)))
    for k in range(40):
        damaged = bytearray(data)
        for pos in rng.integers(0, len(data), size=int(rng.integers(1, 12))):
            damaged[pos] = int(rng.integers(0, 256))
        path = _write(tmp_path / f"d{k}.ulg", bytes(damaged))
        try:
            read(path, mapping)
        except (UlogError, MappingError) as exc:
            assert "\n" not in str(exc)


def test_pyulog_prints_nothing_on_stdout(tmp_path, mapping, capsys):
    """pyulog reports damage with print(): the --json channel must stay one JSON object."""
    data = bytearray(ulog_bytes(roll_records(6.0)))
    data[len(data) // 2:len(data) // 2 + 40] = bytes(range(200, 240))  # corrupt data in the middle
    path = _write(tmp_path / "mid.ulg", bytes(data))
    rc, model, err = identify_json(capsys, str(path), "--mapping", str(mapping))
    assert model is not None and model["schema"] == "servoid.model/1"  # json.loads took the whole stdout


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


# --- the real logs --------------------------------------------------------------------------------


@pytest.mark.parametrize("log, mapping", [(FLIGHT_ULOG, ULOG_MAPPING), (SMALL_ULOG, ULOG_V2_MAPPING)])
def test_every_real_ulog_parses_and_is_judged_never_ok(capsys, log, mapping):
    """Older (vehicle_attitude.rollspeed) and newer (vehicle_angular_velocity.xyz[0]) topic sets; the
    flight is excited for 4.5 s of 69, the small log is a barely excited hover: neither is ``ok``."""
    parsed = read_ulog(log)
    assert not parsed.corrupt and parsed.messages > 1000
    rc, model, err = identify_json(capsys, str(log), "--mapping", str(mapping))
    assert rc == 2 and model["status"] in STATUSES and model["status"] != "ok", model["status"]
    assert model["status"] == "output_not_excited" and err.count("\n") == 1


def test_the_other_topic_set_is_a_clear_error(capsys):
    rc, _, err = identify_json(capsys, str(SMALL_ULOG), "--mapping", str(ULOG_MAPPING))
    assert rc == 2 and "topic vehicle_attitude has no field 'rollspeed'" in err
    rc, _, err = identify_json(capsys, str(FLIGHT_ULOG), "--mapping", str(ULOG_V2_MAPPING))
    assert rc == 2 and "no topic 'vehicle_angular_velocity'" in err


@pytest.fixture(scope="module")
def both_routes():
    """The real flight read from its ULog and from the tlog made of it (same selectors, same grid)."""
    batches, counters = read_ulog_batches(FLIGHT_ULOG, load_mapping(ULOG_MAPPING))
    ulog = batches_to_arrays(batches[("auav1", "roll")])
    batches, _ = read_tlog(FLIGHT_TLOG, build_streams(load_mapping(TLOG_MAPPING)))
    return ulog, batches_to_arrays(batches[("auav1", "roll")]), counters


def test_ulog_and_tlog_of_one_flight_give_the_same_samples(both_routes):
    """Same grid points; u identical, r and y within the tlog's millisecond stamps (time_boot_ms)."""
    ulog, tlog, counters = both_routes
    common, iu, it = np.intersect1d(ulog["t_us"], tlog["t_us"], return_indices=True)
    assert len(common) == len(ulog["t_us"]) >= 0.99 * len(tlog["t_us"])
    np.testing.assert_array_equal(ulog["u"][iu], tlog["u"][it])
    for role, tol in (("r", 0.02), ("y", 0.05)):
        assert np.max(np.abs(ulog[role][iu] - tlog[role][it])) < tol
        assert np.median(np.abs(ulog[role][iu] - tlog[role][it])) < tol / 20
    # The log's four dropouts (one 26 ms just after the start, one 62 ms at 41 s) cut its segments.
    assert (counters["dropouts"], counters["dropout_ms"]) == (4, 119)
    assert len(np.unique(ulog["segment"])) == 2 and len(np.unique(tlog["segment"])) == 1


def test_ulog_and_tlog_routes_give_the_same_judgement(capsys):
    """Acceptance: the same flags give the same status and sample count through either route."""
    flags = ["--window", "2:6.5", "--order", "2", "--horizon", "5", "--holdout", "0.5"]
    rc_u, by_ulog, _ = identify_json(capsys, str(FLIGHT_ULOG), "--mapping", str(ULOG_MAPPING), *flags)
    rc_t, by_tlog, _ = identify_json(capsys, str(FLIGHT_TLOG), "--mapping", str(TLOG_MAPPING), *flags)
    assert rc_u == rc_t == 2
    assert by_ulog["status"] == by_tlog["status"] == "insufficient_data"
    assert by_ulog["message"] == by_tlog["message"] and "225 samples" in by_ulog["message"]


def test_ulog_and_tlog_routes_give_the_same_model(both_routes):
    """Where a model can be fitted (the excited burst, one fit at order 2; the judge refuses the burst
    for the reasons in test_tlog.py), the routes agree. Measured on 1–7 s: poles 0.9068 ± 0.0615j (ULog)
    and 0.9060 ± 0.0624j (tlog), frequency responses 1.6 % apart — well inside what the burst itself
    resolves (starting the window one second later moves the response by 14 %)."""
    ulog, tlog, _ = both_routes
    models = {}
    for name, data in (("ulog", ulog), ("tlog", tlog)):
        keep = (data["t_us"] >= tlog["t_us"][0] + 1_000_000) & (data["t_us"] < tlog["t_us"][0] + 7_000_000)
        signals = Signals(r=data["r"][keep], u=data["u"][keep], y=data["y"][keep], ts=0.01,
                                       segments=data["segment"][keep])
        models[name] = identify(signals, order=2, horizon=10, trust=None).with_(status="ok")
    poles_u, poles_t = (np.sort_complex(m.poles()) for m in models.values())
    assert np.max(np.abs(poles_u - poles_t)) < 0.005
    assert frequency_response_error(models["ulog"], models["tlog"]) < 0.03


# --- servoid replay FILE.ulg --------------------------------------------------------------------


@pytest.mark.bus
def test_replay_command_publishes_the_real_flight(tmp_path):
    hub = Hub()
    cli = Cli(["replay", str(FLIGHT_ULOG), "--mapping", str(ULOG_MAPPING), "--as-fast-as-possible",
               "--zenoh-connect", hub.endpoint])
    try:
        assert cli.wait() == 0, cli.err
        final, batches = hub.final_run(vehicle="auav1")
    finally:
        cli.kill()
        hub.close()
    offline, _, counters = _offline_ulog()
    assert_same_windows(arrays(batches), offline, "replay vs offline")
    assert final["link"] == "ulog" and final["dropouts"] == 4 and final["messages"] == counters["messages"]


def _offline_ulog():
    batches, counters = read_ulog_batches(FLIGHT_ULOG, load_mapping(ULOG_MAPPING))
    return batches_to_arrays(batches[("auav1", "roll")]), None, counters
