"""``servoid demo``, the README's first command, end to end across processes (emulator → driver → service)."""

from __future__ import annotations

import re
import subprocess
import sys

from rerun.chunk import RrdReader


def test_demo_runs_the_whole_product_on_loopback(tmp_path):
    rrd = tmp_path / "demo.rrd"
    proc = subprocess.run([sys.executable, "-m", "servoid.cli", "demo", "--duration", "30", "--rrd", str(rrd)],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert "servoid/uav1/roll/model: status ok" in out
    errors = [float(x) for x in re.findall(r"frequency-response error vs truth: ([0-9.]+)", out)]
    assert len(errors) == 1 and errors[0] < 0.15, out
    # The service fitted the roll axis's template; its parameters stand beside the true ones (gain 150 1/s,
    # tau 25 ms, no delay), with their 95 % intervals where the template fits, and the template's status
    # says whether to use them.
    assert re.search(r"physical template integrator-lag: (ok|poor_fit|uncertain|not_identified|failed) ", out), out
    for name, true in (("gain", "150 1/s"), ("tau", "25 ms"), ("delay", "0 ms")):
        assert re.search(rf"\n    {name} +\S+( \[\S+, \S+\])? \S+ +true {true}\b", out), (name, out)
    assert "bandwidth" in out
    reader = RrdReader(str(rrd))
    paths = {c.entity_path for c in reader.stream().to_chunks()}
    assert "/uav1/roll/signals/y" in paths and "/uav1/roll/model/poles" in paths
    assert {"/uav1/roll/params/tau", "/uav1/roll/params/tau/band", "/uav1/roll/model/physical"} <= paths


def test_demo_offline_shows_the_closed_loop_bias():
    proc = subprocess.run([sys.executable, "-m", "servoid.cli", "demo", "--offline"], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    corr, moesp = (float(x) for x in re.findall(r"frequency-response error vs truth: ([0-9.]+)", proc.stdout))
    assert corr < 0.1 and moesp > 0.5
