"""Network emulators on 127.0.0.1: a MAVLink flight stack over UDP (:mod:`.mavlink`), a socketcand CAN
hub (:mod:`.can_hub`) and a DroneCAN servo with its flight controller (:mod:`.can_servo`). Built on
:mod:`servoid.sim.plants`."""
