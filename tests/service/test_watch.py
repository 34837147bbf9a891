"""``servoid watch`` table formatting (the bus part is exercised in test_service_bus.py)."""

from __future__ import annotations

import numpy as np

from servoid.core.lti import from_continuous
from servoid.core.model import Model
from servoid.service.watch import dominant_poles, dynamics, render


def servo_model(wn_hz: float = 8.0, zeta: float = 0.3) -> Model:
    wn = 2 * np.pi * wn_hz
    a = [[0, 1], [-wn * wn, -2 * zeta * wn]]
    return from_continuous(a, [[0], [wn * wn]], [[1, 0]], [[0]], 0.005)


def test_dominant_poles_as_frequency_damping_and_time_constant():
    assert dominant_poles(servo_model()) == "8 Hz ζ0.30"
    lag = from_continuous([[-20.0]], [[20.0]], [[1.0]], [[0.0]], 0.005)
    assert dominant_poles(lag) == "τ 0.05 s"
    assert dominant_poles(Model.failed("insufficient_data", "short", ts=0.005, n_u=1, n_y=1, method="corr")) == "-"


def test_table_has_one_sorted_row_per_actuator():
    now = 1000.0
    models = {
        "uav2/yaw": {**servo_model(12.0, 0.5).to_dict(vehicle="uav2", actuator="yaw"), "identified_at": now - 3.0,
                     "window": {"start": 0.0, "end": 20.0, "samples": 4000},
                     "fit": {"correlation_fit_pct": 99.0, "holdout_fit_pct": 91.23}},
        "uav1/roll": {**Model.failed("insufficient_excitation", "r does not reach u", ts=0.005, n_u=1, n_y=1,
                                     method="corr").to_dict(vehicle="uav1", actuator="roll")},
    }
    lines = render(models, {"uav2/yaw": {"lost_batches": 2, "queue_drops": 1}}, now).splitlines()
    assert lines[0].split()[:2] == ["ACTUATOR", "STATUS"]
    assert lines[1].startswith("uav1/roll") and "insufficient_excitation" in lines[1]
    # No band in this model object: "-"; the fit shown is the held-out one.
    assert lines[2].split() == ["uav2/yaw", "ok", "2", "12", "Hz", "ζ0.50", "-", "91.2", "0.0–20.0", "3.0", "3"]


def test_the_band_of_a_served_model_is_shown():
    from servoid.core import identify
    from servoid.sim import simulate_closed_loop
    from service_helpers import quiet

    spec = quiet("servo")
    model = identify(simulate_closed_loop(spec, 4000, np.random.default_rng(0)).signals)
    assert model.ok
    obj = {**model.to_dict(vehicle="uav1", actuator="servo"), "identified_at": 10.0}
    row = render({"uav1/servo": obj}, {}, 10.0).splitlines()[1]
    band = model.uncertainty
    assert f"±{band.width_db:.1f} dB/±{band.width_deg:.0f}°" in row


def test_an_80_column_terminal_gets_two_short_lines_per_actuator():
    now = 1000.0
    rejected = Model.failed("uncertain", "the 95 % band is ±7.8 dB / ±65°: too little data or excitation for "
                            "order 3; record longer, excite more, or fix a lower --order", ts=0.005, n_u=1, n_y=1,
                            method="corr")
    models = {
        "fleet-alpha-uav17/left-aileron": {**servo_model(12.0, 0.5).to_dict(vehicle="fleet-alpha-uav17",
                                                                            actuator="left-aileron"),
                                           "identified_at": now - 1.0,
                                           "window": {"start": 1200.0, "end": 1220.0, "samples": 4000},
                                           "fit": {"holdout_fit_pct": 91.23}},
        "fleet-alpha-uav17/rudder": rejected.to_dict(vehicle="fleet-alpha-uav17", actuator="rudder"),
    }
    wide = render(models, {}, now)
    assert max(map(len, wide.splitlines())) > 80  # the case at hand: the table does not fit
    lines = render(models, {}, now, width=80).splitlines()
    assert len(lines) == 4 and all(len(line) <= 80 for line in lines), lines
    assert lines[0].startswith("fleet-alpha-uav17/left-aileron  ok  order 2  fit 91.2 %")
    assert "12 Hz ζ0.50" in lines[1] and "1200.0–1220.0" in lines[1]
    assert lines[2].startswith("fleet-alpha-uav17/rudder  uncertain")
    assert lines[3].startswith("  the 95 % band is ±7.8 dB") and lines[3].endswith("…")  # why, cut to the width
    assert render(models, {}, now, width=400) == wide  # a wide terminal keeps the table


