"""The paper's Table 1 through the service's pipeline (``servoid paper table1 --through-service``): the speed
step restarts the stream, the mapping's ``template = "induction-motor"`` gives Rr and Lm with intervals,
next to the plain experiment on the same data (a short horizon and two times, to stay quick)."""

from __future__ import annotations

from servoid.sim.studies import paper
from servoid.table1_service import table1_through_service

CONFIG = paper.Table1Config(horizon=60, times=(10.0, 12.0))


def test_table1_through_the_service_covers_the_truth_and_matches_the_plain_experiment():
    service = table1_through_service(CONFIG)
    plain = paper.table1_experiment(CONFIG)
    assert service.status == ("ok", "ok") and plain.status == ("ok", "ok")
    assert service.samples_used == (20000, 40000)  # everything since the step: the window restarted there
    for i in range(2):
        (rr_lo, rr_hi), (lm_lo, lm_hi) = service.rr_interval[i], service.lm_interval[i]
        assert rr_lo < paper.MOTOR["Rr"] < rr_hi and lm_lo < paper.MOTOR["Lm"] < lm_hi
        assert rr_hi - rr_lo < 0.6 * paper.MOTOR["Rr"] and lm_hi - lm_lo < 0.02 * paper.MOTOR["Lm"]
        assert rr_lo < plain.rr[i] < rr_hi  # the plain experiment's Rr is inside the service's interval
        assert service.rr_error_pct[i] < 20 and plain.rr_error_pct[i] < 20
        assert service.lm_error_pct[i] < 2 and plain.lm_error_pct[i] < 2
