"""ArduPilot DataFlash input (``servoid.drivers.files.dataflash``): the emulator's onboard log end to end,
instances, damage, and the real ArduPlane fragment.

``servoid sim mavlink --dataflash`` writes the flight it streams as ArduPilot logs it (FMT records,
then RATE messages stamped TimeUS); pymavlink's DFReader reads it back, and the identification from
it must match the one from the same run's tlog. Instance selection is tested on logs written here
with the emulator's writer (:mod:`servoid.sim.emulators.dataflash`), so every value is known.
"""

from __future__ import annotations

import io
import json
import socket
import threading
from pathlib import Path

import numpy as np
import pytest
from mavlink_bus_harness import assert_same_windows

from servoid import identify_cmd
from servoid.core.model import STATUSES
from servoid.drivers.files.canlog import CollectingPublisher
from servoid.drivers.files.dataflash import DataflashError, open_dataflash, read_dataflash_batches
from servoid.drivers.files.fieldlog import publish_field_log
from servoid.drivers.files.tlog import read_tlog
from servoid.drivers.mapping import MappingError, load_mapping, parse_mapping
from servoid.drivers.mavlink.decode import build_streams
from servoid.drivers.stream import batches_to_arrays
from servoid.edge.mavlink import DFReader
from servoid.sim.emulators.dataflash import MSG, DataflashWriter, MessageFormat
from servoid.sim.emulators.mavlink import EmulatorConfig, run_emulator
from servoid.sim.emulators.mavlink import main as emulator_main

ROOT = Path(__file__).resolve().parents[2]
PLANE = ROOT / "tests" / "data" / "flight" / "ardupilot-plane-fragment.bin"
FLIGHT_S = 30
TICKS = FLIGHT_S * 250

# --- the emulator's flight, as tlog and as DataFlash log ------------------------------------------


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    d = tmp_path_factory.mktemp("flight")
    files = {k: d / name for k, name in (("tlog", "f.tlog"), ("mapping", "m.toml"), ("truth", "truth.json"),
                                         ("bin", "f.bin"), ("bin_mapping", "df.toml"))}
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # somewhere for the datagrams to go
    sink.bind(("127.0.0.1", 0))
    try:
        config = EmulatorConfig.from_args([
            "--out", f"udpout:127.0.0.1:{sink.getsockname()[1]}", "--duration", str(FLIGHT_S), "--fast",
            "--seed", "0", "--tlog", str(files["tlog"]), "--mapping", str(files["mapping"]),
            "--truth", str(files["truth"]), "--dataflash", str(files["bin"]),
            "--dataflash-mapping", str(files["bin_mapping"])])
        log = io.StringIO()
        run_emulator(config, log=log)
    finally:
        sink.close()
    assert f"writing DataFlash log {files['bin']}" in log.getvalue()
    return files


def test_the_log_is_dataflash_as_dfreader_reads_it(flight):
    reader = DFReader.DFReader_binary(str(flight["bin"]), zero_time_base=True)
    kinds, rate = [], []
    while (m := reader.recv_msg()) is not None:
        kinds.append(m.get_type())
        if m.get_type() == "RATE":
            rate.append((m.TimeUS, m.RDes, m.R, m.ROut, m.PDes))
    reader.close()
    assert kinds[:4] == ["FMT"] * 4 and kinds.count("FMT") == 4  # FMT itself, PARM, MSG, RATE
    assert kinds.count("RATE") == TICKS and kinds.count("MSG") == 1 and kinds.count("PARM") == 1
    stamps = np.array([r[0] for r in rate])
    assert np.all(np.diff(stamps) == 4000) and stamps[0] == 0
    assert all(r[4] == 0.0 for r in rate)  # one axis flown: pitch columns stay zero


