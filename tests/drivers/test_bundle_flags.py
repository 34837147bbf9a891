"""``--bundle`` on every driver (docs/contracts.md, "Vehicle bundles"): the flag reaches the driver's config and
its start-up lines name the bundle key; without it nothing changes."""

from __future__ import annotations

from pathlib import Path

import zenoh

from servoid.drivers.can import driver as can_driver
from servoid.drivers.files.replay import ReplayConfig
from servoid.drivers.mapping import load_mapping
from servoid.drivers.mavlink.driver import DriverConfig
from servoid.drivers.publish import describe_publishing
from servoid.edge.bus import make_config

ROOT = Path(__file__).resolve().parents[2]
MAPPING = ROOT / "examples" / "px4-roll.toml"
FLIGHT = ROOT / "tests" / "data" / "flight" / "px4-auav-x21-flight.tlog"


def test_every_driver_takes_bundle_and_defaults_to_per_actuator_keys():
    mavlink = ["--connect", str(FLIGHT), "--mapping", str(MAPPING)]
    replay = [str(FLIGHT), "--mapping", str(MAPPING)]
    can = ["--interface", "virtual", "--channel", "vcan0", "--mapping", str(MAPPING)]
    assert DriverConfig.from_args([*mavlink, "--bundle"]).bundle and not DriverConfig.from_args(mavlink).bundle
    assert ReplayConfig.from_args([*replay, "--bundle"]).bundle and not ReplayConfig.from_args(replay).bundle
    parse = can_driver._parser().parse_args
    assert can_driver.config_from_args(parse([*can, "--bundle"])).bundle
    assert not can_driver.config_from_args(parse(can)).bundle


def test_start_up_lines_name_the_bundle_key_only_when_bundling():
    actuators = load_mapping(MAPPING).actuators
    config: zenoh.Config = make_config(connect=["tcp/127.0.0.1:7447"])
    plain = describe_publishing("servoid replay", actuators, config, "replay-x")
    bundled = describe_publishing("servoid replay", actuators, config, "replay-x", bundle=True)
    assert "servoid replay: publishing servoid/auav1/roll/samples at 100 Hz" in plain[0]
    assert "publishing servoid/auav1/roll/samples in servoid/auav1/@all/samples at 100 Hz" in bundled[0]
    assert plain[1:] == bundled[1:]  # link status and the session alike
