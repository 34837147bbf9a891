"""MAVLink telemetry: selectors resolved against the dialect and per-actuator streams (:mod:`.decode`),
one connection's vehicles, watchdogs and counters (:mod:`.link`), and ``servoid drive mavlink`` (:mod:`.driver`)."""
