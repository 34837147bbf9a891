"""Fault injection across processes: ``servoid serve`` SIGKILLed and restarted on the same endpoint while a
driver-like publisher keeps putting batches through one zenoh client session connected to it.

The client session reconnects by itself (zenoh client mode retries its endpoints), the restarted service
serves its persisted model at once, identification resumes and no model is published twice as new.
"""

from __future__ import annotations

import json
import signal
import threading

import numpy as np
import pytest
import zenoh
from service_helpers import TIMEOUT_S, get_models, wait_for
from servoid.core.wire import ENCODING, SampleBatch, samples_key
from servoid.sim import plant, simulate_closed_loop

pytestmark = pytest.mark.bus

KEY = "servoid/uav1/roll/model"
BATCH = 500  # samples: 2.5 s of vehicle time at 200 Hz


class Publisher(threading.Thread):
    """Puts consecutive batches (seq 0, 1, 2, …; continuous vehicle time) while ``go`` is set, until stopped."""

    def __init__(self, session: zenoh.Session):
        super().__init__(daemon=True)
        data = simulate_closed_loop(plant("servo"), 40 * BATCH, np.random.default_rng(7)).signals
        self.data, self.ts_us = data, round(data.ts * 1e6)
        self.pub = session.declare_publisher(samples_key("uav1", "roll"), encoding=zenoh.Encoding(ENCODING),
                                             congestion_control=zenoh.CongestionControl.BLOCK)
        self.go, self.stop = threading.Event(), threading.Event()
        self.go.set()
        self.seq = 0
        self.error: BaseException | None = None

    def batch(self, k: int) -> SampleBatch:
        i = (k % 40) * BATCH
        t = self.ts_us * (k * BATCH + np.arange(BATCH, dtype=np.int64))
        d = self.data
        return SampleBatch.of("uav1", "roll", 0, k, 1.0 / d.ts, t, d.r[i:i + BATCH], d.u[i:i + BATCH], d.y[i:i + BATCH])

    def run(self) -> None:
        try:
            while not self.stop.is_set():
                if not self.go.wait(0.05):
                    continue
                b = self.batch(self.seq)
                self.pub.put(b.encode(), attachment=f"seq={b.seq}".encode())
                self.seq += 1
                self.stop.wait(0.005)  # ~500x real time: a model every ~50 ms of host time
        except BaseException as exc:  # noqa: BLE001 -- reported by the test
            self.error = exc


def test_service_killed_and_restarted_mid_stream(serve, client, tmp_path):
    state = str(tmp_path / "state")
    args = ["--window-s", "50", "--update-s", "25", "--state-dir", state]
    first = serve(args + ["--id", "first"], name="first")
    session = client(first.endpoint)  # the one session of the whole run: publisher and reader
    models: list[dict] = []
    statuses: list[dict] = []
    session.declare_subscriber("servoid/uav1/roll/model", lambda s: models.append(json.loads(s.payload.to_string())))
    session.declare_subscriber("servoid/uav1/roll/status",
                               lambda s: statuses.append(json.loads(s.payload.to_string())))
    publisher = Publisher(session)
    wait_for(lambda: publisher.pub.matching_status.matching, what="the service's subscriber")
    publisher.start()
    try:
        wait_for(lambda: len([m for m in models if m["service"] == "first"]) >= 3, what="models of the first service")
        first.proc.send_signal(signal.SIGKILL)
        first.proc.wait(timeout=TIMEOUT_S)
        seen_before = {m["window"]["end"] for m in models}
        n_models_before = len(models)

        # the publisher keeps putting into the void, then pauses while the service comes back
        down_from = publisher.seq
        wait_for(lambda: publisher.seq >= down_from + 20, what="batches put while the service is down")
        publisher.go.clear()

        # same endpoint (the helper adds its own free port; --listen is repeatable), same state dir
        second = serve(args + ["--id", "second", "--listen", first.endpoint], name="second")
        assert "1 restored" in second.stdout
        restored = get_models(client(second.endpoint))[KEY]  # at once, from a fresh session
        assert restored["service"] == "first" and restored["window"]["end"] in seen_before
        assert len(models) == n_models_before  # the restored model is served on get, not re-published

        # the old session reconnects by itself and its subscribers are declared again
        wait_for(lambda: publisher.pub.matching_status.matching, what="the publisher to see the new service")
        resumed_from = publisher.seq
        publisher.go.set()
        wait_for(lambda: len([m for m in models if m["service"] == "second"]) >= 3,
                 what="models of the restarted service on the reconnected session")
        publisher.stop.set()
        publisher.join(timeout=TIMEOUT_S)
        assert publisher.error is None
        wait_for(lambda: get_models(session).get(KEY, {}).get("service") == "second",
                 what="get through the reconnected session")
        assert second.stop(signal.SIGTERM) == 0
    finally:
        publisher.stop.set()
        publisher.go.set()
        publisher.join(timeout=TIMEOUT_S)

    ends = [m["window"]["end"] for m in models]
    assert ends == sorted(ends), "model windows went back in time"
    for before, after in zip(models, models[1:]):  # a window comes again only with the verdict it was awaiting
        if after["window"]["end"] == before["window"]["end"]:
            assert "judging_block" in before["info"], "a model window was published twice as new"
    after = [m for m in models if m["service"] == "second"]
    assert min(m["window"]["end"] for m in after) > max(seen_before)
    # the second service's first window starts where the resumed batches do (nothing older came in again)
    assert after[0]["window"]["start"] >= resumed_from * BATCH * 0.005 - 1e-9
    last = [s for s in statuses if s["service"] == "second"][-1]
    assert last["stale_batches"] == 0 and last["restarts"] == 0 and last["bad_batches"] == 0
    assert last["lost_batches"] == 0 and last["seq_gaps"] == 0  # every batch put after the pause arrived
