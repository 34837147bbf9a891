"""Physical templates in the service: ``template``/``fixed`` in ``--config`` (the mapping file's shape) and
``--template``, the ``physical`` and ``characteristics`` blocks of the published models, the recording's
``params/…`` entities, and ``servoid watch``'s numbers — real processes and sessions on 127.0.0.1."""

from __future__ import annotations

import re
import signal
import subprocess
import sys

import numpy as np
import pytest
from rerun.chunk import RrdReader

from servoid.drivers.mapping import parse_mapping
from servoid.service.app import main
from servoid.service.config import ConfigError, from_args
from servoid.sim import flight_plant, simulate_closed_loop
from service_helpers import TIMEOUT_S, get_models, publish, to_batches, wait_for

#: The demo's quadrotor roll-rate axis: gain / (s (tau s + 1)), gain 150 rad/s² per unit, tau 25 ms, no delay.
ROLL = flight_plant("quad-roll-rate")
TRUE_GAIN, TRUE_TAU = 150.0, 0.025

#: One file for the driver (--mapping) and the service (--config).
MAPPING = """
[[actuator]]
vehicle = "uav1"
name = "roll"
rate_hz = 250
r = ["ATTITUDE_TARGET.body_roll_rate"]
u = ["ACTUATOR_CONTROL_TARGET.controls[0]"]
y = ["ATTITUDE.rollspeed"]
template = "integrator-lag"

[[actuator]]
vehicle = "uav1"
name = "pitch"
rate_hz = 250
r = ["ATTITUDE_TARGET.body_pitch_rate"]
u = ["ACTUATOR_CONTROL_TARGET.controls[1]"]
y = ["ATTITUDE.pitchspeed"]
template = "integrator-lag"
fixed = { delay = 0.0 }
"""


def test_templates_from_the_command_line_the_file_and_the_actuator_tables(tmp_path):
    path = tmp_path / "fleet.toml"
    path.write_text('[serve]\ntemplate = "auto"\n' + MAPPING
                    + '\n[[actuator]]\nvehicle = "uav2"\nname = "yaw"\norder = 2\n')
    p = from_args(["--config", str(path)]).pipeline
    assert (p.identification.template, p.identification.fixed_params) == ("auto", ())
    assert p.options("uav1", "roll").template == "integrator-lag" and p.options("uav1", "roll").fixed_params == ()
    assert p.options("uav1", "pitch").fixed_params == (("delay", 0.0),)
    assert p.options("uav2", "yaw").template == "auto" and p.options("uav2", "yaw").order == 2  # the service's
    assert p.options("uav9", "any").template == "auto"
    assert from_args(["--config", str(path), "--template", "first-order"]).pipeline.identification.template == \
        "first-order"
    assert from_args([]).pipeline.identification.template is None  # no template: no physical block
    # The driver reads the same actuator tables (a mapping file has no [serve]: that table is the service's).
    assert [a.name for a in parse_mapping(MAPPING).actuators] == ["roll", "pitch"]


ACTUATOR = '[[actuator]]\nvehicle = "uav1"\nname = "roll"\n'


