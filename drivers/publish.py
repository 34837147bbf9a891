"""Publishing sample batches and link health on zenoh (the driver side of the bus contract).

Sample publishers use congestion control ``BLOCK`` (zenoh's default ``DROP`` would lose batches
silently); every batch carries the versioned encoding and its sequence number as attachment, so
a subscriber can detect loss. A liveliness token ``servoid/@live/driver/<id>`` marks the driver.

With ``bundle`` (a driver's ``--bundle``) the batches of one read go out as one sample per vehicle on
``servoid/<vehicle>/@all/samples`` (:func:`servoid.core.wire.encode_bundle`): one put instead of one per actuator, for
the driver, the router and the service alike (docs/resources.md, "Vehicle bundles"). Only ``servoid serve`` reads
bundles; a subscriber of ``servoid/*/*/samples`` sees none of them.

Link status goes out on ``BLOCK`` publishers of the same priority as the samples, so a status put
after a batch is delivered after it: the final status of a run (``"final": true``) tells a
subscriber that every batch it counts has been sent.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable

import zenoh

from servoid.core.wire import (BUNDLE_ENCODING, ENCODING, LinkStatus, SampleBatch, bundle_key, encode_bundle,
                               liveliness_key, link_status_key, samples_key)
from servoid.edge.bus import endpoints
from servoid.drivers.mapping import ActuatorMapping


class BusPublisher:
    """Owns one publisher per stream key, the liveliness token and link-status puts."""

    def __init__(self, session: zenoh.Session, driver_id: str, *, bundle: bool = False):
        self._session = session
        self.bundle = bundle
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._token = session.liveliness().declare_token(liveliness_key("driver", driver_id))
        self.batches = 0
        self.samples = 0

    def publish(self, batch: SampleBatch) -> None:
        """Put one batch on its stream's key (or, bundling, as a bundle of one)."""
        self.publish_all((batch,))

    def publish_all(self, batches) -> None:
        """Put ``batches`` in their order: each on its stream's key, or bundling, one bundle per vehicle (the
        vehicles in the order they first appear; a stream's batches stay in order inside its bundle)."""
        batches = list(batches)
        if not self.bundle:
            for batch in batches:
                self._sample_publisher(samples_key(batch.vehicle, batch.actuator), ENCODING).put(
                    batch.encode(), attachment=f"seq={batch.seq}".encode())
        else:
            by_vehicle: dict[str, list[SampleBatch]] = {}
            for batch in batches:
                by_vehicle.setdefault(batch.vehicle, []).append(batch)
            for vehicle, group in by_vehicle.items():
                self._sample_publisher(bundle_key(vehicle), BUNDLE_ENCODING).put(encode_bundle(group))
        self.batches += len(batches)
        self.samples += sum(len(b) for b in batches)

    def _sample_publisher(self, key: str, encoding: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._session.declare_publisher(key, encoding=zenoh.Encoding(encoding),
                                                  congestion_control=zenoh.CongestionControl.BLOCK,
                                                  priority=zenoh.Priority.DATA_HIGH)
            self._publishers[key] = pub
        return pub

    def publish_link_status(self, status: LinkStatus, **extra) -> None:
        """Put ``servoid/<vehicle>/link/status``: the status JSON with the UNIX ``time`` (and ``extra`` fields)."""
        key = link_status_key(status.vehicle)
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._session.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_JSON,
                                                  congestion_control=zenoh.CongestionControl.BLOCK,
                                                  priority=zenoh.Priority.DATA_HIGH)
            self._publishers[key] = pub
        pub.put(status.to_json(time=time.time(), **extra))

    def close(self) -> None:
        for pub in self._publishers.values():
            pub.undeclare()
        self._publishers.clear()
        self._token.undeclare()


def describe_publishing(prog: str, actuators: Iterable[ActuatorMapping], zconf: zenoh.Config,
                        driver_id: str, *, bundle: bool = False) -> list[str]:
    """Start-up lines of a driver: what is published where (one line per key, then the session)."""
    actuators = list(actuators)
    lines = []
    for m in actuators:
        sel = " | ".join(f"{role} {', '.join(x.text for x in getattr(m, role))}" for role in ("r", "u", "y"))
        where = f"{samples_key(m.vehicle, m.name)}" + (f" in {bundle_key(m.vehicle)}" if bundle else "")
        lines.append(f"{prog}: publishing {where} at {m.rate_hz:g} Hz ({sel})")
    for v in sorted({m.vehicle for m in actuators}):
        lines.append(f"{prog}: publishing {link_status_key(v)} every 1 s")
    mode = json.loads(zconf.get_json("mode"))
    connect, listen = endpoints(zconf, "connect"), endpoints(zconf, "listen")
    where = ", ".join([f"connect {e}" for e in connect] + [f"listen {e}" for e in listen]) or "no endpoints"
    lines.append(f"{prog}: zenoh {mode} ({where}), liveliness {liveliness_key('driver', driver_id)}")
    return lines


def add_publish_arguments(parser) -> None:
    """``--bundle``: the drivers' one option about how batches go out (module docstring)."""
    parser.add_argument("--bundle", action="store_true",
                        help="put each vehicle's batches of a read as one sample on servoid/<vehicle>/@all/samples "
                             "(fewer puts for a fleet; only servoid serve reads them)")
