"""The paper's Table 1 through the service path (docs/physical.md, "Table 1 through the service").

The same speed-step data as :func:`servoid.sim.studies.paper.table1_experiment`, cut into the batches a
driver publishes (0.1 s, the experiment's blocks) and fed to the service's streaming pipeline
(:class:`servoid.service.pipeline.Pipeline`, no bus: the pipeline is the service's whole computation)
with the actuator's identification options set as a mapping file sets them: order 4, the experiment's
horizon, ``template = "induction-motor"`` with Rs, Ls, Lr, pole pairs and the new speed fixed. Each
model update carries its ``physical`` block: Rr and Lm with their 95 % intervals, at the update blocks
ending at the table's times. The accumulator strategies map onto the service's windows:

* ``restart`` — the driver restarts the stream at the step (its clock starts again, the service empties
  the window on the clock reset: ``time_resets`` in the stream's status); a sliding window long enough
  to hold everything since. Only the last second before the step is published (the models of the old
  plant cost time and are not in the table).
* ``forgetting`` — the service's exponential forgetting with the experiment's λ.
* ``none`` — one sliding window over the whole record.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from servoid.core.lti import frequency_response_error
from servoid.core.trust import IdentifyOptions
from servoid.core.wire import SampleBatch
from servoid.service.pipeline import Pipeline, PipelineConfig
from servoid.sim.studies import paper

VEHICLE, ACTUATOR = "bench", "motor"


def _pipeline_config(config: paper.Table1Config, ts: float, omega_after: float) -> PipelineConfig:
    fixed = (("Rs", paper.MOTOR["Rs"]), ("Ls", paper.MOTOR["Ls"]), ("Lr", paper.MOTOR["Lr"]),
             ("pole_pairs", float(paper.POLE_PAIRS)), ("omega_r", float(omega_after)))
    options = IdentifyOptions(order=config.order, horizon=config.horizon, template="induction-motor",
                              fixed_params=fixed)
    last = max(config.times)
    if config.strategy == "forgetting":
        return PipelineConfig(window_s=None, forgetting=config.lam(ts), update_s=1.0, identification=options)
    span = last - config.t_step if config.strategy == "restart" else last
    return PipelineConfig(window_s=float(math.ceil(span)), update_s=1.0, identification=options)


def table1_through_service(config: paper.Table1Config = paper.Table1Config(), *,
                           progress: Callable[[str], None] | None = None) -> paper.Table1Result:
    """One seed of Table 1 through the service's pipeline (module docstring); ``times`` must lie on whole
    seconds after the step (the update blocks are 1 s)."""
    start = time.perf_counter()
    w1, w2 = paper.rpm_to_rad_s(config.speed_before_rpm), paper.rpm_to_rad_s(config.speed_after_rpm)
    before = paper.induction_motor_spec(w1, output_noise_std=config.output_noise_std)
    after = paper.induction_motor_spec(w2, output_noise_std=config.output_noise_std)
    ts = before.ts
    n_step, n_end = round(config.t_step / ts), round(max(config.times) / ts)
    signals = paper.simulate_speed_step(before, after, n_step, n_end, np.random.default_rng(config.seed))
    pipeline = Pipeline(_pipeline_config(config, ts, w2))
    restart = config.strategy == "restart"
    first = max(n_step - round(1.0 / ts), 0) if restart else 0
    step_us = round(ts * 1e6)
    block = max(1, round(config.block_s / ts))
    wanted = {round(t, 6): i for i, t in enumerate(config.times)}
    found: dict[int, object] = {}
    k, seq = first, 0
    while k < n_end:
        e = min(k + block, n_end, n_step if k < n_step else n_end)
        after_step = restart and k >= n_step
        idx = np.arange(k, e) - (n_step if after_step else 0)
        batch = SampleBatch.of(VEHICLE, ACTUATOR, 1 if after_step else 0, seq, 1.0 / ts, idx * step_us,
                               signals.r[k:e], signals.u[k:e], signals.y[k:e])
        for update in pipeline.on_batch(batch, now=time.perf_counter()).models:
            t = round(update.window.end + (config.t_step if restart and after_step else 0.0), 6)
            if t in wanted:
                found[wanted[t]] = update
                if progress is not None:
                    progress(f"t = {t:g} s")
        k, seq = e, seq + 1
    return _result(config, found, after, start)


def _result(config: paper.Table1Config, found: dict, after, start: float) -> paper.Table1Result:
    nan = float("nan")
    rows = []
    for i in range(len(config.times)):
        update = found.get(i)
        model = None if update is None else update.model
        ph = None if model is None else model.physical
        if ph is None or not ph.params or model.order == 0:
            why = "no model update" if model is None else f"{model.status}: {model.message}"
            rows.append((nan, nan, nan, nan, math.inf, 0 if update is None else update.window.samples, why,
                         (nan, nan), (nan, nan)))
            continue
        rr, lm = ph.params["Rr"], ph.params["Lm"]
        status = model.status if ph.ok else f"{model.status}; template {ph.status}: {ph.message}"
        rows.append((rr.value, lm.value, 100 * abs(rr.value - paper.MOTOR["Rr"]) / paper.MOTOR["Rr"],
                     100 * abs(lm.value - paper.MOTOR["Lm"]) / paper.MOTOR["Lm"],
                     frequency_response_error(model.with_(status="ok"), after.truth), update.window.samples,
                     status, (rr.lo, rr.hi), (lm.lo, lm.hi)))
    cols = list(zip(*rows))
    return paper.Table1Result(config, tuple(float(t) for t in config.times), *(tuple(c) for c in cols[:5]),
                              tuple(int(s) for s in cols[5]), tuple(cols[6]), time.perf_counter() - start,
                              tuple(cols[7]), tuple(cols[8]))