# --- the numbers that matter: a template's delay, lag and gain, else bandwidth and phase delay ------
def rate_axis(physical_status: str = "ok", fixed: tuple[str, ...] = ()) -> Model:
    """A served rate axis as the service publishes it: characteristics, and an integrator-lag block."""
    from servoid.core.model import Characteristics, Estimate, Physical

    model = from_continuous([[0.0, 150.0], [0.0, -40.0]], [[0.0], [40.0]], [[1.0, 0.0]], [[0.0]], 0.004)
    ch = Characteristics(Estimate(5.8, 4.6, 7.2, "Hz"), Estimate(0.021, 0.017, 0.025, "s"), 5.8, 1)
    params = {"gain": Estimate(139.25, 126.2, 152.3, "1/s"), "tau": Estimate(0.0243, 0.0217, 0.0271, "s"),
              "delay": Estimate(0.0075, 0.0062, 0.0088, "s") if "delay" not in fixed else Estimate(0.0, 0.0, 0.0, "s")}
    ph = Physical("integrator-lag", physical_status, params, 45.0, fixed=fixed,
                  message="" if physical_status == "ok" else "the actuator is not this template")
    return model.with_(characteristics=(ch,), physical=ph)


def test_a_template_shows_delay_lag_and_gain_with_their_intervals():
    assert dynamics(rate_axis()) == "delay 7.5±1.3 ms  tau 24.3±2.7 ms  gain 139±13 /s"
    assert dynamics(rate_axis(fixed=("delay",))) == "tau 24.3±2.7 ms  gain 139±13 /s"  # a known delay is not news
    # A template the data reject is marked, never shown as if it were usable.
    assert dynamics(rate_axis("poor_fit")) == ("(integrator-lag poor_fit) delay 7.5±1.3 ms  tau 24.3±2.7 ms  "
                                               "gain 139±13 /s")


def test_without_a_template_bandwidth_and_phase_delay_replace_the_integrators_pole():
    """A rate axis integrates: its pole at z ≈ 1 said "unstable τ 2.1 s"; what it does is its bandwidth."""
    axis = rate_axis().with_(physical=None)
    assert dynamics(axis) == "bw 5.8±1.3 Hz  phase delay 21.0±4.0 ms"
    from servoid.core.model import Physical

    empty = axis.with_(physical=Physical("integrator-lag", "failed", {}, message="did not converge"))
    assert dynamics(empty) == "(integrator-lag failed) bw 5.8±1.3 Hz  phase delay 21.0±4.0 ms"
    assert dynamics(Model.failed("insufficient_data", "short", ts=0.004, n_u=1, n_y=1, method="corr")) == "-"
    # A model of an older service (no characteristics) still shows its slowest poles.
    assert dynamics(servo_model()) == "8 Hz ζ0.30"
    obj = {**rate_axis().to_dict(vehicle="uav1", actuator="roll"), "identified_at": 10.0}
    row = render({"uav1/roll": obj}, {}, 10.0).splitlines()
    assert "DYNAMICS (± 95 %)" in row[0] and "delay 7.5±1.3 ms  tau 24.3±2.7 ms  gain 139±13 /s" in row[1]
