"""Network emulators on 127.0.0.1: a MAVLink flight stack over UDP (:mod:`.mavlink`, which can also write
its flight as an ArduPilot DataFlash log, :mod:`.dataflash`), a socketcand CAN hub (:mod:`.can_hub`) and
a DroneCAN servo with its flight controller (:mod:`.can_servo`). Built on :mod:`servoid.sim.plants`."""
