"""A passive dronecan node feeding a :class:`~servoid.drivers.can.decode.CanLinkDecoder`.

The live driver (a python-can bus through :mod:`servoid.edge.dronecan`) and the log replay (a
log file through :class:`~servoid.drivers.files.canlog.LogFrameDriver`) both decode with a dronecan
``Node`` (``node_id=None``: it never transmits) and this tap, so frame reassembly, CRC checks and
decoding are dronecan's own in both. Malformed traffic makes ``Node.spin`` raise; the tap counts it
by kind and carries on. Failures of the bus itself, and bugs in the tap, propagate.
"""

from __future__ import annotations

import can
import dronecan
from dronecan.driver.common import DriverError

from servoid.core.wire import SampleBatch

from servoid.drivers.can.decode import CanLinkDecoder, FrameCounters, bad_traffic_kind


class _HandlerFailure(Exception):
    """An exception in our own transfer handler (a bug), as opposed to bad traffic on the bus."""


class NodeTap:
    """Connects ``node``'s received message transfers to ``decoder`` and collects the batches.

    Sets the node driver's receive filter to the mapped data types (other types are never decoded)
    and counts received frames through the driver's IO hook.
    """

    def __init__(self, node: dronecan.node.Node, decoder: CanLinkDecoder):
        self.node = node
        self.decoder = decoder
        self._batches: list[SampleBatch] = []
        self._frames = 0
        self._standard = 0
        self._earlier = (0, 0, 0)  # error frames, bus errors, log errors of the nodes before this one
        self._hook(node)

    def _hook(self, node: dronecan.node.Node) -> None:
        node.add_handler(None, self._on_event)
        node.can_driver.set_filter_list(self.decoder.data_type_ids)
        node.can_driver.add_io_hook(self._on_frame)

    def attach(self, node: dronecan.node.Node) -> None:
        """Carry on with ``node`` (the bus reopened after a failure; the old node is closed by the
        caller). Counters continue from where the old node left them."""
        c = self.frame_counters()
        self._earlier = (c.error_frames, c.bus_errors, c.log_errors)
        self.node = node
        self._hook(node)

    def _on_frame(self, direction: str, frame) -> None:
        if direction != "rx":
            return
        self._frames += 1
        if not frame.extended:
            self._standard += 1
        elif not frame.data:
            self.decoder.on_bad("empty_frame")  # no tail byte; dronecan drops these silently

    def _on_event(self, event) -> None:
        try:
            transfer = event.transfer
            self._batches += self.decoder.on_transfer(transfer, int(round(transfer.ts_real * 1e6)))
        except Exception as exc:
            raise _HandlerFailure(f"CAN decoder failed on a transfer: {exc!r}") from exc

    def spin(self, timeout: float) -> int:
        """Handle traffic for ``timeout`` s (0: what is ready); returns the bad transfers counted."""
        try:
            self.node.spin(timeout)
        except _HandlerFailure as exc:
            raise exc.__cause__ from None
        except (DriverError, OSError, can.CanError):
            raise
        except Exception as exc:  # dronecan raises assorted errors on malformed transfers
            self.decoder.on_bad(bad_traffic_kind(exc))
            return 1
        return 0

    def take(self) -> list[SampleBatch]:
        """Batches emitted since the last call, followed by whatever the aligners decide now."""
        out, self._batches = self._batches, []
        return out + self.decoder.pull()

    def finish(self) -> list[SampleBatch]:
        """End of data: the remaining batches, without the reorder wait."""
        out, self._batches = self._batches, []
        return out + self.decoder.finish()

    def frame_counters(self) -> FrameCounters:
        stats = self.node.can_driver.stats() if hasattr(self.node.can_driver, "stats") else None
        errors, bus_errors, log_errors = self._earlier
        return FrameCounters(frames=self._frames,
                             error_frames=errors + getattr(stats, "frames_ignored", 0),
                             bus_errors=bus_errors + getattr(stats, "receive_errors", 0),
                             standard_frames=self._standard,
                             log_errors=log_errors + getattr(stats, "log_errors", 0))

    def status(self, vehicle: str) -> dict:
        return self.decoder.status(vehicle, self.frame_counters())
