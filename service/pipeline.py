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
* **Identification** (:func:`servoid.core.trust.identify_window`): a *judgement* judges the data,
  fits at the stream's structure and bounds the model (band, intervals of the bandwidth, the phase
  delay and, with a template, the physical parameters), every ``judge_every`` updates and at least
  once per window length. The horizon and order are *searched* (held-out prediction over the
  window's blocks) on the first judgement, on the first full window, after a model stops being
  ``ok`` (a tracked model that stops predicting is judged at once: the data changed enough to matter
  when that judgement is not ``ok`` either), and at the latest every ``structure_every`` updates; in
  between the structure is reused (``structure.selection`` ``reused``). Searches take a token of the
  service's :class:`SearchBudget` (``searches_per_s``): a search due beyond it waits, and a stream
  that has no structure yet says so (``uncertain``, :data:`DEFERRED`). A searched structure whose own
  window it does not predict (held-out fit at or below ``TrustConfig.min_holdout_fit_pct``) is not
  reused: the stream keeps the structure it had, and the next judgement searches again.
* **Marginal models**: a judgement whose band is wider than half the usable width is never ``ok`` in
  the service (``uncertain``, :data:`MARGINAL`). It is never tracked, so the stream is judged at every
  update.
* **Unsettled verdicts** (:func:`is_unsettled`): ``uncertain`` because the response as a whole is not
  pinned down (``uncertainty.relative_se``, docs/trust.md §4) — a verdict the next window may change. It
  is never carried (the stream is judged at every update, as a marginal one) and schedules no search; a
  search at once after one at a reused structure is a *spare* search, never taken while a stream waits
  for its first structure.
* **Stale structures**: a reused structure is also scored on each judged window over the lags its search
  scored it on; held-out error there over :data:`STALE_RATIO` times its error at the search
  (``info.score_ratio``, counter ``stale_structures``) makes the structure stale, and the model is not
  ``ok`` unless a search of that window says so (``uncertain``, :data:`STALE`).
* **Spare searches**: a judge executor that no other stream is waiting for searches the structure at the
  scheduled judgement of a tracked ``ok`` model, where the rules above would reuse it (``spare_searches``,
  budget permitting): searched judgements publish fewer wrong ``ok`` models than judgements at a reused
  structure (docs/trust.md §7). An inline judge never does.
* **A search at once**: a judgement at a reused structure that is marginal, stale, or not ``ok`` for its
  band or its fit (``uncertain``, ``ill_conditioned``) is followed at once by a search of the same window,
  budget permitting (``searches_at_once``), and the searched verdict stands; without budget the next
  judgement searches.
* **Between judgements** an ``ok`` model is *tracked* (:func:`servoid.core.trust.track`): republished
  while it still predicts the new window's correlations (its prediction error at most
  ``TrustConfig.track_ratio`` times the one on its own window; ``structure.selection`` ``tracked``,
  ``info.judged_at_block``, ``info.prediction_ratio``); a window it no longer predicts is judged at
  once (``rejudged_on_change``). Tracking starts after two ``ok`` judgements in a row. A verdict that
  is not ``ok`` is *carried* once the window is full (the same model and message, ``judged_at_block``)
  and judged again ``judge_every`` updates later; while the window grows, and when the data were
  refused before any fit (``insufficient_data``, …), every update is judged. Costs and the
  measurements behind the defaults: docs/resources.md, "Time"; the trust they keep: docs/trust.md §7.
* **Judgements beside the batches** (a judge executor, docs/architecture.md "Judgements"): a window due
  a judgement asks the :class:`_Scheduler` for one and gets the last verdict meanwhile (``ok`` only while
  it predicts the window, as tracking; ``info.judging_block``, counter ``awaiting``). :meth:`Pipeline.collect`
  hands the judge one stream's latest window at a time, the most urgent first, and when a judgement ends
  republishes that stream's latest window with the new verdict (``republished``). Without an executor,
  judgements run inline and every rule above holds update by update.
