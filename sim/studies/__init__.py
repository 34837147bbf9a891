"""The paper's experiments: the computation (:mod:`.paper`), its figures (:mod:`.figures`, matplotlib)
and its rerun recording (:mod:`.recording`)."""
