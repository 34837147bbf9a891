"""``servoid serve`` under overload: a one-batch queue and a burst published as fast as zenoh takes it.

Only facts a loaded machine cannot break are asserted: some batches are dropped (counted), every
published batch is either processed or counted as a drop, each detected drop is a lost batch that
starts a new segment, the service keeps answering ``get`` and stops cleanly on SIGINT.
"""

from __future__ import annotations

import json
import signal

import numpy as np
import pytest

from servoid.sim import plant, simulate_closed_loop
from service_helpers import get_models, publish, to_batches, wait_for

pytestmark = pytest.mark.bus

N_BATCHES, BATCH = 3000, 10


def test_burst_into_a_tiny_queue_counts_drops_and_keeps_serving(serve, client):
    svc = serve(["--queue", "1", "--window-s", "5", "--update-s", "2.5", "--id", "svc-overload"])
    session = client(svc.endpoint)
    statuses: dict[str, dict] = {}
    sub = session.declare_subscriber("servoid/*/*/status",
                                     lambda s: statuses.__setitem__(str(s.key_expr), json.loads(s.payload.to_string())))
    data = simulate_closed_loop(plant("servo"), N_BATCHES * BATCH + 1, np.random.default_rng(7)).signals
    batches = to_batches(data, "uav1", "roll", BATCH)
    burst, tail = batches[:N_BATCHES], batches[N_BATCHES:]
    assert len(tail) == 1
    publish(session, burst)

    def settled():
        s = statuses.get("servoid/uav1/roll/status")
        return s if s is not None and s["batches"] + s["queue_drops"] == N_BATCHES else None

    status = wait_for(settled, what="a status accounting for every batch of the burst")
    assert status["queue_drops"] > 0 and status["batches"] > 0 and status["decode_errors"] == 0

    # One more batch after the burst: any drop at the end of the burst becomes a detected seq gap.
    publish(session, tail)
    status = wait_for(lambda: (s := statuses.get("servoid/uav1/roll/status")) and s["batches"] + s["queue_drops"]
                      == N_BATCHES + 1 and s, what="the status after the tail batch")
    drops = status["queue_drops"]
    assert status["batches"] + drops == N_BATCHES + 1 and status["samples"] == BATCH * (status["batches"] - 1) + 1
    assert status["lost_batches"] == drops > 0            # the first batch always fits the empty queue
    assert 1 <= status["seq_gaps"] <= drops
    assert status["segments"] == status["seq_gaps"] + 1   # no correlation across a dropped batch
    assert status["stale_batches"] == status["bad_batches"] == 0
    sub.undeclare()

    # Still alive and answering queries (a model exists once some window filled, else an empty reply).
    assert svc.proc.poll() is None
    models = get_models(session, "servoid/**")
    assert set(models) <= {"servoid/uav1/roll/model", "servoid/uav1/roll/status"}
    assert svc.stop(signal.SIGINT) == 0
    assert f"{drops} queue drops" in svc.stdout
