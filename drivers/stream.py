"""What every protocol's actuator stream does the same way, whatever carries the values.

A protocol decoder (MAVLink, DroneCAN) turns its messages into time-stamped values per mapped
channel; an :class:`AlignedOutput` puts them on the actuator's uniform grid (the aligner), numbers
the batches (``seq``), follows the segment ids across gaps and resets, and reports the counters of
the link status. Offline use gathers the batches back into identifier input
(:func:`signals_from_batches`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from servoid.core.align import Aligner, AlignerConfig
from servoid.core.errors import DataShapeError
from servoid.core.signals import Signals
from servoid.core.wire import ActuatorLinkStatus, SampleBatch
from servoid.drivers.mapping import ActuatorMapping


class AlignedOutput:
    """The aligner of one mapped actuator and the batches it emits.

    Channels are numbered in the mapping's order (``r`` selectors, then ``u``, then ``y``), which is
    the row layout of the batches.
    """

    def __init__(self, mapping: ActuatorMapping):
        roles = ["r"] * len(mapping.r) + ["u"] * len(mapping.u) + ["y"] * len(mapping.y)
        config = AlignerConfig(len(roles), mapping.rate_hz, max_gap_s=mapping.max_gap_s,
                               latency_s=mapping.latency_s, hold=tuple(role in mapping.hold for role in roles))
        self.mapping = mapping
        self.aligner = Aligner(config)
        self.seq = 0  # batches emitted so far: the next batch's number
        self.last_segment: int | None = None
        self.samples = 0

    def push(self, channel: int, t_us: Sequence[int], values) -> None:
        self.aligner.push(channel, t_us, values)

    def pull(self, *, final: bool = False) -> list[SampleBatch]:
        """Batches of the grid points decided now (``final``: end of data, no reorder wait)."""
        return self._batches(self.aligner.pull(final=final))

    def reset(self) -> list[SampleBatch]:
        """Emit what is decidable; the next samples start a new segment."""
        return self._batches(self.aligner.reset())

    @property
    def segment_gaps(self) -> int:
        """Segment changes so far: gaps in the data plus resets (reboots, link losses, re-anchored clocks)."""
        return self.aligner.counters.gaps + self.aligner.counters.resets

    @property
    def resampled(self) -> int:
        return self.aligner.counters.resampled

    def link_status(self, **counters: int) -> ActuatorLinkStatus:
        """This actuator's part of the link status; ``counters`` are the protocol's own."""
        c = self.aligner.counters
        return ActuatorLinkStatus(self.samples, self.seq, self.last_segment, self.segment_gaps, c.late,
                                  c.duplicates, c.non_finite, self.mapping.rate_hz, counters)

    def _batches(self, blocks) -> list[SampleBatch]:
        out = []
        for b in blocks:
            out.append(self.mapping.batch(b.segment_id, self.seq, b.t_us, b.values))
            self.seq += 1
            self.last_segment = b.segment_id
            self.samples += len(b.t_us)
        return out


def batches_to_arrays(batches: Sequence[SampleBatch]) -> dict[str, np.ndarray]:
    """Concatenate one stream's batches: ``t_us``, ``r``, ``u``, ``y``, ``segment``."""
    if not batches:
        return {}
    values = np.vstack([b.values for b in batches])
    n_r, n_u = batches[0].n_r, batches[0].n_u
    return {"t_us": np.concatenate([b.t_us for b in batches]), "r": values[:, :n_r],
            "u": values[:, n_r:n_r + n_u], "y": values[:, n_r + n_u:],
            "segment": np.concatenate([np.full(len(b), b.segment_id) for b in batches])}


def signals_from_batches(actuator: ActuatorMapping, batches: Sequence[SampleBatch], source: str,
                         counters: dict, error: type[DataShapeError] = DataShapeError) -> Signals:
    """One actuator's batches as identifier input (segment ids kept, so no pair spans a gap)."""
    arrays = batches_to_arrays(batches)
    if not arrays:
        raise error(f"{source}: no aligned samples for {actuator.vehicle}/{actuator.name} "
                    f"({counters.get('messages', 0)} messages read): check the selectors and max_gap_s")
    return Signals(r=arrays["r"], u=arrays["u"], y=arrays["y"], ts=1.0 / actuator.rate_hz,
                   segments=arrays["segment"])
