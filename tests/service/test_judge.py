"""Judgements beside the batches (docs/architecture.md, "Judgements"): a stream's windows while its
judgement runs, the republication when it ends, a judge that fails, and the real judge process."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from concurrent.futures import BrokenExecutor, Executor, Future
from pathlib import Path

import numpy as np
import pytest

from servoid.core import Signals
from servoid.service.judge import NICENESS, STOP_TIMEOUT_S, JudgeProcess
from servoid.service.app import judgement_lag_line
from servoid.service.pipeline import JUDGING, NO_LONGER_PREDICTS, JudgementLag, Pipeline, PipelineConfig
from servoid.sim import simulate_closed_loop
from servoid.sim.plants.fleet import fleet_plants

from service_helpers import TIMEOUT_S, alive, children_of, load_script, to_batches, wait_for


class HeldJudge(Executor):
    """Runs nothing until :meth:`finish` (the test decides when a judgement ends); ``fail`` makes the next
    ones raise, as a judge process that died would."""

    def __init__(self):
        self.held: list[tuple[Future, object, tuple]] = []
        self.fail = False

    def submit(self, fn, /, *args, **kwargs):
        future = Future()
        self.held.append((future, fn, args))
        return future

    def finish(self) -> int:
        done, self.held = self.held, []
        for future, fn, args in done:
            if self.fail:
                future.set_exception(RuntimeError("the judge process died"))
            else:
                future.set_result(fn(*args))
        return len(done)


def feed(pipeline: Pipeline, batches, t0: float = 0.0):
    """As the service does: each batch, then the models of finished judgements (and the next one started)."""
    updates = []
    for k, b in enumerate(batches):
        updates += pipeline.on_batch(b, now=t0 + k * 0.05).models
        updates += pipeline.collect(now=t0 + k * 0.05)
    return updates


def esc_batches(seconds: float, seed: int):
    """The 1 kHz ESC loop of the fleet benchmark (ok from a 20 s window), in 50 ms batches."""
    data = simulate_closed_loop(fleet_plants()[0], int(seconds * 1000), np.random.default_rng(seed)).signals
    return to_batches(data, "uav1", "roll", 50)


def test_windows_get_the_last_verdict_while_a_judgement_runs_and_the_latest_is_republished_when_it_ends():
    judge = HeldJudge()
    pipeline = Pipeline(PipelineConfig(window_s=20.0, update_s=1.0, searches_per_s=None), judge=judge)
    batches = esc_batches(40, seed=4)
    first = feed(pipeline, batches[:100])  # 5 s: blocks 0-4, one judgement submitted at the first, held
    assert len(first) == 5 and len(judge.held) == 1
    assert all(u.model.status == "uncertain" and u.model.message == JUDGING for u in first)
    assert all(u.model.info["judging_block"] == 0 for u in first)
    assert pipeline.collect(now=5.0) == ()  # nothing has ended
    judge.finish()
    again = pipeline.collect(now=5.1)
    assert [u.block for u in again] == [4]  # the latest window, with block 0's verdict
    assert again[0].model.info["judged_at_block"] == 0 and again[0].model.info["judging_block"] == 4
    assert len(judge.held) == 1  # block 4 was left waiting: its own judgement now
    judge.finish()
    final = pipeline.collect(now=5.2)
    assert [u.block for u in final] == [4] and "judging_block" not in final[0].model.info
    assert final[0].window == first[-1].window
    c = pipeline.status("uav1", "roll").counters
    assert (c["judged"], c["awaiting"], c["republished"], c["models"]) == (2, 5, 2, 5)
    # From then on, each update judged in time (the judge finishing between updates) is its own verdict.
    for k in range(100, 800, 20):
        updates = feed(pipeline, batches[k:k + 20], t0=k * 0.05)
        judge.finish()
        republished = pipeline.collect(now=k * 0.05 + 1.0)
        for u in (*updates, *republished):
            assert not u.model.ok or u.model.info.get("prediction_ratio", 0.0) <= 4.0 or (
                "judging_block" not in u.model.info)
    last = pipeline.status("uav1", "roll")
    assert last.model_status == "ok" and last.window["end"] == pytest.approx(40.0)


def test_an_ok_verdict_is_not_republished_for_windows_it_no_longer_predicts():
    esc = fleet_plants()[0]  # 1 kHz ESC loop, ok from a 20 s window
    data = simulate_closed_loop(esc, 60_000, np.random.default_rng(7)).signals
    y = data.y.copy()
    y[40_000:] = np.random.default_rng(3).standard_normal(y[40_000:].shape) * data.y.std()  # dead from t = 40 s
    batches = to_batches(Signals(r=data.r, u=data.u, y=y, ts=data.ts), "uav1", "esc1", 50)
    judge = HeldJudge()
    pipeline = Pipeline(PipelineConfig(window_s=20.0, update_s=1.0), judge=judge)
    for k in range(0, 800, 20):  # 40 s of good data, every judgement done before the next update
        feed(pipeline, batches[k:k + 20], t0=k * 0.05)
        judge.finish()
        pipeline.collect(now=k * 0.05 + 0.5)
    assert pipeline.status("uav1", "esc1").model_status == "ok"
    feed(pipeline, batches[800:820], t0=40.0)  # a judgement due at the first dead block, held from now on
    dead = feed(pipeline, batches[820:], t0=41.0)
    assert len(judge.held) == 1 and len(dead) == 19
    waiting = [u for u in dead if "judging_block" in u.model.info]
    assert waiting and all(not u.model.ok or u.model.info["prediction_ratio"] <= 4.0 for u in waiting)
    assert not any(u.model.ok for u in waiting if u.window.start >= 40.0 - 1e-9)
    assert any(u.model.message == NO_LONGER_PREDICTS for u in waiting)


def test_a_judgement_that_fails_is_an_error_model_counted_and_the_stream_goes_on():
    judge = HeldJudge()
    pipeline = Pipeline(PipelineConfig(window_s=10.0, update_s=1.0, searches_per_s=None), judge=judge)
    batches = esc_batches(25, seed=5)
    feed(pipeline, batches[:40])
    judge.fail = True
    judge.finish()
    (update,) = pipeline.collect(now=2.0)
    assert update.model.status == "error" and "the judge process died" in update.model.message
    assert pipeline.status("uav1", "roll").counters["judge_errors"] == 1
    judge.fail = False
    assert len(judge.held) == 1  # the waiting window is judged next
    for k in range(40, len(batches), 20):
        judge.finish()
        pipeline.collect(now=k * 0.05)
        feed(pipeline, batches[k:k + 20], t0=k * 0.05)
    judge.finish()
    pipeline.collect(now=100.0)
    status = pipeline.status("uav1", "roll")
    assert status.counters["judge_errors"] == 1 and status.counters["judged"] >= 3 and status.model_status == "ok"


def test_the_judge_process_judges_at_a_lower_priority_and_its_models_come_back():
    judge = JudgeProcess()
    try:
        assert judge.submit(os.nice, 0).result(timeout=60) == os.nice(0) + NICENESS
        pipeline = Pipeline(PipelineConfig(window_s=20.0, update_s=1.0), judge=judge)
        batches = esc_batches(30, seed=7)  # seed 6's last window: poles at |p| 1.0008, uncertain as a whole
        updates = feed(pipeline, batches)

        def final_in() -> bool:  # the last window's own verdict, as a consumer waits for it
            return updates[-1].window.end == pytest.approx(30.0) and "judging_block" not in updates[-1].model.info

        deadline = time.monotonic() + 120
        while not final_in() and time.monotonic() < deadline:
            time.sleep(0.05)
            updates += pipeline.collect(now=100.0)
        final = updates[-1]
        assert final.window.end == pytest.approx(30.0) and "judging_block" not in final.model.info
        assert final.model.status == "ok", final.model.message
        assert pipeline.status("uav1", "roll").counters["judge_errors"] == 0
    finally:
        judge.shutdown()


def test_a_stop_abandons_the_judgement_under_way_and_ends_the_judge_process():
    judge = JudgeProcess()
    pid = judge.submit(os.getpid).result(timeout=60)
    running = judge.submit(time.sleep, 60)
    deadline = time.monotonic() + 10
    while not running.running() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert running.running()
    started = time.monotonic()
    judge.shutdown()
    assert time.monotonic() - started < STOP_TIMEOUT_S
    with pytest.raises(BrokenExecutor):
        running.result(timeout=10)
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


EXIT_RIGHT_AFTER_A_STOP = """
import sys, threading, time
from servoid.service.judge import JudgeProcess
if __name__ == "__main__":
    judge = JudgeProcess()
    judge.start()
    time.sleep(float(sys.argv[1]))
    judge.submit(time.sleep, 1.0)
    judge.shutdown()
    print(threading.active_count())