* **Held batches** (:meth:`Pipeline.offer`, the service's intake): a batch that only continues its stream's
  open block (the next ``seq`` of the segment, the clock running on, inside the block) is held, its header
  read but not its rows, and fed with the others when the block's last batch arrives, or before a status
  is made (:meth:`Pipeline.flush`). The counts, sums and models are those of feeding batch by batch (a test
  compares them to the byte on a messy link); the worker decodes and feeds once per block, not per batch.
* **Segments.** No correlation pair spans missing data. A new segment starts when the driver's
  ``segment_id`` changes, when batches are lost (a ``seq`` jump), when the samples' clock jumps,
  at NaN rows (missing values), and after a clock reset (which also empties the window).
  Every cause is counted in the stream's status.
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

import numpy as np

from servoid.core.errors import DataShapeError, ServoIdError
from servoid.core.model import Model, Structure
from servoid.core.trust import (DEFAULT_TRUST, IdentifyOptions, Predictor, TrustConfig, extrapolated,
                               identify_window, predicts_held_out, track, unpinned)
from servoid.core.wire import BatchHeader, SampleBatch, StreamStatus

from servoid.core.windows import ForgettingWindow, LagWindow, SlidingWindow, Snapshot, sub_blocks

#: Updates between two scheduled structure searches and between two judgements of a stream, and structure
#: searches per second for all streams (module docstring); docs/resources.md, "Time", has the measurements.
STRUCTURE_EVERY = 100
JUDGE_EVERY = 20
SEARCHES_PER_S = 2.0

#: Samples whose spacing differs from ``1/rate_hz`` by more than this fraction of it are a gap.
GAP_TOLERANCE = 0.5

#: Payload bytes a stream may hold back to feed them together (:meth:`Pipeline.offer`): one block of a
#: 1 kHz stream of three channels is 32 KiB.
HOLD_BYTES = 64 << 10


@dataclass(frozen=True, slots=True)
class Limits:
    """What one message and one stream may cost, and all streams together (docs/resources.md).

    batch_rows : rows one batch may carry.
    batch_runs : segments one batch may start (a valid run after a clock gap or a missing row; each
        one opens a new piece of sums).
    batch_blocks : update blocks one batch may span.
    batch_models : models one batch may trigger; the blocks it closes beyond the first
        ``batch_models - 1`` are *coalesced* (their data kept, no model of their own) and the last
        model is made at the newest of them.
    stream_pieces : pieces of sums a stream may hold, as a multiple of its window's sub-blocks;
        batches that would add more are rejected until the window moves on.
    stream_bytes : the most a stream's sums may hold (its window with ``stream_pieces`` pieces per
        sub-block); a stream whose lag window and channels need more is refused.
    total_bytes : the most all streams' sums may hold together; further streams are refused.
    """

    batch_rows: int = 100_000
    batch_runs: int = 16
    batch_blocks: int = 64
    batch_models: int = 2
    stream_pieces: int = 4
    stream_bytes: int = 64 << 20
    total_bytes: int = 4 << 30

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise DataShapeError(f"limit {f.name} must be a positive integer, got {value!r}")


#: Kinds of rejected batches (per stream) and refused streams (per service), as counted in status.
BATCH_REJECTIONS = ("too_many_rows", "fragmented", "time_span", "too_many_pieces")
STREAM_REFUSALS = ("too_many_streams", "stream_too_large", "service_full")


@dataclass(frozen=True, slots=True)
class PipelineConfig:
    """What to identify and how often.

    window_s : sliding window length [s of vehicle time], rounded up to whole update blocks;
        ``None`` with ``forgetting``.
    update_s : re-identification period [s of vehicle time] (the block length).
    forgetting : exponential forgetting factor λ per sample in (0, 1); replaces the window.
    identification : what to identify (order and horizon fixed or chosen from the data; the physical
        template, if any, and its known parameters: every model then carries its ``physical`` block).
    overrides : ``((vehicle, actuator, IdentifyOptions), …)`` per-actuator identification options.
    structure_every : updates between two structure searches (module docstring).
    judge_every : updates between two judgements of a stream, tracked (``ok``) or carried (not ``ok``, full
        window) in between (1: judge every update); at most the window's length in updates.
    searches_per_s : structure searches per second of host time for all streams together (``None``: no
        limit); a search due beyond it waits (:class:`SearchBudget`).
    trust : how data are judged and models bounded.
    max_streams : streams kept at most; batches of further streams are rejected.
    limits : what a batch, a stream and all streams may cost (:class:`Limits`).
    """

    window_s: float | None = 20.0
    update_s: float = 1.0
    forgetting: float | None = None
    identification: IdentifyOptions = field(default_factory=IdentifyOptions)
    overrides: tuple[tuple[str, str, IdentifyOptions], ...] = ()
    structure_every: int = STRUCTURE_EVERY
    judge_every: int = JUDGE_EVERY
    searches_per_s: float | None = SEARCHES_PER_S
    trust: TrustConfig = DEFAULT_TRUST
    max_streams: int = 4096
    limits: Limits = field(default_factory=Limits)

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
        if self.searches_per_s is not None and not (isinstance(self.searches_per_s, (int, float))
                                                    and self.searches_per_s > 0):
            raise DataShapeError(f"searches_per_s must be positive or None, got {self.searches_per_s!r}")
        for name in ("structure_every", "judge_every"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise DataShapeError(f"{name} must be a positive integer, got {value!r}")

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

    def to_json(self, **extra) -> str:
        """:meth:`to_dict` as JSON text (:meth:`servoid.core.model.Model.to_json`)."""
        return self.model.to_json(vehicle=self.vehicle, actuator=self.actuator, window=self.window.to_dict(), **extra)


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
    judged: int = 0
    tracked: int = 0
    carried: int = 0
    rejudged_on_change: int = 0
    awaiting: int = 0
    republished: int = 0
    judge_errors: int = 0
    structure_searches: int = 0
    searches_deferred: int = 0
    stale_structures: int = 0
    searches_at_once: int = 0
    spare_searches: int = 0
    coalesced_blocks: int = 0
    rejected_too_many_rows: int = 0
    rejected_fragmented: int = 0
    rejected_time_span: int = 0
    rejected_too_many_pieces: int = 0


_COUNTER_NAMES = tuple(f.name for f in fields(StreamCounters))


@dataclass(frozen=True, slots=True, eq=False)
class Runs:
    """A batch cut into runs of rows in one block, all valid or all missing, without a clock gap
    inside: run ``k`` is rows ``first[k]:end[k]`` of ``block[k]``; ``after_gap[k]``: a gap precedes it."""

    first: np.ndarray
    end: np.ndarray
    block: np.ndarray
    valid: np.ndarray
    after_gap: np.ndarray

    def segment_starts(self) -> int:
        """Valid runs that start a segment: after a gap or a missing run (a block edge alone does not)."""
        after_missing = np.zeros(len(self.valid), dtype=bool)
        after_missing[1:] = ~self.valid[:-1]
        return int((self.valid & (self.after_gap | after_missing)).sum())


@dataclass(frozen=True, slots=True, eq=False)
class BatchResult:
    """What one batch produced: zero or more model updates; ``accepted`` is false when its stream was
    refused (``refused`` says why, one of :data:`STREAM_REFUSALS`); ``rejected`` names the limit a
    batch of a known stream broke (one of :data:`BATCH_REJECTIONS`), or is empty; ``batches``: the wire
    batches it took (refused or rejected with it). The stream's status is :meth:`Pipeline.status`."""

    models: tuple[ModelUpdate, ...]
    accepted: bool = True
    refused: str = ""
    rejected: str = ""
    batches: int = 1


JUDGING = "the first judgement of this stream is under way"
NO_LONGER_PREDICTS = ("the last ok model no longer predicts this window (the plant or the data changed); a new "
                      "judgement is under way")
DEFERRED = ("no structure yet: this stream's horizon and order search waits for the service's search budget "
            "(--searches-per-s); other streams' searches come first")


#: An ok model whose band is wider than this fraction of the usable width (TrustConfig.max_width_db, …_deg)
#: is *marginal*: the service never publishes it as ok, and at a reused structure searches the window at once
#: (module docstring; docs/trust.md §7 has the measurements).
MARGINAL_FRACTION = 0.5
MARGINAL = ("the 95 % band is ±{db:.1f} dB / ±{deg:.0f}°: wider than the service calls ok unattended (half the "
            "usable width of a one-off identification, ±{max_db:g} dB / ±{max_deg:g}°); a longer window "
            "(--window-s) or more excitation narrows it")
MARGINAL_UNSEARCHED = MARGINAL + (" — a search of this window's horizon and order waits for the service's search "
                                  "budget (--searches-per-s)")


def is_unsettled(model: Model, trust: TrustConfig) -> bool:
    """Whether ``model`` is ``uncertain`` because its response as a whole is not pinned down (its band's
    ``relative_se``; docs/trust.md §4): like a marginal band, a verdict the next window may change, so it is
    judged again at the next update instead of being carried (docs/trust.md §7 has the measurements)."""
    u = model.uncertainty
    return model.status == "uncertain" and u is not None and unpinned(u, trust)


def is_marginal(model: Model, trust: TrustConfig) -> bool:
    """Whether ``model``'s band is wider than :data:`MARGINAL_FRACTION` of the usable width (or it has none)."""
    u = model.uncertainty
    return u is None or (u.width_db > MARGINAL_FRACTION * trust.max_width_db
                         or u.width_deg > MARGINAL_FRACTION * trust.max_width_deg)


#: A reused structure whose held-out error on a window (``info.score_ratio``) is more than this many times its
#: error on the window it was searched on is stale: that window is searched at once (docs/trust.md §7).
STALE_RATIO = 2.5
STALE = ("horizon {f}, order {n} (searched at an earlier window) predict this window's held-out data {ratio:.1f}× "
         "worse than when they were chosen: the structure is stale, and a search of this window waits for the "
         "service's search budget (--searches-per-s)")


def is_stale(model: Model) -> bool:
    """Whether ``model``, fitted at a reused structure, predicts held-out data over :data:`STALE_RATIO` times
    worse than its structure did when it was searched."""
    ratio = model.info.get("score_ratio")
    return ratio is not None and ratio > STALE_RATIO


#: A stream waiting for its first structure search that has not asked again for this long [s of host time] has gone
#: quiet: it no longer holds back spare searches (:meth:`SearchBudget.take`).
WAITING_S = 10.0


class SearchBudget:
    """Structure searches the service makes at most: ``rate`` per second of host time, ``burst`` at once
    (a token bucket). A restart in front of a fleet would otherwise search every stream at once."""

    def __init__(self, rate: float | None, burst: float):
        self.rate, self.burst = rate, burst
        self.tokens, self.last = burst, None
        self.waiting: dict[tuple[str, str], float] = {}  # stream without a structure → host time it last waited

    def available(self, now: float) -> bool:
        """A search could start now (nothing taken)."""
        if self.rate is None:
            return True
        if self.last is not None:
            self.tokens = min(self.burst, self.tokens + max(now - self.last, 0.0) * self.rate)
        self.last = now
        return self.tokens >= 1.0

    def wait(self, key: tuple[str, str], now: float) -> None:
        """``key`` has no structure and its search waits for the budget."""
        self.waiting[key] = now

    def served(self, key: tuple[str, str]) -> None:
        self.waiting.pop(key, None)

    def take(self, now: float, *, spare: bool = False) -> bool:
        """Take a search; a ``spare`` one (that only may help) never while a stream waits for its first (one
        that has not asked again for :data:`WAITING_S` of host time has gone quiet and no longer counts)."""
        if spare:
            self.waiting = {k: t for k, t in self.waiting.items() if now - t <= WAITING_S}
            if self.waiting:
                return False
        if not self.available(now):
            return False
        if self.rate is not None:
            self.tokens -= 1.0
        return True

    def refund(self) -> None:
        """Give back the token of a search that did not happen (the data were refused before any fit)."""
        if self.rate is not None:
            self.tokens = min(self.burst, self.tokens + 1.0)


def _identify(snapshot: Snapshot, options: IdentifyOptions, trust: TrustConfig, structure: Structure | None) -> Model:
    window = snapshot.window
    try:
        model = identify_window(window, order=options.order, horizon=options.horizon, estimate_d=options.estimate_d,
                                config=trust, structure=structure, point=snapshot.point, template=options.template,
                                fixed_params=dict(options.fixed_params) or None)
    except (ServoIdError, np.linalg.LinAlgError) as exc:
        return Model.failed("error", f"identification failed: {exc}", ts=window.ts, n_u=window.layout.n_u,
                            n_y=window.layout.n_y, method="corr")
    try:  # in the judge process: off the worker's path (docs/resources.md, "Hand-overs")
        return model.with_json_parts()
    except ValueError:  # a part strict JSON cannot hold: the publish says so, as without this
        return model


@dataclass(frozen=True, slots=True, eq=False)
class _Judged:
    """A stream's last judgement that later updates track (``ok``) or carry (not ``ok``): the block it was made
    at, its model, the structure tracked models report, and (``ok``) the model's prediction error on its own
    window with the :class:`~servoid.core.trust.Predictor` that measures it on the next ones."""

    block: int
    model: Model
    structure: Structure | None
    baseline: float
    predictor: Predictor | None


@dataclass(frozen=True, slots=True, eq=False)
class _Job:
    """A judgement under way: the block and window it judges, whether it searches the structure, whether the
    window was full, the status published before it, its result to come, and the stream's clock epoch (a
    judgement of the clock before a reset is dropped: :meth:`_Stream.restart_clock`)."""

    block: int
    snap: Snapshot
    searching: bool
    full: bool
    last_status: str | None
    future: Future | None
    epoch: int = 0


@dataclass(frozen=True, slots=True)
class JudgementLag:
    """streams : those with a model; behind : those whose model rests on a judgement more than ``limit``
    updates older (a window length: the window's data all unjudged), or on none for that long; oldest : the
    largest age [updates] (:meth:`_Stream.judgement_age`)."""

    streams: int
    behind: int
    oldest: int
    limit: int

    @property
    def summary(self) -> str:
        return (f"{self.behind} of {self.streams} streams' judgements more than a window behind (the oldest "
                f"{self.oldest} updates)")


class _Scheduler:
    """Which stream the judge executor takes next (docs/architecture.md, "Judgements"): one judgement at a
    time for the whole pipeline, on the chosen stream's latest window; the most urgent kind first — a
    tracked model that stopped predicting (0), a stream's first or scheduled judgement (1), then the
    every-update ones of growing windows and marginal models (2) — and among equals the longest waiting.
    Streams without a structure yet wait apart while the search budget is spent (they cannot be judged
    without a search). Under load the judge is never given more than it can do and the urgent go first."""

    def __init__(self) -> None:
        self.wanting: dict[tuple[str, str], tuple[int, int]] = {}  # key → (priority, order of arrival)
        self._queues: tuple[list, list] = ([], [])  # heaps of (priority, arrival, key): with / without structure
        self.arrivals = 0
        self.running: tuple[str, str] | None = None
        self.finished: deque[tuple[str, str]] = deque()  # appended by the executor's thread

    def want(self, key: tuple[str, str], priority: int, searched: bool) -> None:
        old = self.wanting.get(key)
        if old is not None and old[0] <= priority:
            return
        self.arrivals += 1
        entry = (priority, self.arrivals if old is None else old[1])
        self.wanting[key] = entry
        heapq.heappush(self._queues[0 if searched else 1], (*entry, key))

    def next(self, searches: bool) -> tuple[str, str] | None:
        """The next stream to judge (``searches``: one without a structure may be taken), or ``None``."""
        queues = [q for q in (self._queues if searches else self._queues[:1]) if q]
        while queues:
            queue = min(queues, key=lambda q: q[0][:2])
            priority, arrival, key = heapq.heappop(queue)
            if self.wanting.get(key) == (priority, arrival):  # else: a stale entry, superseded or taken
                del self.wanting[key]
                return key
            queues = [q for q in queues if q]
        return None


class _Stream:
    """State of one ``(vehicle, actuator)`` stream."""

    def __init__(self, batch: SampleBatch, config: PipelineConfig, budget: "SearchBudget", judge: Executor | None,
                 scheduler: "_Scheduler"):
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
        self.judged: _Judged | None = None  # the last fitted judgement, tracked or carried until the next
        self.latest: _Judged | None = None  # the last verdict, whatever it was (published while one is under way)
        self.job: _Job | None = None
        self.judge, self.scheduler = judge, scheduler
        self.changed = False  # this update's tracking failed: the most urgent kind of judgement
        self.last_snap: Snapshot | None = None
        self.since_judged = 0
        self.search_due = False
        self.searched_full = False  # the last search saw a full window
        self.last_judged_ok = False
        self.budget = budget
        # At least one judgement per window length: a window's data are never all unjudged.
        self.judge_period = min(config.judge_every, config.window_blocks or config.judge_every)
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
        self.first_block: int | None = None  # the block of the stream's first model (of this clock)
        self.epoch = 0  # vehicle clock resets so far: block numbers start again at each
        self._batch_models = 0
        self._deferred: int | None = None  # the last block this batch closed without a model
        self.held: list[tuple[BatchHeader, bytes, float]] = []  # wire batches continuing the block, not yet fed
        self._held_rows = self._held_bytes = 0

    def accepts(self, batch: SampleBatch) -> bool:
        return batch.channels == self.shape and batch.rate_hz == self.rate_hz

    # --- held batches (Pipeline.offer) ---------------------------------------------------------
    def continues(self, header: BatchHeader, size: int) -> bool:
        """Whether the batch only continues the open block: the next ``seq`` of the same segment, its first
        sample one period after the last one taken or held, all of it inside the block. Such a batch can wait
        and be fed with the ones after it: :meth:`feed` then counts and sums exactly what it would have
        batch by batch."""
        if self.block is None or self.closed or not header.n or header.channels != self.shape \
                or header.rate_hz != self.rate_hz:
            return False
        if self.held:
            tail = self.held[-1][0]
            seq, segment, last_t = tail.seq, tail.segment_id, tail.last_us
        else:
            seq, segment, last_t = self.last_seq, self.last_segment_id, self.last_t
        return (seq is not None and last_t is not None and header.seq == seq + 1 and header.segment_id == segment
                and abs(header.first_us - last_t - self.ts_us) <= GAP_TOLERANCE * self.ts_us
                and header.first_us // self.update_us == self.block == header.last_us // self.update_us
                and self._held_rows + header.n <= self.config.limits.batch_rows
                and self._held_bytes + size <= HOLD_BYTES)

    def hold(self, header: BatchHeader, payload: bytes, now: float) -> bool:
        """Keep a batch that :meth:`continues` the block; ``True`` when it completes the block (feed now)."""
        self.held.append((header, payload, now))
        self._held_rows += header.n
        self._held_bytes += len(payload)
        return header.last_us + self.ts_us >= (self.block + 1) * self.update_us - 1.0

    def feed_held(self) -> list[tuple[SampleBatch, list[ModelUpdate], str]]:
        """Feed the held batches as one (each on its own when their rows do not run evenly: a clock step or
        a missing value inside one of them is then cut and counted as it would have been)."""
        parts, self.held, self._held_rows, self._held_bytes = self.held, [], 0, 0
        if not parts:
            return []
        batch = SampleBatch.join([(h, p) for h, p, _ in parts])
        if len(parts) == 1 or self._clean_rows(batch):
            return [(batch, *self.feed(batch, parts[-1][2]))]
        out = []
        for header, payload, received in parts:
            one = SampleBatch.join(((header, payload),))
            out.append((one, *self.feed(one, received)))
        return out

    def _clean_rows(self, batch: SampleBatch) -> bool:
        t = batch.t_us.astype(np.int64)
        steps = t[1:] - t[:-1]
        return bool(steps.min() > 0) and self._clean(batch.values, t, steps, int(t[0]) // self.update_us)

    # --- batch intake ------------------------------------------------------------------------
    def feed(self, batch: SampleBatch, now: float) -> tuple[list[ModelUpdate], str]:
        """Take one batch: the model updates it completed, and the limit it broke (``""``: none)."""
        c, limits = self.counters, self.config.limits
        c.batches += batch.batches
        self.last_batch_host = now
        if len(batch) > limits.batch_rows:
            return [], self._reject(batch, "too_many_rows")
        t = batch.t_us.astype(np.int64)
        steps = t[1:] - t[:-1]
        if len(steps) and steps.min() <= 0:
            c.bad_batches += batch.batches
            self.pending_break = True
            self.last_seq = batch.last_seq
            return [], ""
        if not self._check_continuity(batch, t):
            return [], ""
        self.last_seq, self.last_segment_id = batch.last_seq, batch.segment_id
        if len(t) == 0:
            return [], ""
        first_block = int(t[0]) // self.update_us
        if self._clean(batch.values, t, steps, first_block):  # the common case, without the general cutting
            if self.window.pieces_held + 1 > limits.stream_pieces * self.window.pieces_in_window + 1:
                return [], self._reject(batch, "too_many_pieces")
            c.samples += len(t)
            self._batch_models, self._deferred = 0, None
            models = self._enter_block(first_block, now)
            self._push(batch.values, t, first_block)
        else:
            runs = self._runs(batch.values, t, steps)
            broken = self._over_limits(runs, t)
            if broken:
                return [], self._reject(batch, broken)
            c.samples += len(t)
            self._batch_models, self._deferred = 0, None
            models = self._take_runs(batch.values, t, runs, now)
        self.last_t = int(t[-1])
        # The block is complete when the next sample would fall in the next one (1 µs: grid rounding).
        if not self.closed and self.last_t + self.ts_us >= (self.block + 1) * self.update_us - 1.0:
            models += self._close_block(now)
        if self._deferred is not None:  # the last of the coalesced blocks gets the batch's final model
            models += self._model_at(self._deferred, now)
            c.coalesced_blocks -= 1
        return models, ""

    def _reject(self, batch: SampleBatch, kind: str) -> str:
        """Count a batch that broke a limit; its samples are lost, so the next ones start a segment."""
        setattr(self.counters, f"rejected_{kind}", getattr(self.counters, f"rejected_{kind}") + batch.batches)
        self.pending_break = True
        self.last_seq, self.last_segment_id = batch.last_seq, batch.segment_id
        return kind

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
                    c.stale_batches += batch.batches
                    return False
                c.restarts += 1
                self.pending_break = True
        if self.last_segment_id is not None and batch.segment_id != self.last_segment_id:
            c.segment_changes += 1
            self.pending_break = True
        if self.last_t is not None and len(t):
            if t[0] <= self.last_t:
                c.time_resets += 1
                self.restart_clock()
            elif abs(t[0] - self.last_t - self.ts_us) > GAP_TOLERANCE * self.ts_us and not self.pending_break:
                c.time_gaps += 1
                self.pending_break = True
        return True

    def restart_clock(self) -> None:
        """The vehicle clock went back (a flight controller restarted): the window starts afresh, and so do the
        verdicts — their block numbers belong to the old clock, where a new block may carry the same number. The
        searched structure is kept (the same actuator) and searched again on the first full window; a judgement
        under way is dropped when it ends (:attr:`_Job.epoch`)."""
        self.window.reset()
        self.block, self.closed, self.pending_break = None, False, True
        self.epoch += 1
        self.latest = self.judged = self.last_snap = self.first_block = None
        self.since_judged, self.last_judged_ok, self.searched_full = 0, False, False

    def _clean(self, rows: np.ndarray, t: np.ndarray, steps: np.ndarray, first_block: int) -> bool:
        """One block, no clock gap, no missing value: the batch is one run (what a healthy driver sends)."""
        tolerance, ts = GAP_TOLERANCE * self.ts_us, self.ts_us
        return (int(t[-1]) // self.update_us == first_block
                and (len(steps) == 0 or (steps.max() - ts <= tolerance and ts - steps.min() <= tolerance))
                and bool(np.isfinite(rows).all()))

    def _runs(self, rows: np.ndarray, t: np.ndarray, steps: np.ndarray) -> Runs:
        """The batch cut into runs of one block, one validity and no clock gap."""
        n, update_us = len(t), self.update_us
        gap = np.abs(steps - self.ts_us) > GAP_TOLERANCE * self.ts_us
        valid = np.isfinite(rows).all(axis=1)
        block = t // update_us
        cut = np.ones(n, dtype=bool)
        cut[1:] = gap | (valid[1:] != valid[:-1]) | (block[1:] != block[:-1])
        starts = np.flatnonzero(cut)
        after_gap = np.zeros(len(starts), dtype=bool)
        after_gap[1:] = gap[starts[1:] - 1]
        return Runs(starts, np.r_[starts[1:], n], block[starts], valid[starts], after_gap)

    def _over_limits(self, runs: Runs, t: np.ndarray) -> str:
        """The limit this batch would break (``""``: none) — checked before any of it is taken."""
        limits = self.config.limits
        if int(t[-1]) // self.update_us - int(t[0]) // self.update_us + 1 > limits.batch_blocks:
            return "time_span"
        if runs.segment_starts() > limits.batch_runs:
            return "fragmented"
        if self.window.pieces_held + int(runs.valid.sum()) > limits.stream_pieces * self.window.pieces_in_window + 1:
            return "too_many_pieces"
        return ""

    def _take_runs(self, rows: np.ndarray, t: np.ndarray, runs: Runs, now: float) -> list[ModelUpdate]:
        """Push the valid runs (invalid ones are missing samples); close the blocks left behind."""
        c = self.counters
        models: list[ModelUpdate] = []
        for a, b, block, valid, after_gap in zip(runs.first.tolist(), runs.end.tolist(), runs.block.tolist(),
                                                 runs.valid.tolist(), runs.after_gap.tolist()):
            if after_gap:
                c.time_gaps += 1
                self.pending_break = True
            models += self._enter_block(block, now)
            if not valid:
                c.missing_samples += b - a
                self.pending_break = True
                continue
            self._push(rows[a:b], t[a:b], block)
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
        """The current block is complete: a model of the window ending with it, unless this batch has
        made :attr:`Limits.batch_models` already (the block is then coalesced: see :meth:`feed`)."""
        self.closed = True
        if self._batch_models >= self.config.limits.batch_models - 1:  # the last one is kept for the newest
            self.window.evict(self.block)
            self._deferred = self.block
            self.counters.coalesced_blocks += 1
            return []
        self._deferred = None
        return self._model_at(self.block, now)

    def _model_at(self, block: int, now: float) -> list[ModelUpdate]:
        snap = self.window.snapshot(block)
        self._batch_models += 1
        if snap is None:
            return []
        self.last_snap = snap
        model = self._identify(snap, block, now)
        info = WindowInfo(snap.start_us / 1e6, (snap.end_us + self.ts_us) / 1e6, snap.samples, snap.segments,
                          snap.effective_samples, self.config.mode)
        self.counters.models += 1
        if self.first_block is None:
            self.first_block = block
        update = ModelUpdate(self.vehicle, self.actuator, model, info, block, now)
        self.last_update = update
        return [update]

    def _identify(self, snap: Snapshot, block: int, now: float) -> Model:
        """Track or carry the last judgement; judge, searching the structure when due and the service's
        search budget allows (module docstring). With a judge executor the judgement runs beside the
        batches, when the pipeline's :class:`_Scheduler` gets to this stream; until then, and while it
        runs, updates publish the last verdict (:meth:`_last_verdict`)."""
        self._collect(now)
        self.changed = False
        model = self._between_judgements(snap)
        if model is not None:
            return model
        if self.judge is None:
            deferred = self._submit(snap, block, now)
            if deferred is not None:
                return deferred
            self._collect(now)  # an inline judge is done at once
            return self.latest.model
        self.counters.awaiting += 1
        # the _Scheduler's urgency: a model that stopped predicting; a first or scheduled judgement; the rest
        scheduled = self.latest is None or self.judged is not None or self.latest.model.structure is None
        self.scheduler.want((self.vehicle, self.actuator), 0 if self.changed else 1 if scheduled else 2,
                            self.structure is not None)
        if self.latest is None and self.structure is None and not self.budget.available(now):
            self.budget.wait((self.vehicle, self.actuator), now)
            self.counters.searches_deferred += 1
            return Model.failed("uncertain", DEFERRED, ts=snap.window.ts, n_u=self.shape[1], n_y=self.shape[2],
                                method="corr", info={"samples": snap.samples, "segments": snap.segments,
                                                     "judging_block": block})
        return self._last_verdict(snap, block)

    def dispatch(self, now: float) -> None:
        """The scheduler's turn for this stream: judge its latest window, unless it has a verdict already
        (the scheduler offers a stream without a structure only when a search can start)."""
        if self.last_update is None or self.last_snap is None or self.job is not None or (
                self.latest is not None and self.latest.block >= self.last_update.block):
            return
        self._submit(self.last_snap, self.last_update.block, now)

    def republish(self, now: float) -> ModelUpdate | None:
        """After a judgement beside the batches has finished: the latest window's model again, with the new
        verdict (``None``: nothing new)."""
        if self.job is None or not self.job.future.done() or self.last_update is None:
            return None
        self._collect(now)
        if self.latest is None:  # the judgement was of the clock before a reset
            return None
        block = self.last_update.block
        # the latest window's own judgement as it came; an older one as it fares on the latest window
        own = self.latest.block == block and self.job is None
        return self._republished(self.latest.model if own else self._last_verdict(self.last_snap, block), now)

    def _republished(self, model: Model, now: float) -> ModelUpdate:
        self.counters.republished += 1  # not in ``models``: one per window
        self.last_update = replace(self.last_update, model=model, host_time=now)
        return self.last_update

    def _between_judgements(self, snap: Snapshot) -> Model | None:
        """The judged model tracked, or a verdict carried; ``None`` when the window is to be judged."""
        if self.judged is None or self.since_judged + 1 >= self.judge_period:
            return None
        j = self.judged
        if j.model.ok:
            model = track(snap.window, j.model, j.baseline, point=snap.point, config=self.config.trust,
                          structure=j.structure, predictor=j.predictor)
            if model is not None:
                return self._between(model, j.block, "tracked")
            self.counters.rejudged_on_change += 1
            self.changed = True
            return None
        if snap.samples <= j.model.info.get("samples", 0):  # a full window: the verdict stands a while
            return self._between(j.model, j.block, "carried")
        return None

    def _submit(self, snap: Snapshot, block: int, now: float) -> Model | None:
        """Start a judgement of ``snap``; a structure search when due and the budget allows. Returns the
        model to publish instead when there is nothing to judge with (no structure, no budget)."""
        c, cfg = self.counters, self.config
        full = cfg.forgetting is None and len(snap.window.blocks) >= cfg.window_blocks * self.window.sub
        due = (self.structure is None or self.search_due or self.since_search + 1 >= cfg.structure_every
               or (full and not self.searched_full))  # a structure chosen on a filling window: search again
        # A judge with nothing else to do searches a tracked model's structure anyway: searched judgements publish
        # fewer wrong ok models than judgements at a reused structure (docs/trust.md §7, "Spare searches").
        spare = (not due and self.judge is not None and not self.scheduler.wanting
                 and self.judged is not None and self.judged.model.ok)
        searching = (due or spare) and self.budget.take(now)
        c.spare_searches += spare and searching
        if self.structure is None and searching:
            self.budget.served((self.vehicle, self.actuator))
        elif self.structure is None:
            self.budget.wait((self.vehicle, self.actuator), now)
        if due and not searching:
            c.searches_deferred += 1
            if self.structure is None:
                return Model.failed("uncertain", DEFERRED, ts=snap.window.ts, n_u=self.shape[1], n_y=self.shape[2],
                                    method="corr", info={"samples": snap.samples, "segments": snap.segments})
        last_status = None if self.last_update is None else self.last_update.model.status
        self._start(_Job(block, snap, searching, full, last_status, None, self.epoch))
        return None

    def _start(self, job: "_Job") -> None:
        structure = None if job.searching else self.structure
        args = (job.snap, self.options, self.config.trust, structure)
        if self.judge is None:
            future: Future = Future()
            future.set_result(_identify(*args))
        else:
            future = self.judge.submit(_identify, *args)
            key = (self.vehicle, self.actuator)
            future.add_done_callback(lambda _: self.scheduler.finished.append(key))
        self.job = replace(job, future=future)

    def _collect(self, now: float) -> None:
        """Take the result of a finished judgement (docs/architecture.md, "Judgements")."""
        while self.job is not None and self.job.future.done():
            job, self.job = self.job, None
            if job.epoch != self.epoch:
                continue  # a window of the clock before a reset
            try:
                model = job.future.result()
            except Exception as exc:  # the judge process died or could not take the window: said, not raised
                self.counters.judge_errors += 1
                model = Model.failed("error", f"the judgement failed: {type(exc).__name__}: {exc}",
                                     ts=job.snap.window.ts, n_u=self.shape[1], n_y=self.shape[2], method="corr")
            self.counters.stale_structures += not job.searching and model.ok and is_stale(model)
            spare = is_unsettled(model, self.config.trust)
            if not job.searching and self._search_may_help(model) and self.budget.take(now, spare=spare):
                self.counters.searches_at_once += 1
                self._start(replace(job, searching=True))  # at a reused structure: search this window now
                continue
            self._apply(job, model)

    def _search_may_help(self, model: Model) -> bool:
        """A judgement at a reused structure that a search of the same window may better: ``ok`` but marginal or
        stale, or not ``ok`` for its band or its fit (the data were not refused)."""
        if model.structure is None:
            return False
        if model.ok:
            return is_marginal(model, self.config.trust) or is_stale(model)
        if extrapolated(model, self.config.trust):  # r's reach, not the structure: a search would say the same
            return False
        return model.status in ("uncertain", "ill_conditioned")

    def _apply(self, job: "_Job", model: Model) -> None:
        """A finished judgement: the structure, the counters and the verdict later updates track or carry."""
        c, cfg = self.counters, self.config
        searching = job.searching
        c.judged += 1
        if searching and model.structure is None:  # refused before any fit: nothing was searched
            self.budget.refund()
            searching = False
        if searching:
            c.structure_searches += 1
            self.searched_full = job.full
            self.since_search, self.search_due = 0, False
            if (model.structure is not None and model.structure.selection == "holdout"
                    and predicts_held_out(model, cfg.trust)):
                self.structure = Structure(model.structure.horizon, model.structure.order, "holdout",
                                           model.structure.candidates,
                                           f"{model.structure.reason} (searched at block {job.block})")
        else:
            self.since_search += 1
            retry = not model.ok and (job.last_status == "ok" or model.structure is not None)
            if retry and not is_unsettled(model, cfg.trust):  # an unsettled one: a spare search at once only
                self.search_due = True  # no longer ok, or not ok at this structure: search at the next judgement
        self.since_judged = 0
        stale = model.ok and not searching and is_stale(model)  # the search it wants waits for the budget
        if stale:
            model = model.rejected("uncertain", STALE.format(f=model.structure.horizon, n=model.structure.order,
                                                             ratio=model.info["score_ratio"]))
            self.search_due = True
        marginal = model.ok and is_marginal(model, cfg.trust)  # never tracked: judged at every update
        if marginal:
            u, t = model.uncertainty, cfg.trust
            model = model.rejected("uncertain", (MARGINAL if searching else MARGINAL_UNSEARCHED).format(
                db=u.width_db, deg=u.width_deg, max_db=MARGINAL_FRACTION * t.max_width_db,
                max_deg=MARGINAL_FRACTION * t.max_width_deg))
        # An ok model is tracked once a second judgement in a row confirms it (one lucky window is not carried)
        # and only when its band is well inside the limits.
        confirmed = not model.ok or (self.last_judged_ok and not marginal)
        self.last_judged_ok = model.ok
        predictor = Predictor.of(model, self.shape[0]) if model.ok and model.structure is not None else None
        snap = job.snap
        baseline = predictor.error(snap.point or snap.window.correlations()) if predictor else math.nan
        structure = None if model.structure is None else replace(model.structure, selection="tracked")
        self.latest = _Judged(job.block, model, structure, baseline, predictor)
        unsettled = marginal or stale or is_unsettled(model, cfg.trust)
        self.judged = self.latest if model.structure is not None and confirmed and not unsettled else None

    def _last_verdict(self, snap: Snapshot, block: int) -> Model:
        """The last verdict for the window ending with ``block`` while a judgement is queued or runs: an ok
        model only while it still predicts the window. ``info.judging_block`` names the block judged (this
        one while queued): the stream's latest window will be published again with the new verdict."""
        v = self.latest
        judging = {"judging_block": block if self.job is None else self.job.block}
        if v is None:
            return Model.failed("uncertain", JUDGING, ts=snap.window.ts, n_u=self.shape[1], n_y=self.shape[2],
                                method="corr", info={"samples": snap.samples, "segments": snap.segments, **judging})
        model = v.model
        if model.ok:
            model = track(snap.window, v.model, v.baseline, point=snap.point, config=self.config.trust,
                          structure=v.structure, predictor=v.predictor)
            if model is None:
                model = v.model.rejected("uncertain", NO_LONGER_PREDICTS)
        return replace(model, info={**model.info, "judged_at_block": v.block, **judging})

    def _between(self, model: Model, judged_block: int, how: str) -> Model:
        """An update between two judgements: ``tracked`` (the judged model, still predicting) or ``carried``
        (a verdict that is not ok)."""
        self.since_judged += 1
        self.since_search += 1
        setattr(self.counters, how, getattr(self.counters, how) + 1)
        return replace(model, info={**model.info, "judged_at_block": judged_block})

    # --- reporting -----------------------------------------------------------------------------
    def judgement_age(self) -> int | None:
        """Updates between the latest model's window and the window its verdict was judged on (all of the
        stream's models so far while none has been judged; ``None`` before the first)."""
        if self.latest is not None:
            return self.last_update.block - self.latest.block
        return None if self.first_block is None else self.last_update.block - self.first_block + 1

    def status(self) -> StreamStatus:
        u = self.last_update
        counters = {name: getattr(self.counters, name) for name in _COUNTER_NAMES}
        return StreamStatus(
            self.vehicle, self.actuator, self.rate_hz, self.config.mode, counters,
            None if self.last_t is None else self.last_t / 1e6, self.last_batch_host,
            None if u is None else u.host_time, None if u is None else u.window.end,
            None if u is None else u.model.status, "" if u is None else u.model.message,
            None if u is None else u.window.to_dict(), self.judgement_age())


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

    def __init__(self, config: PipelineConfig, judge: Executor | None = None):
        """``judge``: where judgements run (``None``: inline, in ``on_batch``; an executor, e.g. the service's
        judge process: beside the batches, each stream publishing its last verdict until its judgement is
        done). The caller owns the executor."""
        self.config = config
        self.judge = judge
        self._scheduler = _Scheduler()
        self.search_budget = SearchBudget(config.searches_per_s, max(2.0 * (config.searches_per_s or 0.0), 4.0))
        self._streams: dict[tuple[str, str], _Stream] = {}
        self._budgets: dict[tuple[str, str], int] = {}
        self._actuators: dict[str, set[str]] = {}  # each vehicle's streams (streams_of)
        self.rejected_batches = 0
        self.refusals: dict[str, int] = dict.fromkeys(STREAM_REFUSALS, 0)
        self.stream_resets = 0

    @property
    def bytes_budgeted(self) -> int:
        """The most all streams' sums may hold now [bytes] (each stream's :meth:`budget`)."""
        return sum(self._budgets.values())

    def budget(self, stream: _Stream) -> int:
        """The most one stream's sums may hold [bytes]: its window with every piece it may keep."""
        w = stream.window
        return w.piece_bytes * (self.config.limits.stream_pieces * w.pieces_in_window + 1)

    def on_batch(self, batch: SampleBatch, now: float) -> BatchResult:
        """Take one batch; returns the model updates it completed.

        ``now`` is the host time [s] the batch arrived (any clock; reported back as is). A stream fed
        through :meth:`offer` takes its batches there (this one would overtake the held ones).
        """
        key = (batch.vehicle, batch.actuator)
        stream = self._streams.get(key)
        if stream is not None and stream.held:
            raise ServoIdError(f"{key[0]}/{key[1]} holds batches from offer(): flush() it first")
        if stream is not None and not stream.accepts(batch):
            self.stream_resets += 1  # channels or rate changed: a different stream under the same name
            del self._streams[key], self._budgets[key]
            self._actuators[key[0]].discard(key[1])
            self.search_budget.served(key)
            stream = None
        if stream is None:
            stream, refused = self._admit(key, batch)
            if stream is None:
                self.rejected_batches += 1
                self.refusals[refused] += 1
                return BatchResult((), accepted=False, refused=refused, batches=batch.batches)
        models, rejected = stream.feed(batch, now)
        return BatchResult(tuple(models), rejected=rejected, batches=batch.batches)

    def offer(self, header: BatchHeader, payload: bytes, now: float) -> list[tuple[SampleBatch, BatchResult]]:
        """Take one encoded batch (``header``: :func:`servoid.core.wire.peek` of ``payload``, which it must
        be); returns the batches fed and what each produced, in order.

        A batch that only continues its stream's open block is held and fed with the ones after it when
        the block completes (:meth:`_Stream.continues`): the same counts, sums and models as batch by batch,
        at one feed per block instead of one per batch, and the model as soon as the block's last batch
        arrives. Until then the stream's status lags by the held batches: :meth:`flush` feeds them."""
        stream = self._streams.get((header.vehicle, header.actuator))
        if stream is not None and stream.continues(header, len(payload)):
            return self._fed(stream.feed_held()) if stream.hold(header, payload, now) else []
        out = self.flush(header.vehicle, header.actuator)
        batch = SampleBatch.join(((header, payload),))
        return [*out, (batch, self.on_batch(batch, now))]

    def flush(self, vehicle: str, actuator: str) -> list[tuple[SampleBatch, BatchResult]]:
        """Feed the batches a stream holds (:meth:`offer`), as :meth:`offer` returns them."""
        stream = self._streams.get((vehicle, actuator))
        return [] if stream is None else self._fed(stream.feed_held())

    @staticmethod
    def _fed(fed) -> list[tuple[SampleBatch, BatchResult]]:
        return [(batch, BatchResult(tuple(models), rejected=rejected, batches=batch.batches))
                for batch, models, rejected in fed]

    def collect(self, now: float) -> tuple[ModelUpdate, ...]:
        """Models of the judgements a judge executor has finished since the last call: each such stream's
        latest window republished with the new verdict (``republished`` in its counters). Call it often
        (the service does between batches); with an inline judge there is never anything."""
        out, sched = [], self._scheduler
        while sched.finished:
            stream = self._streams.get(sched.finished.popleft())
            update = None if stream is None else stream.republish(now)
            if update is not None:
                out.append(update)
        running = self._streams.get(sched.running)
        if running is None or running.job is None:
            sched.running = None
        while sched.running is None:
            key = sched.next(searches=self.search_budget.available(now))
            if key is None:
                break
            stream = self._streams.get(key)
            if stream is not None:
                stream.dispatch(now)
                if stream.job is not None:
                    sched.running = key
        return tuple(out)

    def _admit(self, key: tuple[str, str], batch: SampleBatch) -> tuple[_Stream | None, str]:
        """A new stream within the limits, or ``None`` and why (one of :data:`STREAM_REFUSALS`)."""
        if len(self._streams) >= self.config.max_streams:
            return None, "too_many_streams"
        stream = _Stream(batch, self.config, self.search_budget, self.judge, self._scheduler)
        budget = self.budget(stream)
        if budget > self.config.limits.stream_bytes:
            return None, "stream_too_large"
        if self.bytes_budgeted + budget > self.config.limits.total_bytes:
            return None, "service_full"
        self._streams[key], self._budgets[key] = stream, budget
        self._actuators.setdefault(key[0], set()).add(key[1])
        return stream, ""

    def streams(self) -> list[tuple[str, str]]:
        return sorted(self._streams)

    def streams_of(self, vehicle: str) -> list[tuple[str, str]]:
        """The streams of one vehicle (a vehicle's bundle counts for each: docs/contracts.md, "Vehicle bundles")."""
        return [(vehicle, a) for a in sorted(self._actuators.get(vehicle, ()))]

    def judgement_lag(self) -> "JudgementLag":
        """How far the judgements trail the models, over the streams that have published one."""
        ages = [a for a in (s.judgement_age() for s in self._streams.values()) if a is not None]
        limit = self.config.window_blocks or self.config.judge_every
        return JudgementLag(len(ages), sum(a > limit for a in ages), max(ages, default=0), limit)

    def status(self, vehicle: str, actuator: str) -> StreamStatus | None:
        stream = self._streams.get((vehicle, actuator))
        return None if stream is None else stream.status()
