"""Recorded logs: MAVLink tlogs (:mod:`.tlog`), CAN logs (:mod:`.canlog`), either as identifier
input (:mod:`.offline`), tlog records onto the bus (:mod:`.playback`) and ``servoid replay`` (:mod:`.replay`).
Built on the protocol packages' decoders, so a log gives the batches the live run gave."""
