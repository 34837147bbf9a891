"""Hostile mapping files: random text and random TOML structures give a MappingError, nothing else."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hostile_bound import time_bound
from servoid.drivers.mapping import MappingError, parse_mapping

FUZZ = settings(derandomize=True, database=None, deadline=None, max_examples=150)
KEYS = ["vehicle", "name", "rate_hz", "r", "u", "y", "system_id", "component_id", "max_gap_s", "latency_s",
        "hold", "sel", "scale", "offset", "bogus"]
SELECTORS = ["ATTITUDE.rollspeed", "ACTUATOR_CONTROL_TARGET.controls[0]", "NAMED_VALUE_FLOAT:X",
             "uavcan.equipment.actuator.Status[actuator_id=3].position", "A.b[" + "9" * 5000 + "]",
             "A[k=" + "1" * 5000 + "].f", "A.b[99999999999999999999]", ".x", "A.", "A:", "A: b", "A.b[-1]",
             "uavcan.protocol.debug.KeyValue:" + "K" * 65, "A.b\n", "\u0661.x", "A.b[\u0661]"]


def toml_value(value) -> str:
    """TOML text for a generated value (strings through JSON escapes; NaN/inf as TOML spells them)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(v)}" for k, v in value.items()) + "}"


scalars = st.one_of(
    st.booleans(),
    st.integers(),
    st.sampled_from([0, -1, 2**63 - 1, 2**64, 10**400, -(10**400)]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(SELECTORS),
    st.text(max_size=20),
)
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4),
    st.dictionaries(st.sampled_from(KEYS), inner, max_size=4)), max_leaves=12)
actuator_tables = st.dictionaries(st.sampled_from(KEYS), values, max_size=12)


def only_mapping_errors(text: str) -> None:
    with time_bound(5):
        try:
            parse_mapping(text, "hostile.toml")
        except MappingError as exc:
            assert str(exc).startswith("hostile.toml"), exc


@FUZZ
@given(st.text(max_size=400))
def test_random_text_is_a_mapping_error(text):
    only_mapping_errors(text)


fragments = st.sampled_from([
    "[[actuator]]", "[actuator]", "[[actuator.r]]", "[other]", "actuator = 3", 'vehicle = "uav1"', 'name = "roll"',
    "rate_hz = 100", "rate_hz = nan", "rate_hz = inf", "rate_hz = 1e400", "rate_hz = " + "9" * 5000,
    'r = ["ATTITUDE.rollspeed"]', 'u = ["A.b[0]"]', 'y = ["A.c"]', "y = []", "y = [[]]", "y = [{}]",
    'y = [{ sel = "A.c", scale = 1e400 }]', 'y = { sel = "A.c", scale = ' + "9" * 400 + " }",
    "hold = [[1]]", "hold = [{}]", 'hold = ["u"]', "system_id = -1", "system_id = 1.5",
    "system_id = " + "9" * 400, "max_gap_s = 0", "latency_s = -inf", '"', "=", "[[", "\x00", "\ud7ff",
    "key = 1979-05-27T07:32:00Z", "y = 1979-05-27", 'a.b.c = 1',
])


@FUZZ
@given(st.lists(fragments, max_size=16))
def test_toml_ish_fragments_are_a_mapping_error_or_a_mapping(lines):
    only_mapping_errors("\n".join(lines))


@FUZZ
@given(st.lists(actuator_tables, min_size=1, max_size=3), st.dictionaries(st.sampled_from(["x", "actuator2"]),
                                                                          scalars, max_size=1))
def test_random_structures_are_a_mapping_error_or_a_mapping(tables, top):
    text = "".join(f"{json.dumps(k)} = {toml_value(v)}\n" for k, v in top.items())
    for table in tables:
        text += "[[actuator]]\n" + "".join(f"{json.dumps(k)} = {toml_value(v)}\n" for k, v in table.items())
    only_mapping_errors(text)


BASE = {"vehicle": '"v"', "name": '"n"', "rate_hz": "100", "r": '["A.b"]', "u": '["A.c"]', "y": '["A.d"]'}


@pytest.mark.parametrize("key, value, says", [
    ("hold", "[[1]]", "hold must be a list of roles"),
    ("hold", "[{}]", "hold must be a list of roles"),
    ("system_id", "9" * 400, "system_id must be a whole number"),
    ("max_gap_s", "9" * 400, "max_gap_s must be a number"),
    ("y", '[{ sel = "A.c", scale = ' + "9" * 400 + " }]", "scale and offset must be"),
    ("u", '["A.b[' + "9" * 5000 + ']"]', "too long to be a number"),
    ("u", '["A[k=' + "1" * 5000 + '].f"]', "too long to be a number"),
    ("rate_hz", "9" * 5000, "not valid TOML"),
])
def test_regressions_found_by_fuzzing(key, value, says):
    """Each of these once escaped as another exception or hung; now a short, one-line MappingError."""
    table = {**BASE, key: value}
    text = "[[actuator]]\n" + "".join(f"{k} = {v}\n" for k, v in table.items())
    with time_bound(5), pytest.raises(MappingError) as caught:
        parse_mapping(text, "hostile.toml")
    message = str(caught.value)
    assert message.startswith("hostile.toml") and says in message, message
    assert "\n" not in message and len(message) < 400, message
