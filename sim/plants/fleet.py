"""The actuators of a fleet's vehicles at 1 kHz, as the service's load benchmark flies them.

Three closed loops a multirotor or a fixed wing carries, each identifiable (``ok`` models) from a
20 s window: an ESC/motor (first-order lag), a body-rate axis (integrator and lag, 2-sample delay)
and a control-surface servo (12 Hz, lightly damped, 1.5-sample delay), under PI loops. A vehicle's
actuator ``i`` flies loop ``i mod 3``.
"""

from __future__ import annotations

from servoid.core.physical import template_model
from servoid.sim.plants.specs import Controller, PlantSpec


def _pi(name: str, template: str, values: dict, ts: float, kp: float, ki: float, **noise) -> PlantSpec:
    truth = template_model(template, values, ts)
    return PlantSpec(name, f"{template} {values}", truth, Controller.pi(kp, ki), **noise)


def fleet_plants(ts: float = 0.001) -> tuple[PlantSpec, ...]:
    """ESC, rate axis, servo sampled at ``ts`` (their PI gains scale with it)."""
    esc_gain, esc_tau = 1.5, 0.030
    esc_kp = 0.5 / esc_gain  # integral time = the lag: crossover ≈ 0.5 / tau
    rate_gain, rate_tau = 100.0, 0.020
    rate_kp = 0.3 / (rate_gain * rate_tau)  # P-dominant, integral time 1 s
    servo_kp = 0.6
    return (
        _pi("esc", "first-order", {"gain": esc_gain, "tau": esc_tau, "delay": 0.0}, ts, esc_kp, esc_kp * ts / esc_tau,
            output_noise_std=0.05, output_noise_pole=0.9, input_noise_std=0.01),
        _pi("rate", "integrator-lag", {"gain": rate_gain, "tau": rate_tau, "delay": 2 * ts}, ts, rate_kp, rate_kp * ts,
            output_noise_std=0.1, output_noise_pole=0.95, input_noise_std=0.01, excitation_std=4.0),
        _pi("servo", "second-order", {"gain": 1.0, "wn_hz": 12.0, "zeta": 0.15, "delay": 1.5 * ts}, ts, servo_kp,
            servo_kp * ts * 10.0, output_noise_std=0.1, output_noise_pole=0.9, input_noise_std=0.01),
    )
