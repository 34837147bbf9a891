"""Per-actuator streaming identification: sample batches in, models and health out.

Pure: no bus, no viewer, no clock of its own — vehicle time comes from the samples, host time is
passed in as ``now``. :meth:`Pipeline.on_batch` and :meth:`Pipeline.status` are the interface.

Rules
-----
* **Blocks.** Vehicle time is cut into update blocks ``[k·U, (k+1)·U)`` with ``U = update_s``.
  When a block is complete (its last grid sample has arrived, or a later sample has), the stream
  is re-identified on the window that ends with that block, so windows do not depend on how the
  driver cut its batches.
* **Window.** Either sliding (the last ``⌈window_s / update_s⌉`` blocks, exactly — see
  :mod:`servoid.core.windows`) or exponential forgetting ``λ`` per sample. The sums are kept per
  sub-block (at least 20 per window) for the block resampling of the judgement and the band.
* **Identification** (:func:`servoid.core.trust.identify_window`): the data are judged, and the
  horizon and order chosen by held-out prediction over the window's blocks, on the first update
  and then every ``structure_every`` updates or when the last model was not ``ok``; in between the
  structure is reused (the model's ``structure.selection`` says ``reused``). The band comes from
  the same blocks at every update.
* **Segments.** No correlation pair spans missing data. A new segment starts when the driver's
  ``segment_id`` changes, when batches are lost (a ``seq`` jump), when the samples' clock jumps,
  at NaN rows (missing values), and after a clock reset (which also empties the window).
  Every cause is counted in the stream's status.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any, Literal

import numpy as np

from servoid.core.errors import DataShapeError, ServoIdError
from servoid.core.model import Model, Structure
from servoid.core.trust import DEFAULT_TRUST, IdentifyOptions, TrustConfig, identify_window
from servoid.core.wire import SampleBatch, StreamStatus

from servoid.core.windows import ForgettingWindow, LagWindow, SlidingWindow, Snapshot, sub_blocks

#: Samples whose spacing differs from ``1/rate_hz`` by more than this fraction of it are a gap.
GAP_TOLERANCE = 0.5


@dataclass(frozen=True, slots=True)
class PipelineConfig:
    """What to identify and how often.

    window_s : sliding window length [s of vehicle time], rounded up to whole update blocks;
        ``None`` with ``forgetting``.
    update_s : re-identification period [s of vehicle time] (the block length).
    forgetting : exponential forgetting factor λ per sample in (0, 1); replaces the window.
    identification : what to identify (order and horizon fixed or chosen from the data).
    overrides : ``((vehicle, actuator, IdentifyOptions), …)`` per-actuator identification options.
    structure_every : updates between two structure searches (module docstring).
    trust : how data are judged and models bounded.
    max_streams : streams kept at most (memory bound); batches of further streams are rejected.
    """

    window_s: float | None = 20.0
    update_s: float = 1.0
    forgetting: float | None = None
    identification: IdentifyOptions = field(default_factory=IdentifyOptions)
    overrides: tuple[tuple[str, str, IdentifyOptions], ...] = ()
    structure_every: int = 10
    trust: TrustConfig = DEFAULT_TRUST
    max_streams: int = 4096

    def __post_init__(self) -> None:
        if not (isinstance(self.update_s, (int, float)) and math.isfinite(self.update_s) and self.update_s > 0):
            raise DataShapeError(f"update_s must be a positive number of seconds, got {self.update_s!r}")
        if (self.window_s is None) == (self.forgetting is None):
            raise DataShapeError("choose exactly one of window_s (sliding window) and forgetting")
        if self.window_s is not None and not (math.isfinite(self.window_s) and self.window_s >= self.update_s):
            raise DataShapeError(f"window_s must be >= update_s ({self.update_s} s), got {self.window_s!r}")
        if self.forgetting is not None and not 0 < self.forgetting < 1:
            raise DataShapeError(f"forgetting must be in (0, 1), got {self.forgetting!r}")
        if self.max_streams < 1:
            raise DataShapeError(f"max_streams must be >= 1, got {self.max_streams}")
        if not isinstance(self.structure_every, int) or self.structure_every < 1:
            raise DataShapeError(f"structure_every must be a positive integer, got {self.structure_every!r}")

    @property
    def mode(self) -> Literal["sliding", "forgetting"]:
        return "sliding" if self.forgetting is None else "forgetting"

    @property
    def update_us(self) -> int:
        return max(int(round(self.update_s * 1e6)), 1)

    @property
    def window_blocks(self) -> int:
        if self.window_s is None:
            return 0
        return max(math.ceil(self.window_s / self.update_s - 1e-9), 1)

    def options(self, vehicle: str, actuator: str) -> IdentifyOptions:
        for v, a, cfg in self.overrides:
            if (v, a) == (vehicle, actuator):
                return cfg
        return self.identification


@dataclass(frozen=True, slots=True)
class WindowInfo:
    """Where an identification window lies on the vehicle clock.

    start : first sample [s]; end : last sample + one period [s]; samples, segments : counts;
    effective_samples : ``Σ λ^age`` (forgetting) or ``samples``; mode : ``sliding`` | ``forgetting``.
    """

    start: float
    end: float
    samples: int
    segments: int
    effective_samples: float
    mode: str

    def to_dict(self) -> dict[str, Any]:
        out = {"start": self.start, "end": self.end, "samples": self.samples, "segments": self.segments,
               "mode": self.mode}
        if self.mode == "forgetting":
            out["effective_samples"] = self.effective_samples
        return out


@dataclass(frozen=True, slots=True, eq=False)
class ModelUpdate:
    """One re-identification of one actuator.

    block : index of the update block the window ends with; host_time : ``now`` of the batch
    that completed it.
    """

    vehicle: str
    actuator: str
    model: Model
    window: WindowInfo
    block: int
    host_time: float

    def to_dict(self, **extra) -> dict[str, Any]:
        """The ``servoid.model/1`` object with vehicle, actuator and window (plus ``extra`` fields)."""
        return self.model.to_dict(vehicle=self.vehicle, actuator=self.actuator, window=self.window.to_dict(),
                                  **extra)


@dataclass(slots=True)
class StreamCounters:
    """What happened to one stream (all monotonic counts)."""

    batches: int = 0
    samples: int = 0
    lost_batches: int = 0
    seq_gaps: int = 0
    stale_batches: int = 0
    restarts: int = 0
    bad_batches: int = 0
    segment_changes: int = 0
    time_gaps: int = 0
    time_resets: int = 0
    missing_samples: int = 0
    segments: int = 0
    models: int = 0


@dataclass(frozen=True, slots=True, eq=False)
class BatchResult:
    """What one batch produced: zero or more model updates; ``accepted`` is false when the batch was
    refused (stream limit). The stream's status is :meth:`Pipeline.status`."""

    models: tuple[ModelUpdate, ...]
    accepted: bool = True


