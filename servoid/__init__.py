"""servoid: closed-loop identification of UAV actuator dynamics.

This package is the top floor: the ``servoid`` command (:mod:`.cli`) and the commands that span the
house (``identify``, ``demo``, ``paper``). It may import every floor below (core, edge, sim, drivers,
service); nothing imports it. The floors are ``servoid.core``, ``servoid.edge``, ``servoid.sim``,
``servoid.drivers`` and ``servoid.service`` (docs/architecture.md).
"""
