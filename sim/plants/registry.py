"""Every simulated plant by name: the benchmark plants and the flight-stack ones, as :class:`PlantSpec` factories."""

from __future__ import annotations

from collections.abc import Callable

from servoid.sim.plants.flight import PLANT_SPECS
from servoid.sim.plants.specs import BENCHMARK_PLANTS, PlantSpec

PLANTS: dict[str, Callable[..., PlantSpec]] = {**BENCHMARK_PLANTS, **PLANT_SPECS}


def plant(name: str) -> PlantSpec:
    """The plant registered under ``name`` (see :data:`PLANTS`).

    Raises
    ------
    KeyError — unknown name (the message lists the known ones).
    """
    try:
        return PLANTS[name]()
    except KeyError:
        raise KeyError(f"unknown plant {name!r}; choose from {', '.join(sorted(PLANTS))}") from None
