"""``servoid serve`` across processes on 127.0.0.1: a driver-like publisher, ``get`` on the model
keys, status and liveliness, restart after SIGKILL, clean stop on SIGINT/SIGTERM, the .rrd."""

from __future__ import annotations

import io
import json
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from servoid.core import Model, frequency_response_error
from servoid.core.wire import samples_key
from servoid.service.app import run_service
from servoid.service.config import from_args
from servoid.sim import simulate_closed_loop
from service_helpers import TIMEOUT_S, free_port, get_models, publish, quiet, to_batches, wait_for

pytestmark = pytest.mark.bus

#: The servo benchmark with quiet sensors: windows of 10 s (2 000 samples) give ``ok`` models.
SERVO = quiet("servo")


def servo_batches(vehicle: str, actuator: str, n: int, seed: int, **kw):
    data = simulate_closed_loop(SERVO, n, np.random.default_rng(seed)).signals
    return to_batches(data, vehicle, actuator, 500, **kw)


def model_ending_at(session, key: str, end: float, *, settle_s: float = 0.0):
    """The window's final model: the one without ``info.judging_block`` (a judgement of it under way), and with
    ``settle_s`` the one that stays so that long (a search the judgement asked for may republish the window)."""
    def found():
        obj = get_models(session, key).get(key)
        final = obj is not None and obj["window"]["end"] == pytest.approx(end) and "judging_block" not in obj["info"]
        return obj if final else None

    obj = wait_for(found, what=f"the final model of {key} ending at {end} s")
    deadline, since = time.monotonic() + TIMEOUT_S, time.monotonic()
    while time.monotonic() - since < settle_s and time.monotonic() < deadline:
        time.sleep(0.1)
        now = found()
        if now != obj:
            obj, since = now or obj, time.monotonic()
    return obj


def test_serve_identifies_streams_across_processes_and_stops_cleanly(serve, client, tmp_path):
    (tmp_path / "run.part-0099.rrd").write_bytes(b"an earlier run's")
    svc = serve(["--window-s", "100", "--update-s", "25", "--id", "svc-test", "--state-dir", str(tmp_path / "state"),
                 "--rrd", str(tmp_path / "run.rrd"), "--rrd-segment-mib", "1e-6"])  # a byte: a new file per model
    assert svc.endpoint in svc.stdout and str(tmp_path / "run.rrd") in svc.stdout
    assert "removed 1 segment(s) of an earlier run (run.part-0099.rrd" in svc.stdout
    assert "run.rrd (then run.part-0001.rrd, … every " in svc.stdout
    assert not (tmp_path / "run.part-0099.rrd").exists()
    assert str(tmp_path / "state") in svc.stdout
    session = client(svc.endpoint)
    statuses: dict[str, dict] = {}
    sub = session.declare_subscriber("servoid/*/*/status",
                                     lambda s: statuses.__setitem__(str(s.key_expr), json.loads(s.payload.to_string())))
    # A live watch beside the traffic: it sees the binary sample batches go by and must ignore them.
    watch_out, watch_err = tmp_path / "watch.out", tmp_path / "watch.err"
    with open(watch_out, "wb") as out, open(watch_err, "wb") as err:
        live_watch = subprocess.Popen([sys.executable, "-m", "servoid.cli", "watch", "--zenoh-connect", svc.endpoint,
                                       "--refresh", "0.2"], stdout=out, stderr=err)
    wait_for(lambda: "no models" in watch_out.read_text(), what="servoid watch to be subscribed")
    publish(session, servo_batches("uav1", "roll", 40_000, seed=1) + servo_batches("uav2", "yaw", 20_000, seed=2))

    roll = model_ending_at(session, "servoid/uav1/roll/model", 200.0)
    yaw = model_ending_at(session, "servoid/uav2/yaw/model", 100.0)
    for obj, vehicle in ((roll, "uav1"), (yaw, "uav2")):
        assert obj["schema"] == "servoid.model/1" and obj["vehicle"] == vehicle and obj["status"] == "ok"
        assert obj["window"]["samples"] == 20_000 and obj["service"] == "svc-test"
    assert frequency_response_error(Model.from_dict(roll), SERVO.truth) < 0.25

    tokens = [str(r.ok.key_expr) for r in session.liveliness().get("servoid/@live/**", timeout=TIMEOUT_S) if r.ok]
    assert "servoid/@live/service/svc-test" in tokens

    session.put(samples_key("uav1", "roll"), b"not a sample batch")
    status = wait_for(lambda: (s := statuses.get("servoid/uav1/roll/status")) and s["decode_errors"] == 1 and s,
                      what="a status counting the decode error")
    assert (status["batches"], status["lost_batches"], status["queue_drops"], status["models"]) == (80, 0, 0, 8)
    assert status["model_status"] == "ok" and status["latency_ms"] >= 0
    sub.undeclare()

    wait_for(lambda: "uav2/yaw" in watch_out.read_text(), what="servoid watch to show the models")
    live_watch.send_signal(signal.SIGINT)
    assert live_watch.wait(timeout=TIMEOUT_S) == 0
    assert watch_err.read_text() == ""  # no traceback from its subscriber callbacks
    last = watch_out.read_text().splitlines()[-3:]
    assert last[0].startswith("ACTUATOR") and "uav1/roll" in last[1] and " ok " in last[1], last

    watch = subprocess.run([sys.executable, "-m", "servoid.cli", "watch", "--zenoh-connect", svc.endpoint, "--once"],
                           capture_output=True, text=True, timeout=TIMEOUT_S)
    assert watch.returncode == 0, watch.stderr
    assert "uav1/roll" in watch.stdout and "uav2/yaw" in watch.stdout
    # No template asked for: bandwidth and phase delay, with their 95 % intervals.
    number = r"\d+(\.\d+)?±\d+(\.\d+)?"
    assert re.search(rf"uav1/roll .* bw {number} Hz  phase delay {number} ms", watch.stdout), watch.stdout

    assert svc.stop(signal.SIGINT) == 0
    assert "stopped: 120 batches, 12 models, 1 decode errors, 0 queue drops" in svc.stdout
    from rerun.chunk import RrdReader

    segments = sorted(tmp_path.glob("run*.rrd"))
    status_rows = sum(c.num_rows for path in segments for c in RrdReader(str(path)).stream().to_chunks()
                      if c.entity_path.endswith("/model/status"))
    # Every model recorded (12, and those put again with a later judgement), each starting a new file.
    assert status_rows >= 12 and len(segments) == status_rows + 1
    paths = {c.entity_path for path in segments for c in RrdReader(str(path)).stream().to_chunks()}
    assert {"/uav1/roll/model/poles", "/uav2/yaw/model/bode/magnitude_db", "/uav1/roll/signals/y"} <= paths
    assert (tmp_path / "state" / "uav1" / "roll.json").exists()


