"""Vehicle bundles through a real ``servoid serve`` on 127.0.0.1: one zenoh sample carrying a vehicle's batches
(a driver's ``--bundle``) gives the models its batches give one by one; a broken bundle or a batch in another
vehicle's bundle is a counted decode error; ``--keys`` and shards take a bundle's batches one by one."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zenoh

from servoid.core import Model, frequency_response_error
from servoid.core.wire import BUNDLE_ENCODING, bundle_key, encode_bundle
from servoid.sim import simulate_closed_loop
from service_helpers import TIMEOUT_S, get_models, publish, quiet, to_batches, wait_for

pytestmark = pytest.mark.bus

ROOT = Path(__file__).resolve().parents[2]
SERVO = quiet("servo")
#: Judged inline with searches never deferred: a window's model then depends on its samples alone.
DETERMINISTIC = ["--judge", "inline", "--searches-per-s", "1000"]


def servo_batches(vehicle: str, actuator: str, n: int, seed: int):
    return to_batches(simulate_closed_loop(SERVO, n, np.random.default_rng(seed)).signals, vehicle, actuator, 500)


def publish_bundles(session, vehicle: str, bodies: list[bytes]) -> None:
    pub = session.declare_publisher(bundle_key(vehicle), encoding=zenoh.Encoding(BUNDLE_ENCODING),
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    wait_for(lambda: pub.matching_status.matching, what=f"a subscriber on {bundle_key(vehicle)}")
    for body in bodies:
        pub.put(body)
    pub.undeclare()


def bundled(*streams) -> list[bytes]:
    """One bundle per tick: the tick's batch of every stream (as a driver's read of one vehicle gives them)."""
    return [encode_bundle(tick) for tick in zip(*streams)]


#: What differs between two services' models of the same window: whose and when.
IDENTITY = ("vehicle", "identified_at", "time")


def without(model: dict, fields) -> dict:
    return {k: v for k, v in model.items() if k not in fields}


def final_model(session, key: str, end: float) -> dict:
    def found():
        obj = get_models(session, key).get(key)
        return obj if obj is not None and obj["window"]["end"] == pytest.approx(end) else None
    return wait_for(found, what=f"the model of {key} ending at {end} s")


def test_a_bundled_vehicle_gets_the_models_its_batches_give_one_by_one_and_broken_bundles_are_counted(serve, client):
    svc = serve(["--window-s", "100", "--update-s", "25", *DETERMINISTIC])
    assert "servoid/<vehicle>/@all/samples" in svc.stdout
    session = client(svc.endpoint)
    statuses: dict[str, dict] = {}
    sub = session.declare_subscriber("servoid/*/*/status",
                                     lambda s: statuses.__setitem__(str(s.key_expr), json.loads(s.payload.to_string())))
    roll, pitch = servo_batches("uav1", "roll", 40_000, seed=1), servo_batches("uav1", "pitch", 40_000, seed=2)
    publish_bundles(session, "uav1", bundled(roll, pitch))
    # the same samples one batch per put, under another vehicle's name: the reference
    publish(session, [dataclasses.replace(b, vehicle="uav3") for b in roll + pitch])

    for actuator in ("roll", "pitch"):
        got = final_model(session, f"servoid/uav1/{actuator}/model", 200.0)
        ref = final_model(session, f"servoid/uav3/{actuator}/model", 200.0)
        assert got["status"] == "ok" and got["window"]["samples"] == 20_000
        assert without(got, IDENTITY) == without(ref, IDENTITY)  # poles, band, structure: every number
        assert frequency_response_error(Model.from_dict(got), SERVO.truth) < 0.25

    # a bundle that is not one, and one carrying a batch of another vehicle: each counted once, for uav1's streams
    session.put(bundle_key("uav1"), b"SVBN\x01\x00\x01\x00 not a batch")
    stray = to_batches(simulate_closed_loop(SERVO, 500, np.random.default_rng(9)).signals, "uav2", "yaw", 500)
    session.put(bundle_key("uav1"), encode_bundle(stray))
    for actuator in ("roll", "pitch"):
        status = wait_for(lambda a=actuator: (s := statuses.get(f"servoid/uav1/{a}/status")) and s["decode_errors"] == 2
                          and s, what=f"uav1/{actuator}'s status counting both broken bundles")
        assert (status["batches"], status["lost_batches"], status["queue_drops"]) == (80, 0, 0)
        assert statuses[f"servoid/uav3/{actuator}/status"]["decode_errors"] == 0
    sub.undeclare()
    assert "servoid/uav2/yaw/model" not in get_models(session)
    assert svc.stop(signal.SIGINT) == 0
    assert "stopped: 320 batches, 32 models, 2 decode errors, 0 queue drops" in svc.stdout


def test_keys_and_shards_take_the_batches_of_a_bundle_one_by_one(serve, client):
    """``--keys`` naming one actuator takes only its batches out of the vehicle's bundles; a shard takes the bundles
    of its own vehicles only (``uav2`` is shard 0 of 2, ``uav1`` shard 1)."""
    one = serve(["--window-s", "20", "--update-s", "20", "--keys", "servoid/uav1/roll/samples", *DETERMINISTIC])
    shard = serve(["--window-s", "20", "--update-s", "20", "--shard", "0/2", "--zenoh-mode", "peer",
                   "--connect", one.endpoint, *DETERMINISTIC])
    session = client(one.endpoint)
    roll, pitch = servo_batches("uav1", "roll", 8_000, seed=4), servo_batches("uav1", "pitch", 8_000, seed=5)
    yaw = servo_batches("uav2", "yaw", 8_000, seed=6)
    wait_for(lambda: len(list(session.liveliness().get("servoid/@live/service/**", timeout=TIMEOUT_S))) == 2,
             what="both services on the bus")
    publish_bundles(session, "uav1", bundled(roll, pitch))
    publish_bundles(session, "uav2", bundled(yaw))
    final_model(session, "servoid/uav1/roll/model", 40.0)
    final_model(session, "servoid/uav2/yaw/model", 40.0)
    assert one.stop(signal.SIGINT) == 0 and shard.stop(signal.SIGINT) == 0
    assert "stopped: 16 batches, 2 models, 0 decode errors" in one.stdout  # roll's; neither pitch's nor uav2's
    assert "stopped: 16 batches, 2 models, 0 decode errors" in shard.stdout  # uav2's yaw; no uav1 bundle


def test_a_bundled_replay_of_a_real_flight_gives_the_models_of_a_plain_one(serve, client, tmp_path):
    """``servoid replay --bundle`` of the PX4 flight: every batch arrives, the same models as without."""
    svc = serve(["--window-s", "20", "--update-s", "5", *DETERMINISTIC])
    flight = ROOT / "tests" / "data" / "flight" / "px4-auav-x21-flight.tlog"
    mapping = ROOT / "examples" / "px4-roll.toml"
    models = {}
    for vehicle, extra in (("plain", []), ("bundled", ["--bundle"])):
        renamed = tmp_path / f"{vehicle}.toml"
        renamed.write_text(mapping.read_text().replace('vehicle = "auav1"', f'vehicle = "{vehicle}"'))
        run = subprocess.run([sys.executable, "-m", "servoid.cli", "replay", str(flight), "--mapping", str(renamed),
                              "--as-fast-as-possible", "--zenoh-connect", svc.endpoint, *extra],
                             capture_output=True, text=True, timeout=TIMEOUT_S)
        assert run.returncode == 0, run.stderr
        assert ("in servoid/bundled/@all/samples" in run.stdout) == bool(extra)
    session = client(svc.endpoint)
    for vehicle in ("plain", "bundled"):
        key = f"servoid/{vehicle}/roll/model"
        models[vehicle] = wait_for(lambda k=key: (m := get_models(session, k).get(k)) and m["window"]["end"] > 60 and m,
                                   what=f"{key} at the flight's end")
    assert svc.stop(signal.SIGINT) == 0
    assert "stopped: 1324 batches" in svc.stdout and "0 decode errors, 0 queue drops" in svc.stdout
    assert without(models["plain"], IDENTITY) == without(models["bundled"], IDENTITY)
