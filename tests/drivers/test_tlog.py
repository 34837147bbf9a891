"""Offline tlogs: the record reader, damaged logs, bad values, and ``servoid identify FILE.tlog``.

Synthetic logs are written here record by record (``tlog_record`` over frames packed with a
dialect object), so every stamp and value is known; the real PX4 flight is used for the end-to-end
identification, with assertions only on robust facts.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from servoid import identify_cmd
from servoid.drivers.mapping import MappingError, load_mapping, parse_mapping
from servoid.drivers.mavlink.decode import build_streams
from servoid.drivers.stream import batches_to_arrays
from servoid.drivers.files.tlog import TlogError, TlogScan, iter_records, load_tlog_signals, read_records, read_tlog
from servoid.edge.mavlink import mavlink
from servoid.edge.tlog import tlog_record

ROOT = Path(__file__).resolve().parents[2]
FLIGHT = ROOT / "tests" / "data" / "flight" / "px4-auav-x21-flight.tlog"
FLIGHT_MAPPING = ROOT / "examples" / "px4-roll.toml"
UNIX0_US = 1_700_000_000_000_000
MAPPING = """
[[actuator]]
vehicle = "uav1"
name = "roll"
rate_hz = 50
system_id = 1
r = ["ATTITUDE_TARGET.body_roll_rate"]
u = ["ACTUATOR_CONTROL_TARGET.controls[0]"]
y = ["ATTITUDE.rollspeed"]
"""


# --- synthetic logs -------------------------------------------------------------------------------


def roll_loop(seconds: float, *, boot_ms: int = 60_000, unix_us: int = UNIX0_US, rate_hz: int = 50,
              heartbeat_until_s: float | None = None, nan_every: int = 0, reboot_at_s: float | None = None,
              stale_at: int | None = None) -> list[tuple[int, bytes]]:
    """(stamp, frame) records of a roll loop: setpoint, command and rate at ``rate_hz``, HEARTBEAT at 1 Hz.

    ``nan_every``: every n-th rate is NaN; ``reboot_at_s``: the vehicle clock restarts near 0 there;
    ``stale_at``: after that tick, an ATTITUDE with a stamp of 5 ticks earlier and another value;
    ``heartbeat_until_s``: no HEARTBEAT after that (the data keeps flowing).
    """
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    period_ms = 1000 // rate_hz
    out = []
    for k in range(int(seconds * rate_hz)):
        t_s = k / rate_hz
        ms = boot_ms + k * period_ms
        if reboot_at_s is not None and t_s >= reboot_at_s:
            ms = 5 + (k - int(reboot_at_s * rate_hz)) * period_ms
        stamp = unix_us + k * period_ms * 1000
        r, u = math.sin(k / 7), 0.2 * math.sin(k / 7 - 0.5)
        y = math.nan if nan_every and k % nan_every == 3 else math.sin(k / 7 - 1.0)
        if k % rate_hz == 0 and (heartbeat_until_s is None or t_s <= heartbeat_until_s):
            out.append((stamp, mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(mav)))
        out.append((stamp, mavlink.MAVLink_attitude_target_message(ms, 0, [1, 0, 0, 0], r, 0, 0, 0.5).pack(mav)))
        out.append((stamp, mavlink.MAVLink_actuator_control_target_message(ms * 1000, 0, [u] + [0] * 7).pack(mav)))
        out.append((stamp, mavlink.MAVLink_attitude_message(ms, 0, 0, 0, y, 0, 0).pack(mav)))
        if stale_at is not None and k == stale_at:
            out.append((stamp, mavlink.MAVLink_attitude_message(ms - 5 * period_ms, 0, 0, 0, 42.0, 0, 0).pack(mav)))
    return out


def write_tlog(path: Path, records: list[tuple[int, bytes]]) -> Path:
    path.write_bytes(b"".join(tlog_record(t, frame) for t, frame in records))
    return path


@pytest.fixture
def mapping(tmp_path) -> Path:
    p = tmp_path / "roll.toml"
    p.write_text(MAPPING)
    return p


def read(path: Path, mapping_path: Path):
    batches, counters = read_tlog(path, build_streams(load_mapping(mapping_path)))
    return batches_to_arrays(batches[("uav1", "roll")]), counters


# --- the record reader ----------------------------------------------------------------------------


def test_records_come_back_with_their_stamps(tmp_path):
    records = roll_loop(2.0)
    scan = TlogScan()
    got = list(read_records(write_tlog(tmp_path / "a.tlog", records), scan))
    assert [(r.t_us, r.frame) for r in got] == [(t & ~3, f) for t, f in records]
    assert (scan.records, scan.skipped_bytes, scan.truncated_bytes) == (len(records), 0, 0)


def test_truncated_tlogs_read_what_is_good(tmp_path, mapping, rng):
    """Cut at random offsets: never an exception, and the samples read are the full log's, up to the cut."""
    path = write_tlog(tmp_path / "full.tlog", roll_loop(20.0))
    full, _ = read(path, mapping)
    data = path.read_bytes()
    for cut in [*rng.integers(60, len(data), 25), 0, 1, 7, 8, 9, 30]:
        part = tmp_path / "cut.tlog"
        part.write_bytes(data[:cut])
        scan = TlogScan()
        records = list(iter_records(data[:cut], scan))
        assert sum(8 + len(r.frame) for r in records) + scan.truncated_bytes == cut
        got, counters = read(part, mapping)
        assert counters["records"] == len(records)
        if not got:
            continue
        n = len(got["t_us"])
        np.testing.assert_array_equal(got["t_us"], full["t_us"][:n])
        np.testing.assert_array_equal(got["segment"], full["segment"][:n])
        for role in ("r", "u", "y"):
            np.testing.assert_array_equal(got[role], full[role][:n])