def test_restart_after_sigkill_serves_the_last_model_at_once(serve, client, tmp_path):
    state = str(tmp_path / "state")
    args = ["--window-s", "50", "--update-s", "25", "--state-dir", state]
    first = serve(args, name="first")
    batches = servo_batches("uav1", "roll", 20_000, seed=3)
    publish(client(first.endpoint), batches[:20])  # 50 s of vehicle time
    before = model_ending_at(client(first.endpoint), "servoid/uav1/roll/model", 50.0, settle_s=2.0)
    first.proc.send_signal(signal.SIGKILL)
    first.proc.wait(timeout=TIMEOUT_S)

    second = serve(args, name="second")
    assert "1 restored" in second.stdout
    session = client(second.endpoint)
    assert get_models(session)["servoid/uav1/roll/model"] == before  # served at once, as it was

    publish(session, batches[20:])
    after = model_ending_at(session, "servoid/uav1/roll/model", 100.0)
    assert after["identified_at"] > before["identified_at"] and after["window"]["start"] == pytest.approx(50.0)
    assert second.stop(signal.SIGTERM) == 0


def verdict(obj: dict) -> tuple:
    model = Model.from_dict(obj)
    return (model.status, model.message, *(m.tolist() for m in (model.a, model.b, model.c, model.d)))


def test_a_tracked_update_reaches_the_state_dir_at_a_clean_stop_and_its_verdict_survives_a_sigkill(serve, client,
                                                                                                     tmp_path):
    """An update that repeats its judgement's verdict (tracked) is written by the state's writer thread, not before
    its put (docs/resources.md, "State directory"): a clean stop writes it, exactly as it was put; a restart after
    SIGKILL serves the same verdict — status, message, matrices — from that update or the judgement it repeats."""
    batches = servo_batches("uav1", "roll", 15_000, seed=4)  # 75 s: judged at 50 s, tracked at 75 s
    for stop in ("clean", "kill"):
        state = tmp_path / stop
        svc = serve(["--window-s", "50", "--update-s", "25", "--state-dir", str(state)], name=stop)
        session = client(svc.endpoint)
        publish(session, batches[:20])
        model_ending_at(session, "servoid/uav1/roll/model", 50.0, settle_s=1.0)  # judged, before the next block
        publish(session, batches[20:])
        tracked = model_ending_at(session, "servoid/uav1/roll/model", 75.0)
        assert tracked["status"] == "ok" and tracked["order_selection"] == "tracked", tracked["order_selection"]
        if stop == "clean":
            assert svc.stop(signal.SIGTERM) == 0
            assert json.loads((state / "uav1" / "roll.json").read_text()) == tracked
            continue
        svc.proc.send_signal(signal.SIGKILL)
        svc.proc.wait(timeout=TIMEOUT_S)
        again = serve(["--window-s", "50", "--update-s", "25", "--state-dir", str(state)], name="again")
        served = get_models(client(again.endpoint))["servoid/uav1/roll/model"]
        assert verdict(served) == verdict(tracked) and served["window"]["end"] in (50.0, 75.0)
        assert again.stop(signal.SIGTERM) == 0