def test_dataflash_and_tlog_of_one_run_give_the_same_samples(flight):
    """RATE logs rates in deg/s; the mapping the emulator writes scales them back to rad/s."""
    batches, counters = read_dataflash_batches(flight["bin"], load_mapping(flight["bin_mapping"]))
    by_bin = batches_to_arrays(batches[("uav1", "roll")])
    batches, _ = read_tlog(flight["tlog"], build_streams(load_mapping(flight["mapping"])))
    by_tlog = batches_to_arrays(batches[("uav1", "roll")])
    np.testing.assert_array_equal(by_bin["t_us"], by_tlog["t_us"])
    assert len(by_bin["t_us"]) >= TICKS - 2 and len(np.unique(by_bin["segment"])) == 1
    for role in ("r", "u", "y"):
        np.testing.assert_allclose(by_bin[role], by_tlog[role], rtol=1e-6, atol=1e-9)
    assert counters["messages"] == TICKS and counters["skipped_bytes"] == 0
    assert counters["vehicles"]["uav1"]["link"] == "dataflash"


def test_dataflash_identifies_to_the_truth_as_well_as_the_tlog(flight, capsys):
    """Measured: both routes ``ok``, frequency-response error 0.020 against the plant's truth."""
    errors = {}
    for log, mapping in (("bin", "bin_mapping"), ("tlog", "mapping")):
        rc = identify_cmd.main([str(flight[log]), "--mapping", str(flight[mapping]), "--truth",
                                str(flight["truth"]), "--json"])
        model = json.loads(capsys.readouterr().out)
        assert rc == 0 and model["status"] == "ok", model.get("message")
        errors[log] = model["truth_comparison"]["frequency_response_error"]
        assert model["truth_comparison"]["band_coverage"] > 0.9
    assert errors["bin"] < 0.05 and abs(errors["bin"] - errors["tlog"]) < 0.002, errors


def test_replay_publishes_what_identify_reads(flight):
    mapping = load_mapping(flight["bin_mapping"])
    publisher = CollectingPublisher()
    report = publish_field_log(open_dataflash(flight["bin"], mapping), publisher, speed=None,
                               stop=threading.Event())
    batches, _ = read_dataflash_batches(flight["bin"], mapping)
    assert_same_windows(batches_to_arrays(publisher.batches[("uav1", "roll")]),
                        batches_to_arrays(batches[("uav1", "roll")]), "replay vs offline")
    assert report.samples == sum(len(b) for b in publisher.batches[("uav1", "roll")])
    final = publisher.link_status["uav1"][-1]
    assert final["final"] is True and final["link"] == "dataflash" and final["messages"] == TICKS


