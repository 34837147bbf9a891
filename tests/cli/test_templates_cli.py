"""``servoid identify --template`` and ``servoid templates``: physical parameters with intervals (docs/physical.md)."""

from __future__ import annotations

import json

import pytest

from servoid.cli import main as cli_main
from servoid.core import Model
from servoid.core.physical import TEMPLATES


@pytest.fixture(scope="module")
def servo_csv(tmp_path_factory):
    """The servo benchmark: a second-order servo, wn = 8 Hz, zeta = 0.3, gain 1, no delay."""
    out = tmp_path_factory.mktemp("data") / "servo.csv"
    assert cli_main(["sim", "dataset", "--plant", "servo", "--samples", "40000", "--seed", "3", "--out", str(out)]) == 0
    return out


def test_template_json_has_the_physical_block_with_intervals_around_the_truth(servo_csv, capsys):
    assert cli_main(["identify", str(servo_csv), "--template", "second-order", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    ph = obj["physical"]
    assert ph["template"] == "second-order" and ph["status"] == "ok"
    assert set(ph["params"]) == {"gain", "wn_hz", "zeta", "delay"}
    for name, true in (("gain", 1.0), ("wn_hz", 8.0), ("zeta", 0.3)):
        p = ph["params"][name]
        assert p["lo"] <= true <= p["hi"], (name, p)
        assert p["hi"] - p["lo"] < 0.6 * true, (name, p)  # an interval that says something
    assert ph["params"]["delay"]["unit"] == "s" and ph["params"]["delay"]["hi"] < 0.005  # under one sample
    assert ph["holdout_fit_pct"] == pytest.approx(obj["fit"]["holdout_fit_pct"], abs=5)
    model = Model.from_dict(obj)
    assert model.physical.params["wn_hz"].value == pytest.approx(ph["params"]["wn_hz"]["value"])
    (ch,) = model.characteristics  # a 2nd-order servo at 8 Hz, zeta 0.3: its -3 dB point lies above wn
    assert ch.integrators == 0 and 9.0 < ch.bandwidth_hz.value < 14.0
    assert ch.bandwidth_hz.lo < ch.bandwidth_hz.value < ch.bandwidth_hz.hi


def test_auto_picks_the_servo_template_and_says_why(servo_csv, capsys):
    assert cli_main(["identify", str(servo_csv), "--template", "auto"]) == 0
    out = capsys.readouterr().out
    assert "template second-order: ok" in out
    assert "auto: second-order" in out and "first-order" in out and "integrator-lag" in out  # the others, scored
    assert "wn_hz" in out and "Hz  natural frequency" in out
    assert "bandwidth (-3 dB): " in out and "phase delay there" in out


def test_fixed_parameter_is_held_and_reported(servo_csv, capsys):
    assert cli_main(["identify", str(servo_csv), "--template", "second-order", "--fix", "delay=0", "--json"]) == 0
    ph = json.loads(capsys.readouterr().out)["physical"]
    assert ph["fixed"] == ["delay"] and ph["params"]["delay"]["value"] == 0.0 == ph["params"]["delay"]["hi"]


def test_a_template_the_actuator_is_not_is_said_on_stderr(servo_csv, capsys):
    """A resonant servo is no rate axis: the model is usable (exit 0), the template's parameters are not."""
    assert cli_main(["identify", str(servo_csv), "--template", "integrator-lag"]) == 0
    cap = capsys.readouterr()
    assert "template integrator-lag: poor_fit" in cap.out
    assert cap.err.startswith("servoid identify: template integrator-lag: poor_fit: ")


@pytest.mark.parametrize("args, message", [
    (["--template", "nope"], "unknown template 'nope'"),
    (["--template", "first-order", "--fix", "dly=1"], "has no parameter 'dly'"),
    (["--fix", "delay=0"], "--fix needs --template NAME"),
    (["--template", "first-order", "--fix", "delay=inf"], "finite number"),
    (["--template", "auto", "--method", "moesp"], "--template needs --method corr"),
])
def test_bad_template_options_are_one_line_usage_errors(servo_csv, capsys, args, message):
    assert cli_main(["identify", str(servo_csv), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_templates_lists_every_template_with_units(capsys):
    assert cli_main(["templates"]) == 0
    out = capsys.readouterr().out
    for t in TEMPLATES.values():
        assert t.name in out
        for p in t.parameters:
            assert f"[{p.unit}]" in out and p.description in out
    assert cli_main(["templates", "--json"]) == 0
    items = json.loads(capsys.readouterr().out)
    by_name = {t["name"]: t for t in items}
    assert [p["name"] for p in by_name["integrator-lag"]["parameters"]] == ["gain", "tau", "delay"]
    assert by_name["induction-motor"]["inputs"] == 2 and not by_name["induction-motor"]["auto"]
    assert {p["name"] for p in by_name["dc-motor"]["parameters"] if p["known"]} == {"R", "L"}