def test_truncated_real_flight_is_read_up_to_the_cut(tmp_path, rng):
    full, _ = read_tlog(FLIGHT, build_streams(load_mapping(FLIGHT_MAPPING)))
    full = batches_to_arrays(full[("auav1", "roll")])
    data = FLIGHT.read_bytes()
    for cut in rng.integers(len(data) // 10, len(data) // 4, 2):
        part = tmp_path / "cut.tlog"
        part.write_bytes(data[:cut])
        got, counters = read_tlog(part, build_streams(load_mapping(FLIGHT_MAPPING)))
        got = batches_to_arrays(got[("auav1", "roll")])
        n = len(got["t_us"])
        assert 0 < n < len(full["t_us"])
        np.testing.assert_array_equal(got["t_us"], full["t_us"][:n])
        np.testing.assert_array_equal(got["y"], full["y"][:n])


def test_corruption_in_the_middle_is_skipped_and_counted(tmp_path, mapping, rng):
    path = write_tlog(tmp_path / "full.tlog", roll_loop(20.0))
    full, _ = read(path, mapping)
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 2000] = rng.integers(0, 256, 2000, dtype=np.uint8).tobytes()  # ~0.3 s of log lost
    data[middle // 2:middle // 2] = bytes(37)  # and bytes that belong to no record
    damaged = tmp_path / "damaged.tlog"
    damaged.write_bytes(bytes(data))
    got, counters = read(damaged, mapping)
    assert counters["skipped_bytes"] >= 37 or counters["bad_data"] > 0
    assert counters["records"] > 0.9 * len(roll_loop(20.0))
    assert got["t_us"][-1] == full["t_us"][-1]  # the end of the log is read again
    assert len(np.unique(got["segment"])) == 2  # the damaged stretch is a gap (> max_gap_s), not bridged


def test_garbage_and_empty_files_are_clear_errors(tmp_path, mapping, rng):
    for name, content in (("empty.tlog", b""), ("noise.tlog", rng.integers(0, 256, 5000, dtype=np.uint8).tobytes())):
        path = tmp_path / name
        path.write_bytes(content)
        with pytest.raises(TlogError, match="no aligned samples"):
            load_tlog_signals(path, mapping)
    with pytest.raises(TlogError, match="no such file"):
        load_tlog_signals(tmp_path / "missing.tlog", mapping)


# --- bad values and clocks ------------------------------------------------------------------------


def test_nan_fields_are_counted_and_dropped(tmp_path, mapping):
    got, counters = read(write_tlog(tmp_path / "nan.tlog", roll_loop(10.0, nan_every=40)), mapping)
    roll = counters["vehicles"]["uav1"]["actuators"]["roll"]
    assert roll["non_finite"] == 13  # k % 40 == 3 for k < 500
    assert np.isfinite(got["y"]).all()  # bridged by interpolation (the neighbours are 40 ms apart)
    assert len(np.unique(got["segment"])) == 1


def test_timestamps_going_backwards_are_late_or_a_reboot(tmp_path, mapping):
    records = roll_loop(20.0, reboot_at_s=10.0, stale_at=200)
    got, counters = read(write_tlog(tmp_path / "back.tlog", records), mapping)
    roll = counters["vehicles"]["uav1"]["actuators"]["roll"]
    assert roll["late"] + roll["duplicates"] == 1  # the stale ATTITUDE, never interpolated
    assert 42.0 not in got["y"]
    assert roll["clock_resets"] == 1
    segments = np.unique(got["segment"])
    assert len(segments) == 2
    before, after = got["segment"] == segments[0], got["segment"] == segments[1]
    assert before.sum() > 450 and after.sum() > 450  # both halves, each on its own clock
    assert got["t_us"][after][0] < got["t_us"][before][0]


def test_a_64_bit_vehicle_clock_restarting_is_a_reboot_too(tmp_path):
    """Only ``time_usec`` (uint64) channels: a restart must not leave every later sample 'late'."""
    mapping = tmp_path / "acs.toml"
    mapping.write_text(MAPPING.replace('"ATTITUDE_TARGET.body_roll_rate"', '"ACTUATOR_CONTROL_TARGET.controls[0]"')
                       .replace('"ATTITUDE.rollspeed"', '"ACTUATOR_CONTROL_TARGET.controls[0]"'))
    records = [(t, f) for t, f in roll_loop(20.0, reboot_at_s=10.0) if f[7] == 140]  # ACTUATOR_CONTROL_TARGET
    got, counters = read(write_tlog(tmp_path / "acs.tlog", records), mapping)
    roll = counters["vehicles"]["uav1"]["actuators"]["roll"]
    assert roll["clock_resets"] == 1 and roll["late"] == 0
    assert len(got["t_us"]) > 950 and len(np.unique(got["segment"])) == 2


def test_heartbeat_silence_in_a_log_ends_the_segment(tmp_path, mapping):
    """No HEARTBEAT after 5 s while the data flows on: a link loss ~3 s later, the rest a new segment."""
    got, counters = read(write_tlog(tmp_path / "hb.tlog", roll_loop(15.0, heartbeat_until_s=5.0)), mapping)
    status = counters["vehicles"]["uav1"]
    assert status["link_losses"] == 1 and status["link_up"] is False
    segments = np.unique(got["segment"])
    assert len(segments) == 2
    first = got["t_us"][got["segment"] == segments[0]]
    assert 7.9e6 <= first[-1] - got["t_us"][0] <= 8.3e6  # lost at 5 s + 3 s (+ one 100 ms tick)


# --- servoid identify FILE.tlog --------------------------------------------------------------------


def identify_json(capsys, *args: str) -> tuple[int, dict | None, str]:
    rc = identify_cmd.main([*args, "--json"])
    out, err = capsys.readouterr()
    return rc, (json.loads(out) if out.strip() else None), err


def test_real_flight_is_judged_and_never_labelled_ok(capsys):
    """The real PX4 flight does not support a usable roll model, and ``identify`` says why instead of
    printing one (it used to: ``ok`` with a lag + integrator on the burst and a damped 2.6 Hz pair on
    the whole burst, depending on the settings). Measured: over the whole 69 s log the rate setpoint
    reaches the measured rate only 1.0x above its noise floor (the vehicle sits still after 6.5 s);
    on the 4.5 s excited burst (2–6.5 s) the setpoint — the attitude loop's smooth output — excites 2
    independent directions where the shortest horizon the burst can judge needs 6."""
    rc, model, err = identify_json(capsys, str(FLIGHT), "--mapping", str(FLIGHT_MAPPING))
    assert rc == 2 and model["status"] == "output_not_excited" and model["ts"] == pytest.approx(0.01)
    assert err.count("\n") == 1 and "r does not reach y" in err
    rc, model, err = identify_json(capsys, str(FLIGHT), "--mapping", str(FLIGHT_MAPPING), "--window", "2:6.5")
    assert rc == 2 and model["status"] == "not_persistently_exciting", model["message"]
    assert "excites 2 independent direction" in model["message"]


def test_identify_actuator_option(capsys, tmp_path):
    _, default, _ = identify_json(capsys, str(FLIGHT), "--mapping", str(FLIGHT_MAPPING))
    for name in ("auav1/roll", "roll"):
        rc, model, _ = identify_json(capsys, str(FLIGHT), "--mapping", str(FLIGHT_MAPPING), "--actuator", name)
        assert (model["status"], model["message"], model["a"]) == (default["status"], default["message"], default["a"])
    rc, model, err = identify_json(capsys, str(FLIGHT), "--mapping", str(FLIGHT_MAPPING), "--actuator", "auav1/yaw")
    assert rc == 2 and model is None
    assert err.count("\n") == 1 and "auav1/yaw" in err and "mapped: auav1/roll" in err
    csv = tmp_path / "d.csv"
    csv.write_text("t,r,u,y\n0,0,0,0\n")
    rc, _, err = identify_json(capsys, str(csv), "--actuator", "uav1/roll")
    assert rc == 2 and "--actuator" in err


@pytest.mark.parametrize("selector, needle", [("ATTITUDE.rollspeed_x", "ATTITUDE.rollspeed_x"),
                                              ("ATTITUDEE.rollspeed", "ATTITUDEE"),
                                              ("ATTITUDE.rollspeed[2]", "not an array")])
def test_identify_with_a_bad_mapping_names_the_selector(capsys, tmp_path, selector, needle):
    bad = tmp_path / "bad.toml"
    bad.write_text(MAPPING.replace("ATTITUDE.rollspeed", selector))
    rc, model, err = identify_json(capsys, str(FLIGHT), "--mapping", str(bad))
    assert rc == 2 and model is None
    assert err.count("\n") == 1 and needle in err and "bad.toml" in err and "Traceback" not in err
    with pytest.raises(MappingError, match="rollspeed|ATTITUDE"):
        build_streams(parse_mapping(bad.read_text(), "bad.toml"))


def test_identify_on_a_truncated_header_is_one_line_exit_2(capsys, tmp_path):
    part = tmp_path / "cut.tlog"
    part.write_bytes(FLIGHT.read_bytes()[:5])
    rc, model, err = identify_json(capsys, str(part), "--mapping", str(FLIGHT_MAPPING))
    assert rc == 2 and model is None and err.count("\n") == 1 and "no aligned samples" in err
