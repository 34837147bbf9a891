"""servoid.sim — what servoid's tests and studies run against.

What lives here: plant models and closed loops (:mod:`.plants`), network emulators speaking the
protocols users fly with (:mod:`.emulators`), the paper's experiments (:mod:`.studies`) and
``servoid sim dataset`` (:mod:`.dataset`).

May import: :mod:`servoid.core` and :mod:`servoid.edge`; never drivers or service (the emulators are
the other end of the wire, tested against the real drivers through the network).
"""

from servoid.sim.plants.closed_loop import ClosedLoopData, simulate_closed_loop
from servoid.sim.plants.flight import FLIGHT_PLANTS, ExcitationSpec, FlightPlant, flight_plant
from servoid.sim.plants.registry import PLANTS, plant
from servoid.sim.plants.specs import Controller, PlantSpec

__all__ = ["ClosedLoopData", "Controller", "ExcitationSpec", "FLIGHT_PLANTS", "FlightPlant", "PLANTS", "PlantSpec",
           "flight_plant", "plant", "simulate_closed_loop"]