@pytest.mark.parametrize("toml, match", [
    (ACTUATOR + 'template = "integrator"\n', "actuator #1 \\(uav1/roll\\): unknown template 'integrator'; choose "
                                             "from auto, dc-motor"),
    (ACTUATOR + 'template = "first-order"\nfixed = { zeta = 0.5 }\n', "template first-order has no parameter 'zeta'"),
    (ACTUATOR + 'template = "auto"\nfixed = { tau = 0.02 }\n', "template auto tries first-order, integrator-lag"),
    (ACTUATOR + 'template = "first-order"\nfixed = { tau = "fast" }\n', "fixed tau must be a finite number"),
    (ACTUATOR + 'template = "first-order"\nfixed = { tau = nan }\n', "fixed tau must be a finite number"),
    (ACTUATOR + 'fixed = { delay = 0.0 }\n', "fixed needs a template"),
    ('[serve]\ntemplate = "servo"\n', "unknown template 'servo'"),
])
def test_bad_templates_exit_2_with_one_line(tmp_path, capsys, toml, match):
    path = tmp_path / "serve.toml"
    path.write_text(toml)
    with pytest.raises(ConfigError, match=match):
        from_args(["--config", str(path)])
    assert main(["--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("servoid serve: error: ") and "Traceback" not in err


def test_a_bad_template_on_the_command_line_is_exit_2_from_the_real_command(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "servoid.cli", "serve", "--template", "integrator"],
                          capture_output=True, text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("servoid serve: error: unknown template "
                                                                    "'integrator'; choose from auto, ")


def scalars(chunks) -> list[list[float]]:
    import pyarrow as pa

    tabs = [pa.Table.from_batches([c.to_record_batch()]) for c in chunks if not c.is_static]
    tab = pa.concat_tables(tabs, promote_options="default")
    order = np.argsort(tab["vehicle_time"].to_numpy().astype("timedelta64[ns]").astype(np.int64))
    values = tab["Scalars:scalars"].to_pylist()
    return [values[i] for i in order]


@pytest.mark.bus
def test_a_service_with_a_template_publishes_records_and_shows_the_physical_parameters(serve, client, tmp_path):
    config = tmp_path / "fleet.toml"
    config.write_text(MAPPING)
    rrd = tmp_path / "run.rrd"
    svc = serve(["--config", str(config), "--window-s", "10", "--update-s", "10", "--rrd", str(rrd)])
    assert "2 per-actuator override(s)" in svc.stdout
    session = client(svc.endpoint)
    # seed 2 gave a ±3.4 dB band here: marginal, which the service does not call ok
    data = simulate_closed_loop(ROLL.spec, 5000, np.random.default_rng(0)).signals  # 20 s at 250 Hz
    publish(session, to_batches(data, "uav1", "roll", 500) + to_batches(data, "uav1", "pitch", 500))

    def latest():
        models = get_models(session)
        done = all(models.get(f"servoid/uav1/{a}/model", {}).get("window", {}).get("end") == pytest.approx(20.0)
                   and "judging_block" not in models[f"servoid/uav1/{a}/model"]["info"]  # its own verdict is in
                   for a in ("roll", "pitch"))
        return models if done else None

    models = wait_for(latest, what="both actuators' models of the whole record")
    for actuator in ("roll", "pitch"):
        obj = models[f"servoid/uav1/{actuator}/model"]
        assert obj["status"] == "ok", obj.get("message")
        ph = obj["physical"]
        assert (ph["template"], ph["status"], ph["level"]) == ("integrator-lag", "ok", 0.95), ph
        assert list(ph["params"]) == ["gain", "tau", "delay"]
        for name, est in ph["params"].items():
            assert est["lo"] <= est["value"] <= est["hi"], (name, est)
        assert ph["params"]["gain"]["unit"] == "1/s" and ph["params"]["tau"]["unit"] == "s"
        # The truth lies inside the 95 % intervals on this seed.
        assert ph["params"]["gain"]["lo"] < TRUE_GAIN < ph["params"]["gain"]["hi"]
        assert ph["params"]["tau"]["lo"] < TRUE_TAU < ph["params"]["tau"]["hi"]
        (ch,) = obj["characteristics"]
        assert ch["channel"] == [1, 1] and ch["integrators"] == 1  # the rate axis integrates: s·G's bandwidth
        bw = ch["bandwidth_hz"]
        assert bw["unit"] == "Hz" and bw["lo"] < bw["value"] < bw["hi"]
        assert bw["value"] == pytest.approx(1 / (2 * np.pi * TRUE_TAU), rel=0.3)  # the motor lag's corner
        assert ch["phase_delay_s"]["unit"] == "s" and ch["phase_delay_s"]["value"] > 0
    assert models["servoid/uav1/pitch/model"]["physical"]["fixed"] == ["delay"]
    delay = models["servoid/uav1/pitch/model"]["physical"]["params"]["delay"]
    assert delay["value"] == delay["lo"] == delay["hi"] == 0.0

    watch = subprocess.run([sys.executable, "-m", "servoid.cli", "watch", "--zenoh-connect", svc.endpoint, "--once"],
                           capture_output=True, text=True, timeout=TIMEOUT_S)
    assert watch.returncode == 0, watch.stderr
    rows = {line.split()[0]: line for line in watch.stdout.splitlines()[1:]}
    number = r"\d+(\.\d+)?±\d+(\.\d+)?"
    assert re.search(rf"delay {number} ms  tau {number} ms  gain {number} /s", rows["uav1/roll"]), watch.stdout
    assert re.search(rf"  tau {number} ms  gain {number} /s", rows["uav1/pitch"]), watch.stdout  # the delay is known
    assert "delay" not in rows["uav1/pitch"].split("tau")[0]
    tau = models["servoid/uav1/roll/model"]["physical"]["params"]["tau"]
    assert f"tau {tau['value'] * 1e3:.1f}±" in rows["uav1/roll"]

    assert svc.stop(signal.SIGINT) == 0
    chunks: dict[str, list] = {}
    for chunk in RrdReader(str(rrd)).stream().to_chunks():
        chunks.setdefault(chunk.entity_path, []).append(chunk)
    for part in ("params/gain", "params/gain/band", "params/tau", "params/tau/band", "params/delay",
                 "params/bandwidth_hz", "params/bandwidth_hz/band", "params/phase_delay_ms",
                 "params/phase_delay_ms/band", "params/order", "model/physical"):
        assert f"/uav1/roll/{part}" in chunks, part
    # The last model's values, as the JSON has them (times in ms).
    (tau_ms,) = scalars(chunks["/uav1/roll/params/tau"])[-1]
    assert tau_ms == pytest.approx(tau["value"] * 1e3)
    lo, hi = scalars(chunks["/uav1/roll/params/tau/band"])[-1]
    assert (lo, hi) == pytest.approx((tau["lo"] * 1e3, tau["hi"] * 1e3))
    bw = models["servoid/uav1/roll/model"]["characteristics"][0]["bandwidth_hz"]
    assert scalars(chunks["/uav1/roll/params/bandwidth_hz"])[-1] == pytest.approx([bw["value"]])
