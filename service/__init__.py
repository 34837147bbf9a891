"""servoid.service — the identification service: sample batches in from zenoh, models out, rerun recording.

What lives here: streaming identification without I/O (:mod:`.pipeline`), persisted models
(:mod:`.state`), ``servoid serve`` options and process (:mod:`.config`, :mod:`.app`), the service's
rerun recording (:mod:`.viz`) and ``servoid watch`` (:mod:`.watch`).

May import: :mod:`servoid.core` and :mod:`servoid.edge`; never drivers or sim. Importing the package
imports neither zenoh nor rerun.
"""
