"""Mapping TOML: the selector grammar of docs/contracts.md and clear errors naming the selector."""

from __future__ import annotations

import pytest

from servoid.drivers.mapping import MappingError, parse_mapping, parse_selector

DESIGN_EXAMPLE = """
[[actuator]]
vehicle = "uav1"
name = "roll"
rate_hz = 100
r = ["ATTITUDE_TARGET.body_roll_rate"]
u = ["ACTUATOR_CONTROL_TARGET.controls[0]"]
y = ["ATTITUDE.rollspeed"]

[[actuator]]
vehicle = "uav1"
name = "aileron"
rate_hz = 50
system_id = 1
component_id = 1
r = ["NAMED_VALUE_FLOAT:SID_R"]
u = [{ sel = "SERVO_OUTPUT_RAW.servo1_raw", scale = 0.002, offset = -3.0 }]
y = ["uavcan.equipment.actuator.Status[actuator_id=3].position"]
hold = ["u"]
"""


def test_design_example_parses():
    m = parse_mapping(DESIGN_EXAMPLE, "design.toml")
    roll, ail = m.actuators
    assert (roll.vehicle, roll.name, roll.rate_hz) == ("uav1", "roll", 100.0)
    assert roll.u[0].message == "ACTUATOR_CONTROL_TARGET" and roll.u[0].field == "controls" and roll.u[0].index == 0
    assert roll.y[0].index is None and roll.system_id is None
    assert ail.r[0].message == "NAMED_VALUE_FLOAT" and ail.r[0].name == "SID_R"
    assert ail.u[0].apply(1500) == pytest.approx(0.0) and ail.u[0].apply(2000) == pytest.approx(1.0)
    s = ail.y[0]
    assert (s.message, s.filter_field, s.filter_value, s.field, s.is_dronecan) == (
        "uavcan.equipment.actuator.Status", "actuator_id", 3, "position", True)
    assert ail.system_id == 1 and ail.hold == ("u",)
    assert [x.text for x in ail.selectors][0] == "NAMED_VALUE_FLOAT:SID_R"


def test_dronecan_keyvalue_and_arraycommand():
    assert parse_selector("uavcan.protocol.debug.KeyValue:SID_R", "x").name == "SID_R"
    s = parse_selector("uavcan.equipment.actuator.ArrayCommand[actuator_id=3].command_value", "x")
    assert s.filter_value == 3 and s.field == "command_value"


@pytest.mark.parametrize("text, match", [
    ("not toml = = =", "not valid TOML"),
    ("x = 1", "no \\[\\[actuator\\]\\]"),
    ('[[actuator]]\nvehicle="uav1"\nname="roll"\nrate_hz=100\nr=["A.b"]\nu=["A.b"]', "missing key 'y'"),
    ('[[actuator]]\nvehicle="uav/1"\nname="roll"\nrate_hz=100\nr=["A.b"]\nu=["A.b"]\ny=["A.b"]', "vehicle"),
    ('[[actuator]]\nvehicle="uav1"\nname="roll"\nrate_hz=0\nr=["A.b"]\nu=["A.b"]\ny=["A.b"]', "rate_hz"),
    ('[[actuator]]\nvehicle="uav1"\nname="roll"\nrate_hz=100\nr=["ATTITUDE"]\nu=["A.b"]\ny=["A.b"]',
     "selector 'ATTITUDE' is not"),
    ('[[actuator]]\nvehicle="uav1"\nname="roll"\nrate_hz=100\nr=[{sel="A.b", gain=2}]\nu=["A.b"]\ny=["A.b"]',
     "selector table"),
    ('[[actuator]]\nvehicle="uav1"\nname="roll"\nrate_hz=100\nr=[]\nu=["A.b"]\ny=["A.b"]', "non-empty"),
    ('[[actuator]]\nvehicle="uav1"\nname="roll"\nrate_hz=100\nr=["A.b"]\nu=["A.b"]\ny=["A.b"]\nspeed=3',
     "unknown key"),
])
def test_bad_mappings_name_the_problem(text, match):
    with pytest.raises(MappingError, match=match):
        parse_mapping(text, "m.toml")


def test_duplicate_actuator_rejected():
    one = '[[actuator]]\nvehicle="uav1"\nname="roll"\nrate_hz=100\nr=["A.b"]\nu=["A.b"]\ny=["A.b"]\n'
    with pytest.raises(MappingError, match="mapped twice"):
        parse_mapping(one + one)


ROLL = '[[actuator]]\nvehicle="uav1"\nname="roll"\nrate_hz=100\nr=["A.b"]\nu=["A.c"]\ny=["A.d"]\n'


def test_the_services_template_keys_are_accepted_and_checked_here_too():
    """One file for the driver (``--mapping``) and the service (``--config``): the driver ignores the
    template and its fixed parameters but checks them as the service does (tests/service/
    test_physical_service.py gives the same file to the service)."""
    (roll,) = parse_mapping(ROLL + 'template = "integrator-lag"\nfixed = { delay = 0.0 }\n').actuators
    assert (roll.vehicle, roll.name) == ("uav1", "roll")
    parse_mapping(ROLL + 'template = "auto"\n')
    parse_mapping(ROLL + 'fixed = { delay = 0 }\n')  # the service's [serve] template owns the name check


@pytest.mark.parametrize("extra, match", [
    ('template = "integrator"\n', "unknown template 'integrator'; choose from auto, "),
    ('template = 3\n', "unknown template 3"),
    ('template = "first-order"\nfixed = { zeta = 0.5 }\n', "template first-order has no parameter 'zeta'"),
    ('template = "auto"\nfixed = { tau = 0.02 }\n', "template auto tries .*second-order has no parameter 'tau'"),
    ('template = "first-order"\nfixed = { tau = "fast" }\n', "fixed must be a table of parameter = finite number"),
    ('template = "first-order"\nfixed = 0.02\n', "fixed must be a table"),
])
def test_bad_templates_in_a_mapping_name_the_actuator(extra, match):
    with pytest.raises(MappingError, match=f"m.toml: actuator 1 \\(uav1/roll\\): {match}"):
        parse_mapping(ROLL + extra, "m.toml")
