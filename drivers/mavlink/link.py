"""One MAVLink link → every mapped actuator's sample batches and each vehicle's link status (no I/O).

The live driver, tlog replay and offline identification all run their messages through a
:class:`LinkDecoder`, so the same traffic gives the same batches whichever way it arrives. Time is
whatever clock the caller receives on — host UNIX µs live, the record stamps of a tlog — and is
passed in with every call, which is what lets a replay reproduce a live run.

Link health per vehicle: a ``HEARTBEAT`` from the vehicle (any component of a mapped
``system_id``, or any non-GCS sender when the vehicle's actuators name no system) keeps the link up;
none for more than ``heartbeat_timeout_s`` is a link loss, which ends every segment of that vehicle
(:meth:`~servoid.drivers.mavlink.decode.ActuatorStream.gap`) so the data after the return starts a new one.

Counters: ``bad_packets`` counts undecodable data by kind (:func:`~servoid.edge.mavlink_frames.bad_data_kind`);
frames that decode but fail the signing policy (unsigned, wrong key, replayed) are
``rejected_signatures`` instead; frames of message ids the dialect does not know (their CRC cannot
be checked, so random bytes produce them too) are ``unknown_messages``. ``messages`` counts the
rest: checked frames of known messages.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from servoid.core.wire import LinkStatus, SampleBatch
from servoid.edge.mavlink import mavlink
from servoid.edge.mavlink_frames import DatagramParse, bad_data_kind

from servoid.drivers.mavlink.decode import ActuatorStream

#: Link loss: no HEARTBEAT from the vehicle for longer than this [s].
HEARTBEAT_TIMEOUT_S = 3.0


@dataclass(slots=True)
class VehicleLink:
    """Heartbeat watchdog of one vehicle; ``system_ids`` empty = any sender that is not a GCS."""

    vehicle: str
    system_ids: frozenset[int]
    timeout_us: int
    last_heartbeat_us: int | None = None
    up: bool = False
    heartbeats: int = 0
    losses: int = 0

    def is_from_vehicle(self, msg) -> bool:
        if self.system_ids:
            return msg.get_srcSystem() in self.system_ids
        return getattr(msg, "type", None) != mavlink.MAV_TYPE_GCS

    def heartbeat(self, rx_us: int) -> None:
        self.heartbeats += 1
        self.up = True
        self.last_heartbeat_us = rx_us if self.last_heartbeat_us is None else max(self.last_heartbeat_us, rx_us)

    def lost(self, now_us: int) -> bool:
        """True exactly once per loss: the link was up and the last heartbeat is too old."""
        if not self.up or now_us - self.last_heartbeat_us <= self.timeout_us:
            return False
        self.up = False
        self.losses += 1
        return True

    def age_s(self, now_us: int) -> float | None:
        return None if self.last_heartbeat_us is None else max(0.0, (now_us - self.last_heartbeat_us) / 1e6)


@dataclass(slots=True)
class LinkCounters:
    """Connection-wide counters (a link's traffic cannot be attributed to a vehicle before decoding)."""

    messages: int = 0
    bad_packets: dict[str, int] = field(default_factory=dict)
    rejected_signatures: int = 0
    unknown_messages: int = 0


class LinkDecoder:
    """Actuator streams of one connection, their vehicles' watchdogs and the link counters.

    Parameters
    ----------
    streams : one :class:`~servoid.drivers.mavlink.decode.ActuatorStream` per mapped actuator
    heartbeat_timeout_s : link loss after this long without a vehicle HEARTBEAT
    """

    def __init__(self, streams: list[ActuatorStream], *, heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S):
        self.streams = list(streams)
        self.counters = LinkCounters()
        self.vehicles: dict[str, VehicleLink] = {}
        for s in self.streams:
            link = self.vehicles.setdefault(s.mapping.vehicle, VehicleLink(
                s.mapping.vehicle, frozenset(), int(round(heartbeat_timeout_s * 1e6))))
            if s.mapping.system_id is not None:
                link.system_ids = link.system_ids | {s.mapping.system_id}
        self._by_type: dict[str, list[ActuatorStream]] = {}
        for s in self.streams:
            for msg_type in {ch.msg_type for ch in s.channels}:
                self._by_type.setdefault(msg_type, []).append(s)

    # --- input ----------------------------------------------------------------------------------
    def on_parsed(self, parsed: DatagramParse, rx_us: int) -> list[SampleBatch]:
        """What one datagram (or tlog record, or stream read) held, received at ``rx_us``."""
        for kind in parsed.bad:
            self.on_bad(kind)
        out: list[SampleBatch] = []
        for msg in parsed.messages:
            out += self.on_message(msg, rx_us)
        return out

    def on_message(self, msg, rx_us: int) -> list[SampleBatch]:
        """One decoded message; ``BAD_DATA`` is counted, anything else fed to the streams that map it."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.on_bad(bad_data_kind(getattr(msg, "reason", "")))
            return []
        if mtype.startswith("UNKNOWN_"):
            self.counters.unknown_messages += 1
            return []
        self.counters.messages += 1
        if mtype == "HEARTBEAT":
            for link in self.vehicles.values():
                if link.is_from_vehicle(msg):
                    link.heartbeat(rx_us)
        out: list[SampleBatch] = []
        for s in self._by_type.get(mtype, ()):
            out += s.feed(msg, rx_us)
        return out

    def on_bad(self, kind: str) -> None:
        if kind == "bad_signature":
            self.counters.rejected_signatures += 1
        else:
            self.counters.bad_packets[kind] = self.counters.bad_packets.get(kind, 0) + 1

    # --- output ---------------------------------------------------------------------------------
    def tick(self, now_us: int) -> list[SampleBatch]:
        """Periodic work at ``now_us``: link-loss checks (a loss ends the vehicle's segments), then pull."""
        out: list[SampleBatch] = []
        for link in self.vehicles.values():
            if link.lost(now_us):
                for s in self.streams:
                    if s.mapping.vehicle == link.vehicle:
                        out += s.gap()
        for s in self.streams:
            out += s.pull()
        return out

    def finish(self) -> list[SampleBatch]:
        """End of data: every grid point that can still be decided, without the reorder wait."""
        out: list[SampleBatch] = []
        for s in self.streams:
            out += s.pull(final=True)
        return out

    def status(self, vehicle: str, now_us: int) -> LinkStatus:
        """Link status of ``vehicle`` at ``now_us`` (see the module docstring for the counters)."""
        link = self.vehicles[vehicle]
        streams = [s for s in self.streams if s.mapping.vehicle == vehicle]
        age = link.age_s(now_us)
        return LinkStatus(
            vehicle, "mavlink", self.counters.messages, dict(self.counters.bad_packets),
            self.counters.rejected_signatures, {s.mapping.name: s.status() for s in streams},
            sum(s.output.resampled for s in streams),
            {"unknown_messages": self.counters.unknown_messages, "link_up": link.up,
             "last_heartbeat_age_s": None if age is None else round(age, 3), "heartbeats": link.heartbeats,
             "link_losses": link.losses})