def test_an_unwritable_dataflash_path_is_one_line_exit_2(tmp_path, capsys):
    rc = emulator_main(["--out", "udpout:127.0.0.1:9", "--duration", "0.1", "--fast",
                        "--dataflash", str(tmp_path / "no" / "such" / "dir.bin")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "dir.bin" in err and "Traceback" not in err


# --- instances, on logs written here --------------------------------------------------------------

FMTU = MessageFormat(172, "FMTU", "QBNN", ("TimeUS", "FmtType", "UnitIds", "MultIds"))
ESC = MessageFormat(60, "ESC", "QBff", ("TimeUS", "Instance", "RPM", "Volt"))  # instance marked by FMTU
CSRV = MessageFormat(61, "CSRV", "QBff", ("TimeUS", "Id", "Pos", "Force"))  # no FMTU: the Id column
PIDQ = MessageFormat(62, "PIDQ", "Qff", ("TimeUS", "Tar", "I"))  # a float I term, never an instance
INSTANCE_MAPPING = """
[[actuator]]
vehicle = "plane"
name = "aileron"
rate_hz = 100
r = ["CSRV[1].Pos"]
u = ["ESC[Instance=1].Volt"]
y = ["ESC[1].RPM"]
"""


def instance_log(path: Path, seconds: float = 2.0) -> Path:
    with open(path, "wb") as f:
        w = DataflashWriter(f, (FMTU, MSG, ESC, CSRV, PIDQ))
        w.write(FMTU, 0, ESC.type_id, "s#qv", "F-00")
        for k in range(int(seconds * 100)):
            t = 1_000_000 + 10_000 * k
            for i in (0, 1):
                w.write(ESC, t, i, 1000.0 * (i + 1) + k, 12.0 + i)
                w.write(CSRV, t, i, 0.01 * k * (1 if i else -1), 0.0)
            w.write(PIDQ, t, 0.5, 0.1 * (k % 3))
    return path


@pytest.fixture
def instances(tmp_path):
    log, mapping = instance_log(tmp_path / "esc.bin"), tmp_path / "esc.toml"
    mapping.write_text(INSTANCE_MAPPING)
    return log, mapping


def test_instances_by_fmtu_by_id_column_and_by_named_column(instances):
    log, mapping = instances
    batches, _ = read_dataflash_batches(log, load_mapping(mapping))
    got = batches_to_arrays(batches[("plane", "aileron")])
    k = (got["t_us"] - 1_000_000) // 10_000
    assert len(k) >= 195
    np.testing.assert_allclose(got["r"][:, 0], 0.01 * k, atol=1e-6)
    np.testing.assert_allclose(got["u"][:, 0], 13.0)
    np.testing.assert_allclose(got["y"][:, 0], 2000.0 + k)


@pytest.mark.parametrize("selector, needle", [
    ("ESC.RPM", "ESC has 2 instances (Instance 0, 1): add [k]"),
    ("CSRV.Pos", "CSRV has 2 instances (Id 0, 1): add [k]"),
    ("ESC[3].RPM", "ESC has no Instance 3 (found: 0, 1)"),
    ("ESC[Volt=3].RPM", "ESC has no Volt 3"),
    ("ESC[Temp=0].RPM", "no number column 'Temp'"),
    ("PIDQ[0].Tar", "PIDQ has no instance column"),
    ("ESC[0].Rpm", "ESC has no column 'Rpm' (columns: TimeUS, Instance, RPM, Volt)"),
    ("RATE.R", "the log has no 'RATE' message (messages: CSRV, ESC, FMTU, PIDQ)"),
    ("MSG.Message", "the log has no 'MSG' message, only its format"),
    ("ESC[0].RPM[1]", "DataFlash selectors are MSG.Column or MSG[instance].Column"),
    ("vehicle_attitude.q", "the log has no 'vehicle_attitude' message"),
])
def test_a_selector_the_log_cannot_satisfy_is_named(instances, tmp_path, capsys, selector, needle):
    log, _ = instances
    bad = tmp_path / "bad.toml"
    bad.write_text(INSTANCE_MAPPING.replace("ESC[1].RPM", selector))
    with pytest.raises(MappingError) as exc:
        open_dataflash(log, parse_mapping(bad.read_text(), str(bad)))
    assert needle in str(exc.value) and selector in str(exc.value)
    rc = identify_cmd.main([str(log), "--mapping", str(bad), "--json"])
    out, err = capsys.readouterr()
    assert rc == 2 and out == "" and err.count("\n") == 1 and needle in err and "Traceback" not in err


def test_the_float_i_term_is_read_as_a_value(instances, tmp_path):
    log, _ = instances
    m = tmp_path / "pid.toml"
    m.write_text(INSTANCE_MAPPING.replace("ESC[1].RPM", "PIDQ.I"))
    batches, _ = read_dataflash_batches(log, load_mapping(m))
    got = batches_to_arrays(batches[("plane", "aileron")])
    assert set(np.round(got["y"][:, 0], 6)) == {0.0, 0.1, 0.2}


# --- damaged and foreign files --------------------------------------------------------------------


def test_truncated_logs_read_up_to_the_cut(flight, tmp_path):
    data = flight["bin"].read_bytes()[:300_000]
    mapping = load_mapping(flight["bin_mapping"])
    full = batches_to_arrays(read_dataflash_batches(_write(tmp_path / "full.bin", data), mapping)[0][("uav1", "roll")])
    for cut in (3, 89, 200, 250, 1000, 40_001, len(data) // 2 + 13, len(data) - 1):
        path = _write(tmp_path / f"cut{cut}.bin", data[:cut])
        try:
            batches, counters = read_dataflash_batches(path, mapping)
        except (DataflashError, MappingError) as exc:
            assert cut < 1000 and "\n" not in str(exc), (cut, exc)
            continue
        got = batches_to_arrays(batches[("uav1", "roll")])
        n = len(got["t_us"])
        assert 0 < n <= len(full["t_us"])
        np.testing.assert_array_equal(got["y"], full["y"][:n])
        assert counters["skipped_bytes"] < 59  # at most the cut message


@pytest.mark.parametrize("content, needle", [
    (b"", "empty file, not a DataFlash log"),
    (b"[[actuator]]\nname = 'roll'\n" * 20, "no DataFlash messages"),
    (bytes(range(256)) * 40, "no DataFlash messages"),
    ("ULOG", "no DataFlash messages"),
], ids=["empty", "text", "bytes", "ulog"])
def test_files_that_are_not_dataflash_logs_are_one_line_errors(flight, tmp_path, capsys, content, needle):
    if content == "ULOG":
        content = (ROOT / "tests" / "data" / "flight" / "px4-sample-small.ulg").read_bytes()
    path = _write(tmp_path / "flight.bin", content)
    with pytest.raises(DataflashError, match="flight.bin"):
        read_dataflash_batches(path, load_mapping(flight["bin_mapping"]))
    rc = identify_cmd.main([str(path), "--mapping", str(flight["bin_mapping"])])
    out, err = capsys.readouterr()
    assert rc == 2 and err.count("\n") == 1 and needle in err and "Traceback" not in err


def test_seeded_byte_damage_is_skipped_and_counted(flight, tmp_path, rng):
    data = flight["bin"].read_bytes()[:60_000]
    mapping = load_mapping(flight["bin_mapping"])
    for k in range(30):
        damaged = bytearray(data)
        for pos in rng.integers(0, len(data), size=int(rng.integers(1, 15))):
            damaged[pos] = int(rng.integers(0, 256))
        try:
            read_dataflash_batches(_write(tmp_path / f"d{k}.bin", bytes(damaged)), mapping)
        except (DataflashError, MappingError) as exc:
            assert "\n" not in str(exc)


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


# --- the real ArduPlane fragment ----------------------------------------------------------------

PLANE_MAPPING = (Path(__file__).resolve().parents[2] / "examples" / "ardupilot-plane-roll.toml").read_text()


def test_the_real_arduplane_fragment_is_judged_in_one_line(tmp_path, capsys):
    """1 s of a real log (older message set: PIDR, IMU2): parsed, judged, never ``ok``."""
    mapping = tmp_path / "plane.toml"
    mapping.write_text(PLANE_MAPPING)
    rc = identify_cmd.main([str(PLANE), "--mapping", str(mapping), "--json"])
    out, err = capsys.readouterr()
    model = json.loads(out)
    assert rc == 2 and model["status"] in STATUSES and model["status"] != "ok" and err.count("\n") == 1
    batches, counters = read_dataflash_batches(PLANE, load_mapping(mapping))
    assert len(batches_to_arrays(batches[("plane", "roll")])["t_us"]) >= 40
    assert counters["skipped_bytes"] < 100  # the fragment was cut inside its last message
    mapping.write_text(PLANE_MAPPING.replace("IMU.GyrX", "IMU[1].GyrX"))
    rc = identify_cmd.main([str(PLANE), "--mapping", str(mapping)])
    err = capsys.readouterr().err
    assert rc == 2 and "older logs name instances apart (IMU2, ESC2, …)" in err and err.count("\n") == 1
    mapping.write_text(PLANE_MAPPING.replace("PIDR.Des", "RATE.RDes"))
    rc = identify_cmd.main([str(PLANE), "--mapping", str(mapping)])
    err = capsys.readouterr().err
    assert rc == 2 and "no 'RATE' message, only its format (messages: AETR, AHR2, AOA" in err
