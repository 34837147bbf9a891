"""Publishing sample batches and link health on zenoh (the driver side of the bus contract).

Sample publishers use congestion control ``BLOCK`` (zenoh's default ``DROP`` would lose batches
silently); every batch carries the versioned encoding and its sequence number as attachment, so
a subscriber can detect loss. A liveliness token ``servoid/@live/driver/<id>`` marks the driver.

Link status goes out on ``BLOCK`` publishers of the same priority as the samples, so a status put
after a batch is delivered after it: the final status of a run (``"final": true``) tells a
subscriber that every batch it counts has been sent.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable

import zenoh

from servoid.core.wire import ENCODING, LinkStatus, SampleBatch, liveliness_key, link_status_key, samples_key
from servoid.edge.bus import endpoints
from servoid.drivers.mapping import ActuatorMapping


class BusPublisher:
    """Owns one publisher per stream key, the liveliness token and link-status puts."""

    def __init__(self, session: zenoh.Session, driver_id: str):
        self._session = session
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._token = session.liveliness().declare_token(liveliness_key("driver", driver_id))
        self.batches = 0
        self.samples = 0

    def publish(self, batch: SampleBatch) -> None:
        key = samples_key(batch.vehicle, batch.actuator)
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._session.declare_publisher(key, encoding=zenoh.Encoding(ENCODING),
                                                  congestion_control=zenoh.CongestionControl.BLOCK,
                                                  priority=zenoh.Priority.DATA_HIGH)
            self._publishers[key] = pub
        pub.put(batch.encode(), attachment=f"seq={batch.seq}".encode())
        self.batches += 1
        self.samples += len(batch)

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
                        driver_id: str) -> list[str]:
    """Start-up lines of a driver: what is published where (one line per key, then the session)."""
    actuators = list(actuators)
    lines = []
    for m in actuators:
        sel = " | ".join(f"{role} {', '.join(x.text for x in getattr(m, role))}" for role in ("r", "u", "y"))
        lines.append(f"{prog}: publishing {samples_key(m.vehicle, m.name)} at {m.rate_hz:g} Hz ({sel})")
    for v in sorted({m.vehicle for m in actuators}):
        lines.append(f"{prog}: publishing {link_status_key(v)} every 1 s")
    mode = json.loads(zconf.get_json("mode"))
    connect, listen = endpoints(zconf, "connect"), endpoints(zconf, "listen")
    where = ", ".join([f"connect {e}" for e in connect] + [f"listen {e}" for e in listen]) or "no endpoints"
    lines.append(f"{prog}: zenoh {mode} ({where}), liveliness {liveliness_key('driver', driver_id)}")
    return lines
