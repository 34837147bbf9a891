"""Recorded logs: MAVLink tlogs (:mod:`.tlog`), CAN logs (:mod:`.canlog`), PX4 ULogs (:mod:`.ulog`) and
ArduPilot DataFlash logs (:mod:`.dataflash`, both run by :mod:`.fieldlog`), as identifier input
(:mod:`.offline`), tlog records onto the bus (:mod:`.playback`) and ``servoid replay`` (:mod:`.replay`).
Built on the protocol packages' decoders and :mod:`servoid.drivers.stream`, so a log gives the batches
a live run would."""