def _identify(snapshot: Snapshot, options: IdentifyOptions, trust: TrustConfig, structure: Structure | None) -> Model:
    window = snapshot.window
    try:
        return identify_window(window, order=options.order, horizon=options.horizon, estimate_d=options.estimate_d,
                               config=trust, structure=structure, point=snapshot.point)
    except (ServoIdError, np.linalg.LinAlgError) as exc:
        return Model.failed("error", f"identification failed: {exc}", ts=window.ts, n_u=window.layout.n_u,
                            n_y=window.layout.n_y, method="corr")


class _Stream:
    """State of one ``(vehicle, actuator)`` stream."""

    def __init__(self, batch: SampleBatch, config: PipelineConfig):
        self.vehicle, self.actuator = batch.vehicle, batch.actuator
        self.shape = batch.channels
        self.rate_hz = batch.rate_hz
        self.ts_us = 1e6 / batch.rate_hz
        self.config = config
        self.update_us = config.update_us
        self.options = config.options(batch.vehicle, batch.actuator)
        tau0, tau1 = self.options.lag_window(*self.shape, config.trust)
        self.lw = LagWindow(tau0, tau1, *self.shape, ts=1.0 / batch.rate_hz)
        self.window = (SlidingWindow(self.lw, config.window_blocks, block_us=config.update_us,
                                     sub=sub_blocks(config.window_blocks)) if config.forgetting is None
                       else ForgettingWindow(self.lw, config.forgetting, config.update_s))
        self.structure: Structure | None = None  # the last searched structure, reused in between
        self.since_search = 0
        self.counters = StreamCounters()
        self.last_seq: int | None = None
        self.last_segment_id: int | None = None
        self.last_t: int | None = None
        self.segment = 0
        self.pending_break = True
        self.block: int | None = None
        self.closed = False
        self.last_batch_host: float | None = None
        self.last_update: ModelUpdate | None = None

    def accepts(self, batch: SampleBatch) -> bool:
        return batch.channels == self.shape and batch.rate_hz == self.rate_hz

    # --- batch intake ------------------------------------------------------------------------
    def feed(self, batch: SampleBatch, now: float) -> list[ModelUpdate]:
        c = self.counters
        c.batches += 1
        self.last_batch_host = now
        t = batch.t_us.astype(np.int64)
        steps = t[1:] - t[:-1]
        if len(steps) and steps.min() <= 0:
            c.bad_batches += 1
            self.pending_break = True
            self.last_seq = batch.seq
            return []
        if not self._check_continuity(batch, t):
            return []
        self.last_seq, self.last_segment_id = batch.seq, batch.segment_id
        if len(t) == 0:
            return []
        c.samples += len(t)
        models = self._take_rows(batch.values, t, steps, now)
        self.last_t = int(t[-1])
        # The block is complete when the next sample would fall in the next one (1 µs: grid rounding).
        if not self.closed and self.last_t + self.ts_us >= (self.block + 1) * self.update_us - 1.0:
            models += self._close_block(now)
        return models

    def _check_continuity(self, batch: SampleBatch, t: np.ndarray) -> bool:
        """Mark a segment break for lost, restarted or jumping input; ``False`` drops a stale batch."""
        c = self.counters
        if self.last_seq is not None:
            expected = self.last_seq + 1
            if batch.seq > expected:
                c.lost_batches += batch.seq - expected
                c.seq_gaps += 1
                self.pending_break = True
            elif batch.seq < expected:
                stale = (batch.segment_id == self.last_segment_id and self.last_t is not None and len(t)
                         and t[0] <= self.last_t)
                if stale:
                    c.stale_batches += 1
                    return False
                c.restarts += 1
                self.pending_break = True
        if self.last_segment_id is not None and batch.segment_id != self.last_segment_id:
            c.segment_changes += 1
            self.pending_break = True
        if self.last_t is not None and len(t):
            if t[0] <= self.last_t:
                c.time_resets += 1
                self.window.reset()
                self.block, self.closed, self.pending_break = None, False, True
            elif abs(t[0] - self.last_t - self.ts_us) > GAP_TOLERANCE * self.ts_us and not self.pending_break:
                c.time_gaps += 1
                self.pending_break = True
        return True

    def _take_rows(self, rows: np.ndarray, t: np.ndarray, steps: np.ndarray, now: float) -> list[ModelUpdate]:
        """Push the batch in runs of one block, one validity and no clock gap; close finished blocks."""
        n, update_us = len(t), self.update_us
        first_block = int(t[0]) // update_us
        gap = np.abs(steps - self.ts_us) > GAP_TOLERANCE * self.ts_us
        plain = int(t[-1]) // update_us == first_block and not gap.any() and np.isfinite(rows).all()
        if plain:  # the common case: one clean run inside one block
            models = self._enter_block(first_block, now)
            self._push(rows, t, first_block)
            return models
        c = self.counters
        valid = np.isfinite(rows).all(axis=1)
        block = t // update_us
        c.time_gaps += int(gap.sum())
        cut = np.ones(n, dtype=bool)
        cut[1:] = gap | (valid[1:] != valid[:-1]) | (block[1:] != block[:-1])
        starts = np.flatnonzero(cut)
        models: list[ModelUpdate] = []
        for a, b in zip(starts, [*starts[1:], n]):
            if a > 0 and gap[a - 1]:
                self.pending_break = True
            models += self._enter_block(int(block[a]), now)
            if not valid[a]:
                c.missing_samples += int(b - a)
                self.pending_break = True
                continue
            self._push(rows[a:b], t[a:b], int(block[a]))
        return models

    def _enter_block(self, block: int, now: float) -> list[ModelUpdate]:
        """Samples of ``block`` arrive: a different block than the current one closes the current one."""
        if block == self.block:
            return []
        models = self._close_block(now) if self.block is not None and not self.closed else []
        self.block, self.closed = block, False
        return models

    def _push(self, rows: np.ndarray, t: np.ndarray, block: int) -> None:
        if self.pending_break:
            self.segment += 1
            self.counters.segments += 1
            self.pending_break = False
        self.window.push(rows, t, block, self.segment)

    def _close_block(self, now: float) -> list[ModelUpdate]:
        self.closed = True
        snap = self.window.snapshot(self.block)
        if snap is None:
            return []
        model = self._identify(snap)
        info = WindowInfo(snap.start_us / 1e6, (snap.end_us + self.ts_us) / 1e6, snap.samples, snap.segments,
                          snap.effective_samples, self.config.mode)
        self.counters.models += 1
        update = ModelUpdate(self.vehicle, self.actuator, model, info, self.block, now)
        self.last_update = update
        return [update]

    def _identify(self, snap: Snapshot) -> Model:
        """Search the structure now and then (module docstring), reuse it in between."""
        searching = (self.structure is None or self.since_search + 1 >= self.config.structure_every
                     or self.last_update is None or not self.last_update.model.ok)
        if searching:
            model = _identify(snap, self.options, self.config.trust, None)
            self.since_search = 0
            if model.structure is not None and model.structure.selection == "holdout":
                self.structure = Structure(model.structure.horizon, model.structure.order, "holdout",
                                           model.structure.candidates,
                                           f"{model.structure.reason} (searched at block {self.block})")
            return model
        self.since_search += 1
        return _identify(snap, self.options, self.config.trust, self.structure)

    # --- reporting -----------------------------------------------------------------------------
    def status(self) -> StreamStatus:
        u = self.last_update
        counters = {f.name: getattr(self.counters, f.name) for f in fields(StreamCounters)}
        return StreamStatus(
            self.vehicle, self.actuator, self.rate_hz, self.config.mode, counters,
            None if self.last_t is None else self.last_t / 1e6, self.last_batch_host,
            None if u is None else u.host_time, None if u is None else u.window.end,
            None if u is None else u.model.status, "" if u is None else u.model.message,
            None if u is None else u.window.to_dict())


