"""``servoid serve --workers 2``: a zenoh router hub and two ``--shard k/2`` child processes on
127.0.0.1, fed and queried through the hub's endpoint as one service; a clean stop on SIGTERM."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from servoid.core.wire import shard_of
from servoid.sim import plant, simulate_closed_loop
from service_helpers import (TIMEOUT_S, ServeProcess, alive, children_of, get_models, publish, to_batches, wait_for,
                             zenoh_threads)

pytestmark = pytest.mark.bus

VEHICLES = ("v000", "v001", "v002", "v003")  # two per shard
SHARDS = 2
SECONDS, RATE_HZ, BATCH = 12.0, 200.0, 100  # 12 s of the servo at 200 Hz, 24 batches per vehicle
SERVICE_ID = "wk"


@pytest.fixture
def workers(tmp_path):
    """``servoid serve --workers 2 …`` until its own ready line; the hub and its shards are stopped at the end
    (a killed hub would leave its shards behind: they run in sessions of their own)."""
    started: list[tuple[ServeProcess, set[int]]] = []

    def start(args: list[str]) -> tuple[ServeProcess, set[int]]:
        proc = ServeProcess(tmp_path, ["--workers", str(SHARDS), *args], "workers")
        shards: set[int] = set()
        started.append((proc, shards))

        def ready():
            if proc.proc.poll() is not None:
                raise AssertionError(f"serve --workers exited with {proc.proc.returncode}: {proc.stderr}")
            shards.update(children_of(proc.proc.pid))
            return any(line.startswith("servoid serve: ready") for line in proc.stdout.splitlines())

        wait_for(ready, what="the hub's ready line")
        shards.update(children_of(proc.proc.pid))
        return proc, shards

    yield start
    for proc, shards in started:
        if proc.proc.poll() is None:
            shards.update(children_of(proc.proc.pid))
            proc.proc.send_signal(signal.SIGTERM)
            try:
                proc.proc.wait(timeout=TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
        for pid in shards:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


def servo_batches(vehicle: str, seed: int):
    data = simulate_closed_loop(plant("servo"), int(SECONDS * RATE_HZ), np.random.default_rng(seed)).signals
    assert data.ts == pytest.approx(1 / RATE_HZ)
    return to_batches(data, vehicle, "roll", BATCH)


def test_workers_shard_the_fleet_behind_one_hub_and_stop_cleanly(workers, client, tmp_path):
    state = tmp_path / "state"
    hub, shard_pids = workers(["--id", SERVICE_ID, "--window-s", "10", "--update-s", "2", "--state-dir", str(state)])
    out = hub.stdout
    assert f"servoid serve: hub: zenoh router listening on {hub.endpoint} for drivers and clients" in out
    assert "(multicast scouting off, zenoh on its own threads (a router))" in out
    assert "servoid serve: ready (service id wk: 2 shards, wk-0, wk-1)" in out.splitlines()
    assert len(shard_pids) == SHARDS, shard_pids
    for k in range(SHARDS):
        assert f"servoid serve [shard {k}/2]: ready (service id wk-{k})" in out
        assert f"servoid serve [shard {k}/2]: state: writing latest models to {state / f'shard-{k}'}" in out
        assert f"servoid serve [shard {k}/2]: zenoh client listening on nothing, connecting to tcp/127.0.0.1:" in out

    session = client(hub.endpoint)

    def tokens():
        replies = session.liveliness().get("servoid/@live/**", timeout=TIMEOUT_S)
        return {"servoid/@live/service/wk-0", "servoid/@live/service/wk-1"} <= {str(r.ok.key_expr) for r in replies
                                                                                if r.ok is not None}

    wait_for(tokens, what="both shards' liveliness tokens through the hub")
    # The hub forwards every batch on zenoh's own threads (one thread stalls a router under load), its shards run
    # zenoh on one, clients that nobody connects to (docs/resources.md, "Vehicle bundles" and "A peer that forwards"):
    # the threads' names, from /proc.
    assert {"acc-0", "net-0"} <= set(zenoh_threads(hub.proc.pid))
    for pid in shard_pids:
        names = zenoh_threads(pid)
        assert names and all(name.startswith("app-") for name in names), names

    streams = {v: servo_batches(v, seed) for seed, v in enumerate(VEHICLES)}
    shard = {v: shard_of(v, SHARDS) for v in VEHICLES}
    assert sorted(shard.values()) == [0, 0, 1, 1]
    # Interleaved as a fleet's drivers put them: both shards work at once.
    publish(session, [b for group in zip(*streams.values()) for b in group])

    def all_models():
        models = get_models(session, "servoid/**/model")
        if len(models) == len(VEHICLES) and all(m["window"]["end"] == pytest.approx(SECONDS) for m in models.values()):
            return models
        return None

    models = wait_for(all_models, what="the four models of 12 s through the hub")
    assert set(models) == {f"servoid/{v}/roll/model" for v in VEHICLES}
    for v in VEHICLES:
        obj = models[f"servoid/{v}/roll/model"]
        assert (obj["vehicle"], obj["actuator"], obj["service"]) == (v, "roll", f"wk-{shard[v]}")
    # Each model is answered once: by its own shard, not by both.
    replies = [str(r.ok.key_expr) for r in session.get("servoid/**/model", timeout=5.0) if r.ok is not None]
    assert sorted(replies) == sorted(models)

    # Each shard persists its own vehicles, in its own directory.
    for v in VEHICLES:
        mine, other = state / f"shard-{shard[v]}" / v, state / f"shard-{1 - shard[v]}" / v
        wait_for(lambda p=mine: (p / "roll.json").exists(), what=f"the state file of {v}")
        assert not other.exists()
    assert sorted(p.name for p in state.iterdir()) == ["shard-0", "shard-1"]  # nothing written by the hub itself

    hub.proc.send_signal(signal.SIGTERM)
    assert hub.proc.wait(timeout=30) == 0, hub.stderr
    lines = hub.stdout.splitlines()
    assert lines[-1] == "servoid serve: stopped: 2 shard(s)", lines[-5:]
    for k in range(SHARDS):
        stop = [line for line in lines if line.startswith(f"servoid serve [shard {k}/2]: stopped: ")]
        assert len(stop) == 1, lines
        # Only its own batches reached a shard: all of them, none of the other shard's.
        batches = int(re.search(r"stopped: (\d+) batches", stop[0]).group(1))
        assert batches == sum(len(streams[v]) for v in VEHICLES if shard[v] == k) == 48, stop[0]
        # A model every 2 s of each of its two vehicles; nothing lost or refused (a replay this fast may leave
        # the judge behind, which the line then says).
        assert re.search(r": stopped: 48 batches, 12 models, 0 decode errors, 0 queue drops"
                         r"(, \d+ of 2 streams' judgements more than a window behind \(the oldest \d+ updates\))?$",
                         stop[0]), stop[0]
    assert "Traceback" not in hub.stderr and "restart" not in hub.stdout
    assert not [pid for pid in shard_pids if alive(pid)]  # the hub waited for its shards


def test_shards_do_not_outlive_a_killed_hub(workers):
    hub, shard_pids = workers(["--id", "orphan"])
    assert len(shard_pids) == SHARDS
    hub.proc.kill()  # no SIGTERM to forward: the kernel tells the shards (PR_SET_PDEATHSIG)
    hub.proc.wait(timeout=TIMEOUT_S)
    try:
        wait_for(lambda: not [pid for pid in shard_pids if alive(pid)], what="the shards to stop after their hub died")
    except AssertionError:
        for pid in shard_pids:  # their stacks (faulthandler) go to the hub's stderr, which they share: in turn
            if alive(pid):
                os.kill(pid, signal.SIGUSR1)
                time.sleep(1.0)
        raise AssertionError(f"shards {[pid for pid in shard_pids if alive(pid)]} outlived their hub; their "
                             f"threads:\n{hub.stderr[-12000:]}") from None


def test_abbreviated_options_are_refused_not_passed_to_the_shards(tmp_path):
    # --workers rewrites its shards' options by their full names; an abbreviation would slip through.
    out = subprocess.run([sys.executable, "-m", "servoid.cli", "serve", "--worker", "2"], capture_output=True,
                         text=True, timeout=TIMEOUT_S, env={**os.environ, "CI": "1"})
    assert out.returncode == 2 and out.stdout == "" and len(out.stderr.splitlines()) == 1, out
    assert "unrecognized arguments: --worker 2" in out.stderr
