"""servoid.drivers — telemetry in, uniform sample streams out on zenoh.

What lives here: the mapping files (:mod:`.mapping`), what every protocol's stream does the same
way (:mod:`.stream`: aligner, batch numbering, segments, link-status counters), publishing on the
bus (:mod:`.publish`); one package per protocol, :mod:`.mavlink` and :mod:`.can` (decoders without
I/O, then the live ``servoid drive`` commands); :mod:`.files` for the logs users bring (tlog, CAN
logs) and ``servoid replay``.

May import: :mod:`servoid.core` and :mod:`servoid.edge`; never :mod:`servoid.service` or
:mod:`servoid.sim` (drivers and the service meet only on the bus contract, :mod:`servoid.core.wire`).
Inside: protocol decoders do not import :mod:`.files`; the commands (``driver.py``, ``replay.py``)
are imported by nothing but the CLI.
"""
