"""``servoid replay``: a recorded flight onto zenoh as the live driver would publish it.

The replay runs as a subprocess into the test's zenoh hub (peer mode on 127.0.0.1, scouting off);
what it publishes must be, sample for sample, what the offline tlog reader behind
``servoid identify`` reads. The emulator-run comparison (live = replay = offline) is in
``test_mavlink_driver.py``; this file covers the replay command itself on the real PX4 flight.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mavlink_bus_harness import Cli, Hub, arrays, assert_same_windows, wait_until

from servoid.drivers.files import replay
from servoid.drivers.mapping import load_mapping
from servoid.drivers.mavlink.decode import build_streams
from servoid.drivers.stream import batches_to_arrays
from servoid.drivers.files.tlog import read_tlog

pytestmark = pytest.mark.bus

ROOT = Path(__file__).resolve().parents[2]
FLIGHT = ROOT / "tests" / "data" / "flight" / "px4-auav-x21-flight.tlog"
FLIGHT_MAPPING = ROOT / "examples" / "px4-roll.toml"


@pytest.fixture(scope="module")
def hub():
    h = Hub()
    yield h
    h.close()


@pytest.fixture(scope="module")
def offline():
    batches, counters = read_tlog(FLIGHT, build_streams(load_mapping(FLIGHT_MAPPING)))
    return batches_to_arrays(batches[("auav1", "roll")]), counters


def run_replay(*args: str) -> Cli:
    return Cli(["replay", *args])


def test_paced_replay_publishes_what_identify_reads(hub, offline):
    """``--speed 40``: 69 s of flight in under 2 s, the same samples and one link status per log second."""
    hub.clear()
    cli = run_replay(str(FLIGHT), "--mapping", str(FLIGHT_MAPPING), "--speed", "40", "--zenoh-connect", hub.endpoint)
    try:
        assert cli.wait() == 0, cli.err
        final, batches = hub.final_run(vehicle="auav1")
    finally:
        cli.kill()
    data, counters = offline
    assert_same_windows(arrays(batches), data, "replay vs offline")
    assert final["messages"] == counters["messages"] and final["bad_packets_total"] == 0
    assert final["link_up"] is True and final["link_losses"] == 0 and final["source"] == "replay"
    statuses = hub.statuses["auav1"]
    assert len(statuses) >= 60 and sum(s.get("final", False) for s in statuses) == 1
    out = "\n".join(cli.out)
    assert "replaying" in out and "40x real time" in out and "servoid/auav1/roll/samples at 100 Hz" in out
    summary = json.loads(next(line for line in cli.out if "summary" in line).split("summary ", 1)[1])
    assert summary["records"] == counters["records"] and summary["samples"] == len(data["t_us"])


def test_sigint_stops_the_replay_with_exit_0_after_publishing_a_prefix(hub, offline):
    hub.clear()
    cli = run_replay(str(FLIGHT), "--mapping", str(FLIGHT_MAPPING), "--zenoh-connect", hub.endpoint)  # real time
    try:
        wait_until(lambda: len(hub.batches[("auav1", "roll")]) >= 3, "the first batches")
        assert cli.interrupt() == 0, cli.err
        final, batches = hub.final_run(vehicle="auav1")
    finally:
        cli.kill()
    got, (data, _) = arrays(batches), offline
    n = len(got["t_us"])
    assert 0 < n < len(data["t_us"])
    np.testing.assert_array_equal(got["t_us"], data["t_us"][:n])
    np.testing.assert_array_equal(got["y"], data["y"][:n])
    assert final["final"] is True
    assert any("stopped" in line for line in cli.out)


def test_can_logs_go_to_the_can_replay(hub, tmp_path, capsys):
    """A candump log reaches the CAN driver's replay, which refuses MAVLink selectors (one line, exit 2)."""
    log = tmp_path / "bus.log"
    log.write_text("(1700000000.000000) vcan0 123#00\n")
    assert replay.main([str(log), "--mapping", str(FLIGHT_MAPPING), "--zenoh-connect", hub.endpoint]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ATTITUDE" in err[0]


@pytest.mark.parametrize("args, needle", [
    (["missing.tlog"], "no such file"),
    (["FLIGHT", "--speed", "0"], "--speed"),
    (["FLIGHT", "--speed", "2", "--as-fast-as-possible"], "not allowed with"),
    (["FLIGHT", "--zenoh-connect", "tcp/192.168.0.2:7447"], "refused"),
    (["NOTES.txt"], "unknown log type"),
    (["FLIGHT", "--mapping", "BAD"], "NO_SUCH_MSG"),
])
def test_bad_arguments_exit_2_with_one_line(tmp_path, capsys, args, needle):
    notes, bad = tmp_path / "notes.txt", tmp_path / "bad.toml"
    notes.write_text("not a log")
    bad.write_text(FLIGHT_MAPPING.read_text().replace("ATTITUDE.rollspeed", "NO_SUCH_MSG.x"))
    names = {"FLIGHT": str(FLIGHT), "NOTES.txt": str(notes), "BAD": str(bad), "missing.tlog": str(tmp_path / "m.tlog")}
    argv = [names.get(a, a) for a in args]
    if "--mapping" not in argv:
        argv += ["--mapping", str(FLIGHT_MAPPING)]
    assert replay.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and "Traceback" not in err[0]