"""


def test_a_stop_leaves_no_thread_behind_and_the_exit_says_nothing(tmp_path):
    """The pool's manager thread is joined at a stop: one still closing its pipe at the interpreter's exit
    printed "OSError: Bad file descriptor" from concurrent.futures' exit hook (a shard's stop, in CI): in
    14 of 40 exits 50 ms after a start, and the thread was still alive after every stop (this script
    before the fix; 0 of 240 after)."""
    script = tmp_path / "stop.py"
    script.write_text(EXIT_RIGHT_AFTER_A_STOP)
    for run in range(16):
        delay = (0.0, 0.05, 0.1, 0.5)[run % 4]  # the judge still spawning, importing, or idle
        done = subprocess.run([sys.executable, str(script), str(delay)], capture_output=True, text=True,
                              timeout=60, cwd=tmp_path)
        assert (done.returncode, done.stdout, done.stderr) == (0, "1\n", ""), (delay, done.stderr)


def test_a_service_killed_while_its_judge_starts_leaves_no_judge_behind(serve):
    svc = serve([])  # ready: the judge process exists and is most likely still importing
    judges = [pid for pid in children_of(svc.proc.pid) if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()]
    assert len(judges) == 1
    svc.proc.kill()
    svc.proc.wait(timeout=TIMEOUT_S)
    wait_for(lambda: not alive(judges[0]), what="the judge of a killed service to end")


def test_the_fleet_study_judge_does_what_its_capacity_allows_and_the_windows_it_cannot_judge_are_counted():
    """``benchmarks/trust_judge.py --fleet-capacity``: one judge for several streams, deterministic. A judge with a
    fifth of a judgement per second falls behind (fewer judgements, windows resting on old judgements); one that
    always keeps up judges every window in time; the same capacity twice gives the same figures."""
    study = load_script("benchmarks", "trust_judge")
    cases = {f"fleet-{s.name}": s for s in fleet_plants()[:2]}
    slow, again, fast = (study.fly_fleet(cases, 50.0, 5, 2, capacity, 100) for capacity in (0.2, 0.2, 100.0))
    assert slow == again
    done = lambda r: r["judge"]["judgements"] + study.SEARCH_COST * r["judge"]["searches"]  # noqa: E731
    assert done(slow) <= 0.2 * 55 + 2 * study.SEARCH_COST < done(fast)
    total = lambda r, key: sum(row[key] for row in r["rows"].values())  # noqa: E731
    assert total(fast, "windows") == total(slow, "windows") == 4 * 30
    assert total(fast, "judged_in_time") == total(fast, "windows")
    assert total(slow, "judged_in_time") < total(fast, "judged_in_time")


def test_a_judge_with_time_to_spare_searches_the_structure_of_tracked_models_and_a_busy_one_does_not():
    """docs/trust.md §7, "Spare searches": a judge that no other stream is waiting for searches the structure at a
    tracked model's scheduled judgement, where an inline judge reuses it; one that other streams wait for does not
    (and an inline judge has no spare time: it is the worker's)."""
    data = {v: simulate_closed_loop(fleet_plants()[0], 50_000, np.random.default_rng(seed)).signals
            for v, seed in (("v1", 5), ("v2", 6), ("v3", 7))}
    config = PipelineConfig(window_s=20.0, update_s=1.0, searches_per_s=None)

    def full_window_structures(updates) -> list[str]:  # how each judgement of a full window chose its structure
        return [u.model.structure.selection for u in updates if u.block >= 20
                and u.model.structure is not None and u.model.structure.selection != "tracked"]

    idle = HeldJudge()
    pipeline = Pipeline(config, judge=idle)
    judged_alone = []
    for k, b in enumerate(to_batches(data["v1"], "v1", "a", 50)):
        judged_alone += feed(pipeline, [b], t0=k * 0.05)
        idle.finish()
    inline = Pipeline(config)
    judged_inline = feed(inline, to_batches(data["v1"], "v1", "a", 50))
    alone, own = full_window_structures(judged_alone), full_window_structures(judged_inline)
    assert pipeline.status("v1", "a").counters["spare_searches"] > 0
    assert inline.status("v1", "a").counters["spare_searches"] == 0
    assert "reused" in own and alone.count("holdout") > own.count("holdout")

    busy = HeldJudge()
    pipeline = Pipeline(config, judge=busy)
    streams = [to_batches(d, v, "a", 50) for v, d in data.items()]
    for k, batches in enumerate(zip(*streams)):
        feed(pipeline, batches, t0=k * 0.05)
        if k % 160 == 159:  # one judgement every 8 s for three streams: always someone waiting
            busy.finish()
    shared = [pipeline.status(v, "a").counters for v in data]
    assert sum(c["judged"] for c in shared) >= 5 and all(c["spare_searches"] == 0 for c in shared), shared


def test_a_judge_that_falls_behind_is_said_per_stream_and_for_the_service_and_one_that_keeps_up_is_not():
    judge = HeldJudge()
    pipeline = Pipeline(PipelineConfig(window_s=20.0, update_s=1.0, searches_per_s=None), judge=judge)
    streams = [to_batches(simulate_closed_loop(fleet_plants()[0], 50_000, np.random.default_rng(seed)).signals,
                          "uav1", name, 50) for seed, name in ((5, "m1"), (6, "m2"))]
    assert pipeline.judgement_lag() == JudgementLag(0, 0, 0, 20)
    for k in range(0, 600, 20):  # 30 s and not one judgement finished: every model rests on none
        for batches in streams:
            feed(pipeline, batches[k:k + 20], t0=k * 0.05)
    status = pipeline.status("uav1", "m1")
    assert status.judgement_age == 30 and status.to_dict()["judgement_age_updates"] == 30
    lag = pipeline.judgement_lag()
    assert lag == JudgementLag(streams=2, behind=2, oldest=30, limit=20)
    assert "2 of 2 streams" in judgement_lag_line(lag) and "the oldest 30" in judgement_lag_line(lag)
    for k in range(600, 1000, 20):  # the judge keeps up: each update's judgement ends before the next
        for batches in streams:
            feed(pipeline, batches[k:k + 20], t0=k * 0.05)
        while judge.finish():
            pipeline.collect(now=k * 0.05 + 0.9)
    ages = [pipeline.status("uav1", name).judgement_age for name in ("m1", "m2")]
    assert max(ages) <= 20, ages  # tracked between judgements, a judgement per window length
    assert pipeline.judgement_lag().behind == 0 and judgement_lag_line(pipeline.judgement_lag()) is None


def test_after_a_vehicle_clock_reset_the_stream_is_judged_afresh_and_no_verdict_of_the_old_clock_is_published():
    judge = HeldJudge()
    pipeline = Pipeline(PipelineConfig(window_s=20.0, update_s=1.0, searches_per_s=None), judge=judge)
    data = simulate_closed_loop(fleet_plants()[0], 90_000, np.random.default_rng(8)).signals
    cut = 50_000  # a 50 s flight, then the flight controller restarts: its clock starts at 0 again
    part = lambda a, b: Signals(r=data.r[a:b], u=data.u[a:b], y=data.y[a:b], ts=data.ts)  # noqa: E731
    before = to_batches(part(0, cut), "uav1", "roll", 50)
    after = to_batches(part(cut, len(data.r)), "uav1", "roll", 50, seq0=len(before))
    for k in range(0, len(before), 20):
        feed(pipeline, before[k:k + 20], t0=k * 0.05)
        if k + 400 < len(before):  # the last 20 s: a judgement (one per window length) still under way at the reset
            while judge.finish():
                pipeline.collect(now=k * 0.05 + 0.9)
    judged_before = pipeline.status("uav1", "roll").counters["judged"]
    assert judged_before >= 5 and judge.held
    published = []
    for k in range(0, len(after), 20):
        t0 = (len(before) + k) * 0.05
        published += feed(pipeline, after[k:k + 20], t0=t0)
        while judge.finish():
            published += pipeline.collect(now=t0 + 0.9)
    status = pipeline.status("uav1", "roll")
    assert status.counters["time_resets"] == 1
    assert status.counters["judged"] - judged_before >= 10  # judged afresh on the new clock, not waiting for it
    # No model of the new clock rests on a verdict numbered on the old one (a block "after" its own window).
    late = [(u.block, u.model.info["judged_at_block"]) for u in published if "judged_at_block" in u.model.info
            and u.model.info["judged_at_block"] > u.block]
    assert not late, late[:5]
    assert status.model_status == "ok" and 0 <= status.judgement_age <= 20
