"""DroneCAN servo buses: selectors resolved against the DSDL and per-actuator streams (:mod:`.decode`),
a dronecan node tapped for transfers (:mod:`.node`), and ``servoid drive can`` (:mod:`.driver`)."""