class Pipeline:
    """Streaming identification of every actuator seen in the batches.

    Examples
    --------
    >>> import numpy as np
    >>> from servoid.core.wire import SampleBatch
    >>> p = Pipeline(PipelineConfig(window_s=2.0, update_s=1.0))
    >>> rng = np.random.default_rng(0)
    >>> t = np.arange(250) * 5000                       # 200 Hz, 1.25 s
    >>> b = SampleBatch.of("uav1", "roll", 0, 0, 200.0, t, *rng.standard_normal((3, 250)))
    >>> [m.window.samples for m in p.on_batch(b, now=0.0).models]   # block [0, 1) s complete
    [200]
    """

    def __init__(self, config: PipelineConfig):
        self.config = config
        self._streams: dict[tuple[str, str], _Stream] = {}
        self.rejected_batches = 0
        self.stream_resets = 0

    def on_batch(self, batch: SampleBatch, now: float) -> BatchResult:
        """Take one batch; returns the model updates it completed.

        ``now`` is the host time [s] the batch arrived (any clock; reported back as is).
        """
        key = (batch.vehicle, batch.actuator)
        stream = self._streams.get(key)
        if stream is not None and not stream.accepts(batch):
            self.stream_resets += 1  # channels or rate changed: a different stream under the same name
            stream = None
        if stream is None:
            if key not in self._streams and len(self._streams) >= self.config.max_streams:
                self.rejected_batches += 1
                return BatchResult((), accepted=False)
            stream = self._streams[key] = _Stream(batch, self.config)
        return BatchResult(tuple(stream.feed(batch, now)))

    def streams(self) -> list[tuple[str, str]]:
        return sorted(self._streams)

    def status(self, vehicle: str, actuator: str) -> StreamStatus | None:
        stream = self._streams.get((vehicle, actuator))
        return None if stream is None else stream.status()