def test_unwritable_state_dir_and_recording_keep_the_service_serving(serve, client, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    svc = serve(["--window-s", "10", "--update-s", "10", "--state-dir", str(blocker / "state"),
                 "--rrd", str(blocker / "run.rrd")])
    assert "not writable" in svc.stderr and "cannot write recording" in svc.stderr
    session = client(svc.endpoint)
    publish(session, servo_batches("uav1", "roll", 4000, seed=4))
    assert model_ending_at(session, "servoid/uav1/roll/model", 20.0)["status"] == "ok"
    assert svc.stop() == 0


def test_two_services_share_a_fleet_through_a_router(client):
    """Key expressions split the work; a zenoh session in router mode connects everyone."""
    from servoid.edge.bus import make_config

    router_ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(make_config(mode="router", listen=[router_ep])):
        stops, threads, codes = [], [], {}
        for fleet in ("fleet-a", "fleet-b"):
            config = from_args(["--keys", f"servoid/{fleet}/**", "--listen", f"tcp/127.0.0.1:{free_port()}",
                                "--connect", router_ep, "--id", f"svc-{fleet}", "--window-s", "20",
                                "--update-s", "20"])
            stop, ready = threading.Event(), threading.Event()
            thread = threading.Thread(target=lambda c=config, s=stop, r=ready, f=fleet: codes.__setitem__(
                f, run_service(c, s, ready=r, out=io.StringIO(), err=io.StringIO())))
            thread.start()
            assert ready.wait(TIMEOUT_S)
            stops.append(stop)
            threads.append(thread)
        try:
            session = client(router_ep)
            publish(session, servo_batches("fleet-a", "roll", 4000, seed=5)
                    + servo_batches("fleet-b", "roll", 4000, seed=6))
            models = wait_for(lambda: (m := get_models(session)) and len(m) == 2 and m, what="both fleets' models")
            assert models["servoid/fleet-a/roll/model"]["service"] == "svc-fleet-a"
            assert models["servoid/fleet-b/roll/model"]["service"] == "svc-fleet-b"
        finally:
            for stop in stops:
                stop.set()
            for thread in threads:
                thread.join(TIMEOUT_S)
    assert codes == {"fleet-a": 0, "fleet-b": 0}


def test_get_serves_the_latest_model_or_the_latest_ok_one(client):
    """In process (``run_service``, as ``servoid demo`` will use it): ``?status=ok`` skips failures."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = from_args(["--listen", endpoint, "--window-s", "10", "--update-s", "10"])
    stop, ready, codes = threading.Event(), threading.Event(), []
    thread = threading.Thread(target=lambda: codes.append(run_service(config, stop, ready=ready, out=io.StringIO())))
    thread.start()
    try:
        assert ready.wait(TIMEOUT_S)
        session = client(endpoint)
        good = servo_batches("uav1", "roll", 2000, seed=7)
        quiet = [type(b).of(b.vehicle, b.actuator, b.segment_id, b.seq, b.rate_hz, b.t_us, np.zeros_like(b.r), b.u, b.y)
                 for b in servo_batches("uav1", "roll", 2000, seed=8, t0_us=10_000_000, seq0=len(good))]
        publish(session, good)  # 10 s excited, judged ok; then 10 s without excitation (r = 0)
        assert model_ending_at(session, "servoid/uav1/roll/model", 10.0)["status"] == "ok"
        publish(session, quiet)
        latest = model_ending_at(session, "servoid/uav1/roll/model", 20.0)
        # r is zero inside the window but the segment runs on from the excited block, so its lagged
        # products still see the last excited rows: "constant" or "does not reach u" depending on rounding
        assert latest["status"] == "insufficient_excitation"
        assert re.match(r"r\[0\] is constant|r does not reach u", latest["message"]), latest["message"]
        ok = get_models(session, "servoid/uav1/roll/model?status=ok")["servoid/uav1/roll/model"]
        assert ok["status"] == "ok" and ok["window"]["end"] == pytest.approx(10.0)
    finally:
        stop.set()
        thread.join(TIMEOUT_S)
    assert codes == [0]


def test_a_status_counts_the_held_batches_of_a_block_not_yet_complete(serve, client):
    """Batches that only continue a block wait to be fed with its last one (docs/architecture.md, "Intake"):
    the stream's status must still count every batch and sample, and the stop every batch."""
    svc = serve(["--window-s", "20", "--update-s", "20"])
    session = client(svc.endpoint)
    statuses: dict[str, dict] = {}
    sub = session.declare_subscriber("servoid/uav1/roll/status",
                                     lambda s: statuses.__setitem__("last", json.loads(s.payload.to_string())))
    publish(session, servo_batches("uav1", "roll", 1_700, seed=3))  # 4 batches, 8.5 s of a 20 s block: 3 held
    status = wait_for(lambda: (s := statuses.get("last")) and s["batches"] == 4 and s,
                      what="a status counting all four batches")
    assert status["samples"] == 1_700 and status["models"] == 0 and status["lost_batches"] == 0
    sub.undeclare()
    assert svc.stop(signal.SIGINT) == 0
    assert "stopped: 4 batches, 0 models, 0 decode errors, 0 queue drops" in svc.stdout
