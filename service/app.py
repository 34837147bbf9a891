"""``servoid serve`` — the identification service on zenoh.

Embedded default: a zenoh **peer** listening on ``tcp/127.0.0.1:7447`` (drivers and clients
connect to it; no router to install), scouting off. The service

* subscribes to ``servoid/<vehicle>/<actuator>/samples`` under ``--keys``; zenoh callbacks only
  enqueue (bounded queue, overflow counted) and one worker decodes and identifies;
* publishes each model (``servoid.model/1`` with ``vehicle``, ``actuator``, ``window``, plus
  ``identified_at`` [unix s] and ``service``) on ``…/model`` and answers ``get`` there with the
  latest one (``?status=ok``: the latest ``ok`` one); health JSON (``servoid.status/1``: the
  pipeline's counters, ``decode_errors``, ``queue_drops``, ``latency_ms`` receive-to-publish) on
  ``…/status`` with every model and at most once a second otherwise;
* holds the liveliness token ``servoid/@live/service/<id>``;
* persists the latest models in ``--state-dir`` and serves them again at once after a restart;
* records to rerun (``--rrd``, ``--rerun-connect``) when asked.

A bad batch (undecodable, or naming another stream than its key) is counted, never fatal; an
unwritable state dir or recording is reported on stderr and the service keeps serving.
SIGINT/SIGTERM flush the recording and exit 0.
"""

from __future__ import annotations

import faulthandler
import json
import logging
import math
import signal
import sys
import threading
import time
from collections import Counter, deque
from typing import TextIO

import zenoh

from servoid.core.errors import DataShapeError, UsageError
from servoid.core.model import Model
from servoid.core.wire import (BUNDLE_CHUNK, MODEL_KEYS, SAMPLES_KEYS, DecodeError, StreamStatus, bundle_key,
                               bundle_parts, bundle_subscriptions, bundle_vehicle, liveliness_key, model_key,
                               parse_stream_key, peek, samples_key, status_key)
from servoid.edge.bus import endpoints, make_config, open_session, threads_said
from servoid.edge.cli import silence_broken_stdout, stop_on_signals, usage_failure

from servoid.service.config import ServeConfig, from_args
from servoid.service.judge import JudgeProcess
from servoid.service.pipeline import JudgementLag, ModelUpdate, Pipeline
from servoid.service.state import ModelStore, StateError
from servoid.service.workers import run_workers

log = logging.getLogger(__name__)
_BUNDLE_END = f"/{BUNDLE_CHUNK}/samples"

#: Worker sleep when the queue is empty: while batches flow / after a quiet second [s].
POLL_ACTIVE_S = 0.001
POLL_IDLE_S = 0.02
#: Distinct keys counted individually (drops, decode errors); beyond, they are counted as "other".
MAX_COUNTED_KEYS = 4096
PROG = "servoid serve"
#: At most one "the judge is behind" line per this long [s]: a service past its judge's capacity says so.
JUDGE_LAG_LOG_S = 30.0


def judgement_lag_line(lag: JudgementLag) -> str | None:
    """The warning for streams whose models rest on judgements more than a window old, or ``None``."""
    if not lag.behind:
        return None
    return (f"the judge is behind: {lag.summary}, a window being {lag.limit} updates: their models are tracked or "
            f"carried, not judged afresh — the judge has more streams than it can judge in time; give this service "
            f"fewer (shards: --workers N, or services with their own --keys) or a longer --update-s")


class _BoundedCounter:
    """Thread-safe per-key counts with a bounded number of keys."""

    def __init__(self):
        self._counts: Counter = Counter()
        self._lock = threading.Lock()
        self.total = 0

    def add(self, key, n: int = 1) -> None:
        with self._lock:
            if key not in self._counts and len(self._counts) >= MAX_COUNTED_KEYS:
                key = "other"
            self._counts[key] += n
            self.total += n

    def get(self, key) -> int:
        with self._lock:
            return self._counts.get(key, 0)

    def items(self) -> list:
        with self._lock:
            return list(self._counts.items())


class _BatchQueue:
    """Bounded hand-over of received batches from zenoh callbacks to the worker: at most ``maxsize``
    batches and ``max_bytes`` bytes of payload wait.

    A deque: the callback's append takes no lock and wakes nobody; the worker polls, sleeping
    :data:`POLL_ACTIVE_S` when empty (a thread wake-up per batch would cost more than the batch
    itself at thousands of batches per second) and :data:`POLL_IDLE_S` after a quiet second. The
    byte count is updated by both threads without a lock: it may be off by a batch or two, never
    by more (CPython's ``+=`` on an attribute is not atomic, but each side only adds its own).
    """

    def __init__(self, maxsize: int, max_bytes: int):
        self.maxsize, self.max_bytes = maxsize, max_bytes
        self._items: deque = deque()
        self._in = 0  # bytes ever queued (callback thread)
        self._out = 0  # bytes ever taken (worker thread)

    @property
    def bytes(self) -> int:
        return self._in - self._out

    def offer(self, item, size: int) -> bool:
        """Append unless full (``False``: the caller counts the drop)."""
        if len(self._items) >= self.maxsize or self.bytes + size > self.max_bytes:
            return False
        self._in += size
        self._items.append((item, size))
        return True

    def take(self):
        try:
            item, size = self._items.popleft()
        except IndexError:
            return None
        self._out += size
        return item

    def drain(self) -> list:
        """Everything still waiting (at shutdown: counted, never silently lost)."""
        out = []
        while (item := self.take()) is not None:
            out.append(item)
        return out


class _KindLog:
    """One log line per kind of rejection per interval, with the count since the last line."""

    def __init__(self, interval_s: float = 10.0):
        self.interval_s = interval_s
        self._pending: Counter = Counter()
        self._next = 0.0

    def add(self, kind: str, where: str) -> None:
        self._pending[(kind, where)] += 1

    def flush(self, now: float, *, force: bool = False) -> None:
        if not self._pending or (now < self._next and not force):
            return
        by_kind: dict[str, list] = {}
        for (kind, where), n in sorted(self._pending.items()):
            by_kind.setdefault(kind, []).append((where, n))
        for kind, rows in by_kind.items():
            total = sum(n for _, n in rows)
            shown = ", ".join(f"{w} ×{n}" for w, n in rows[:3]) + (" …" if len(rows) > 3 else "")
            log.warning("rejected %d batch(es): %s (%s)", total, kind, shown)
        self._pending.clear()
        self._next = now + self.interval_s


class _ModelTable:
    """Latest model JSON per model key, read by the queryable (zenoh thread), written by the worker."""

    def __init__(self):
        self._rows: dict[str, tuple[zenoh.KeyExpr, str]] = {}
        self._lock = threading.Lock()

    def set(self, key: str, body: str) -> None:
        with self._lock:
            self._rows[key] = (zenoh.KeyExpr(key), body)

    def matching(self, expr: zenoh.KeyExpr) -> list[tuple[str, str]]:
        with self._lock:
            rows = list(self._rows.items())
        return [(key, body) for key, (kexpr, body) in rows if kexpr.intersects(expr)]

    def __len__(self) -> int:
        return len(self._rows)


class Service:
    """One running service: zenoh session and declarations, pipeline, state, recording.

    Use as a context manager; :meth:`run` works until ``stop`` is set.
    """

    def __init__(self, config: ServeConfig, *, out: TextIO = sys.stdout, err: TextIO = sys.stderr):
        self.config = config
        self.out, self.err = out, err
        # A shard subscribes to its own expressions; a --keys narrower than everything then filters them.
        # --keys narrower than everything filters a vehicle's bundle batch by batch (a bundle is subscribed to by its
        # vehicle alone), and a shard's batches (a shard subscribes to its own expressions)
        self._bundle_keys = None if config.keys in ("servoid/**", SAMPLES_KEYS) else zenoh.KeyExpr(config.keys)
        self._keys = None if config.shard is None else self._bundle_keys
        self.judge = JudgeProcess() if config.judge == "process" else None
        self.pipeline = Pipeline(config.pipeline, judge=self.judge)
        self._queue = _BatchQueue(config.queue_size, config.queue_bytes)
        self.rejections = _BoundedCounter()  # by (kind, vehicle/actuator): oversized payloads, limits
        self._kind_log = _KindLog()
        self.drops = _BoundedCounter()
        self.decode_errors = _BoundedCounter()
        self.latest, self.latest_ok = _ModelTable(), _ModelTable()
        self.store: ModelStore | None = None
        self._persisted: dict[tuple[str, str], tuple] = {}  # each stream's verdict last written (_persist)
        self.recorder = None
        self.session: zenoh.Session | None = None
        self._subscribers: list = []
        self._declared: list = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._dirty: set[tuple[str, str]] = set()  # streams whose status changed since they last put one
        self._status_at: dict[tuple[str, str], float] = {}  # when each stream last put its status (monotonic)
        self._latency_ms: dict[tuple[str, str], tuple[float, float]] = {}
        self.batches = 0
        self.models = 0
        self.internal_errors = 0
        self.unprocessed = 0
        self._state_errors = 0

    # --- setup ---------------------------------------------------------------------------------
    def _say(self, text: str) -> None:
        print(f"{PROG}: {text}", file=self.out, flush=True)

    def _complain(self, text: str) -> None:
        print(f"{PROG}: {text}", file=self.err, flush=True)

    def __enter__(self) -> "Service":
        try:
            self._start()
        except BaseException:  # a broken stdout, a bad state dir, SIGTERM: nothing may stay open
            self._abandon()
            raise
        return self

    def _start(self) -> None:
        cfg = self.config
        zconf = make_config(mode=cfg.zenoh_mode, listen=cfg.listen, connect=cfg.connect, config_file=cfg.zenoh_config)
        self._open_state()
        self._open_recording()  # before the subscriber: the first batches are recorded too
        if self.judge is None:  # judging inline: the fit kernels before the first batch, not inside its model
            from servoid.core.kernels import warm  # only here: a service whose judge is a process never loads numba

            notice = threading.Timer(2.0, self._say, ["compiling the fit kernels (once per install, ≈ 20 s)"])
            notice.start()
            seconds = warm()
            notice.cancel()
            if seconds > 2.0:
                self._say(f"compiled the fit kernels in {seconds:.0f} s (numba caches them for later runs)")
        self.session = s = open_session(zconf)
        self._subscribers = [s.declare_subscriber(keys, self._on_sample, allowed_origin=zenoh.Locality.REMOTE)
                             for keys in (*cfg.subscriptions, *bundle_subscriptions(cfg.subscriptions))]
        self._declared = [
            s.declare_queryable(MODEL_KEYS, self._on_query, complete=False),
            s.liveliness().declare_token(liveliness_key("service", cfg.service_id)),
        ]
        mode = json.loads(zconf.get_json("mode"))
        listening, connecting = endpoints(zconf, "listen"), endpoints(zconf, "connect")
        self._say(f"zenoh {mode} listening on {', '.join(listening) or 'nothing'}"
                  + (f", connecting to {', '.join(connecting)}" if connecting else "")
                  + f" (multicast scouting off, {threads_said()})")
        shard = "" if cfg.shard is None else f", shard {cfg.shard[0]}/{cfg.shard[1]} (vehicles by their last character)"
        self._say(f"samples from {cfg.keys}{shard} (…/samples, and vehicles' bundles on servoid/<vehicle>/"
                  f"{BUNDLE_CHUNK}/samples); models on servoid/<vehicle>/<actuator>/model "
                  f"(put + get), health on …/status; liveliness {liveliness_key('service', cfg.service_id)}")
        self._say(_describe_pipeline(cfg))
        if self.judge is not None:
            self.judge.start()

    def _abandon(self) -> None:
        """Undo a half-done ``__enter__`` (declarations go with the session)."""
        if self.store is not None:
            self.store.close()
        if self.judge is not None:
            self.judge.shutdown()
        if self.session is not None:
            self.session.close()
            self.session = None
        if self.recorder is not None:
            try:
                self.recorder.close()
            except Exception as error:
                log.warning("closing the recording failed: %s", error)

    def _open_state(self) -> None:
        if self.config.state_dir is None:
            self._say("state: not persisted (no --state-dir)")
            return
        try:
            self.store = ModelStore(self.config.state_dir, on_error=self._state_failed)
        except StateError as exc:
            self._complain(f"error: {exc}; models will not be persisted")
            return
        for stored in self.store.load():
            key = model_key(stored.vehicle, stored.actuator)
            (self.latest_ok if stored.ok_only else self.latest).set(key, stored.body)
        self._say(f"state: writing latest models to {self.store.root} ({len(self.latest)} restored, served now)")

    def _open_recording(self) -> None:
        cfg = self.config
        if cfg.rrd is None and cfg.rerun_connect is None:
            self._say("recording: off (no --rrd / --rerun-connect)")
            return
        from servoid.service import viz

        file = None if cfg.rrd is None else viz.RecordingFile(cfg.rrd, cfg.rrd_segment_bytes, cfg.rerun_connect)
        try:
            rec = viz.open_service_recording(rrd=cfg.rrd, connect_url=cfg.rerun_connect,
                                     recording_id=f"{cfg.service_id}-{int(time.time())}")
            earlier = file.remove_earlier_segments() if file is not None else []
            self.recorder = viz.Recorder(rec, display_hz=cfg.display_hz, streams=list(cfg.actuators),
                                         truths=dict(cfg.truths), file=file)
        except (viz.RecordingError, OSError, ValueError) as exc:
            self._complain(f"error: {exc}; continuing without a recording")
            return
        if earlier:  # their run's first file was just replaced: they would open as a stray second recording
            self._say(f"recording: removed {len(earlier)} segment(s) of an earlier run ({earlier[0].name} …)")
        where = [f"file {cfg.rrd}"] if cfg.rrd else []
        if file is not None and file.segment_bytes is not None:
            where[0] += f" (then {file.next_path.name}, … every {file.segment_bytes / (1 << 20):g} MiB)"
        where += [f"viewer {cfg.rerun_connect}"] if cfg.rerun_connect else []
        self._say(f"recording: rerun to {' and '.join(where)}")

    def __exit__(self, *exc) -> None:
        for sub in self._subscribers:  # first: no new batches while shutting down
            sub.undeclare()
        if self.recorder is not None:
            try:
                self.recorder.close()
            except Exception as error:  # a viewer gone away must not turn a clean stop into a crash
                self._complain(f"error: flushing the recording failed: {error}")
        if self.store is not None:
            self.store.close()  # the deferred writes: a clean stop leaves every stream's latest model on disk
        for decl in self._declared:
            decl.undeclare()
        for pub in self._publishers.values():
            pub.undeclare()
        if self.session is not None:
            self.session.close()
        if self.judge is not None:
            self.judge.shutdown()  # the judgement under way is abandoned, not awaited (service/judge.py)
        by_kind = Counter()
        for key, n in self.rejections.items():
            by_kind[key[0] if isinstance(key, tuple) else key] += n  # "other": past the counted keys
        rejected = ", ".join(f"{kind} {n}" for kind, n in sorted(by_kind.items()))
        self._say(f"stopped: {self.batches} batches, {self.models} models, {self.decode_errors.total} decode "
                  f"errors, {self.drops.total} queue drops"
                  + (f" ({self.unprocessed} still queued at the stop)" if self.unprocessed else "")
                  + (f", {self.rejections.total} rejected by limits ({rejected})" if self.rejections.total else "")
                  + (f", {self.internal_errors} internal errors (see the log)" if self.internal_errors else "")
                  + (f", {lag.summary}" if (lag := self.pipeline.judgement_lag()).behind else ""))

    # --- zenoh callbacks (short: enqueue or read a table) ----------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if not key.endswith("/samples") or (self._keys is not None and not key.endswith(_BUNDLE_END)
                                            and not self._keys.intersects(sample.key_expr)):
            return
        size = len(sample.payload)
        if size > self.config.max_payload_bytes:  # refused before it is copied or queued
            self.rejections.add(("too_large", key))
            self._kind_log.add("too_large", key)
            return
        if not self._queue.offer((key, sample.payload.to_bytes(), time.time()), size):
            self.drops.add(key)

    def _on_query(self, query: zenoh.Query) -> None:
        table = self.latest_ok if query.parameters.get("status") == "ok" else self.latest
        for key, body in table.matching(query.key_expr):
            query.reply(key, body, encoding=zenoh.Encoding.APPLICATION_JSON)

    # --- worker ----------------------------------------------------------------------------------
    def run(self, stop: threading.Event, ready: threading.Event | None = None) -> None:
        """Process batches until ``stop`` is set."""
        self._say(f"ready (service id {self.config.service_id})")
        if ready is not None:
            ready.set()
        period = self.config.status_period_s
        next_status = last_item = time.monotonic()
        next_lag = next_status + JUDGE_LAG_LOG_S
        while not stop.is_set():
            item = self._queue.take()
            now = time.monotonic()
            if item is None:
                stop.wait(POLL_ACTIVE_S if now - last_item < 1.0 else POLL_IDLE_S)
            else:
                last_item = now
                try:
                    self._handle(*item)
                except Exception as exc:  # one bad batch or a bug must not stop the service
                    self._internal_error(exc, item[0])
            try:
                self._publish_judged()
            except Exception as exc:  # as for a batch
                self._internal_error(exc, "the judge's models")
            if now >= next_status:
                self._publish_dirty_statuses()
                self._kind_log.flush(now)
                next_status = now + period
            if now >= next_lag:
                line = judgement_lag_line(self.pipeline.judgement_lag())
                if line is not None:
                    log.warning(line)
                next_lag = now + JUDGE_LAG_LOG_S
        self._publish_dirty_statuses(every=True)  # what streams hold is fed, and their last counts said, at a stop
        for key, _, _ in self._queue.drain():  # arrived but never taken: counted as drops
            self.drops.add(key)
            self.unprocessed += 1
        self._kind_log.flush(time.monotonic(), force=True)

    def _internal_error(self, exc: Exception, where: str) -> None:
        """Counted, never the end of the service: the first with its traceback, the rest by kind."""
        self.internal_errors += 1
        if self.internal_errors == 1:
            log.exception("internal error (%s)", where)
        self._kind_log.add(f"internal error ({type(exc).__name__})", where)

    def _handle(self, key: str, payload: bytes, received: float) -> None:
        vehicle = bundle_vehicle(key) if key.endswith(_BUNDLE_END) else None
        if vehicle is None:
            self._handle_batch(key, payload, received)
            return
        try:
            parts = bundle_parts(payload)
        except DecodeError as exc:
            self._count_decode_error(key, exc)
            return
        for part in parts:
            self._handle_batch(key, part, received, vehicle)

    def _handle_batch(self, key: str, payload: bytes, received: float, bundled: str | None = None) -> None:
        """One batch that arrived on ``key``, alone or in the bundle of vehicle ``bundled``."""
        try:
            header = peek(payload)
            if bundled is None and key != f"servoid/{header.vehicle}/{header.actuator}/samples":  # names: by peek
                raise DecodeError(f"batch names {header.vehicle}/{header.actuator} but arrived on {key}")
            elif bundled is not None and header.vehicle != bundled:
                raise DecodeError(f"batch names {header.vehicle}/{header.actuator} but arrived in {key}")
        except DecodeError as exc:
            self._count_decode_error(key, exc)
            return
        if bundled is not None:
            key = samples_key(header.vehicle, header.actuator)
            if self._bundle_keys is not None and not self._bundle_keys.intersects(key):
                return  # not a stream of this service: a bundle is subscribed to by its vehicle alone
        self.batches += 1
        fed = self.pipeline.offer(header, payload, now=received)
        if fed:
            self._took(key, fed)
        else:  # held: the stream's status has changed all the same
            self._dirty.add((header.vehicle, header.actuator))

    def _took(self, key: str, fed) -> None:
        """Count and publish what the pipeline made of the batches it fed (:meth:`Pipeline.offer`)."""
        for batch, result in fed:
            vehicle, actuator = batch.vehicle, batch.actuator
            if not result.accepted or result.rejected:
                kind = result.refused or result.rejected
                self.rejections.add((kind, key), result.batches)
                self._kind_log.add(kind, f"{vehicle}/{actuator}")
            if not result.accepted:
                continue
            self._dirty.add((vehicle, actuator))
            self.models += len(result.models)
            self._publish_updates(result.models, lambda b=batch: self._record(lambda rec: rec.on_batch(b)))

    def _publish_judged(self) -> None:
        """The models of judgements the judge process has finished (:meth:`Pipeline.collect`)."""
        if self.judge is None:
            return
        for update in self.pipeline.collect(now=time.time()):
            self._publish_updates((update,))  # not in ``models`` (one per window): the statuses count them

    def _publish_updates(self, updates, record_batch=None) -> None:
        """Persist and put each model, put the stream's status, then record them (the batch first, if any)."""
        for update in updates:
            self._publish_model(update)
        for stream in dict.fromkeys((u.vehicle, u.actuator) for u in updates):
            self._feed_held(stream)  # a republished model may come while batches are held: the status counts them
            self._publish_status(self.pipeline.status(*stream))
        if record_batch is not None:
            record_batch()
        for update in updates:
            self._record(lambda rec, u=update: rec.on_model(u))

    def _count_decode_error(self, key: str, exc: DecodeError) -> None:
        vehicle = bundle_vehicle(key)
        if vehicle is not None:  # a bundle, or a batch inside one: counted for the vehicle's streams
            self.decode_errors.add((vehicle, BUNDLE_CHUNK))
            self._dirty.update(self.pipeline.streams_of(vehicle))
            self._kind_log.add("undecodable", key)
            log.debug("decode error on %s: %s", key, exc)
            return
        try:
            vehicle, actuator, _ = parse_stream_key(key)
        except DataShapeError:  # a key no stream can have: counted, not attributed
            self.decode_errors.add("unknown")
            return
        self.decode_errors.add((vehicle, actuator))
        if self.pipeline.status(vehicle, actuator) is not None:  # only a known stream has a status to update
            self._dirty.add((vehicle, actuator))
        self._kind_log.add("undecodable", f"{vehicle}/{actuator}")
        log.debug("decode error on %s: %s", key, exc)

    def _publisher(self, key: str, *, reliable: bool) -> zenoh.Publisher:
        """Models block rather than drop under congestion (zenoh's default drops); health may drop."""
        pub = self._publishers.get(key)
        if pub is None:
            congestion = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
            pub = self._publishers[key] = self.session.declare_publisher(
                key, encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=congestion)
        return pub

    def _publish_model(self, update: ModelUpdate) -> None:
        key = model_key(update.vehicle, update.actuator)
        body = update.to_json(identified_at=time.time(), service=self.config.service_id)
        self.latest.set(key, body)
        if update.model.ok:
            self.latest_ok.set(key, body)
        self._persist(update, body)  # before the put: a model a client saw survives a SIGKILL right after
        self._publisher(key, reliable=True).put(body)
        latency = 1e3 * (time.time() - update.host_time)
        stream = (update.vehicle, update.actuator)
        self._latency_ms[stream] = (latency, max(latency, self._latency_ms.get(stream, (0.0, 0.0))[1]))

    def _publish_status(self, status: StreamStatus) -> None:
        stream = (status.vehicle, status.actuator)
        last, worst = self._latency_ms.get(stream, (None, None))
        # a bundle of the stream's vehicle that was lost or unreadable may have held one of its batches: counted too
        bundle = bundle_key(status.vehicle)
        body = status.to_dict(decode_errors=self.decode_errors.get(stream) + self.decode_errors.get(
                                  (status.vehicle, BUNDLE_CHUNK)),
                              queue_drops=self.drops.get(samples_key(*stream)) + self.drops.get(bundle),
                              too_large=self.rejections.get(("too_large", samples_key(*stream)))
                              + self.rejections.get(("too_large", bundle)),
                              latency_ms=last, latency_max_ms=worst, service=self.config.service_id,
                              time=time.time())
        self._publisher(status_key(*stream), reliable=False).put(json.dumps(body))
        self._dirty.discard(stream)
        self._status_at[stream] = time.monotonic()

    def _feed_held(self, stream: tuple[str, str]) -> None:
        self._took(samples_key(*stream), self.pipeline.flush(*stream))

    def _publish_dirty_statuses(self, *, every: bool = False) -> None:
        """Statuses of the streams that changed and have not put one for a status period (a stream that makes
        models puts its status with each), or of all that changed (``every``), after feeding what they hold:
        a status counts every batch."""
        now, period = time.monotonic(), self.config.status_period_s
        for stream in sorted(self._dirty):
            if not every and now - self._status_at.get(stream, -math.inf) < period:
                continue
            self._feed_held(stream)
            if stream not in self._dirty:  # what it held made a model, which put the status
                continue
            status = self.pipeline.status(*stream)
            if status is not None:
                self._publish_status(status)

    def _record(self, action) -> None:
        if self.recorder is None:
            return
        try:
            action(self.recorder)
        except Exception as exc:  # the recording is a by-product: never stop identifying for it
            self._complain(f"error: recording failed ({exc}); continuing without it")
            self.recorder = None

    def _persist(self, update: ModelUpdate, body: str) -> None:
        """A new verdict is written before its put; an update that repeats the stream's last written verdict
        (tracked and carried updates: the same model on a newer window) is left to the store's writer thread
        (docs/resources.md, "State directory")."""
        if self.store is None:
            return
        stream, verdict = (update.vehicle, update.actuator), _verdict(update.model)
        try:
            if self._persisted.get(stream) == verdict:
                self.store.save_later(*stream, body, ok=update.model.ok)
            else:
                self.store.save(*stream, body, ok=update.model.ok)
                self._persisted[stream] = verdict
        except OSError as exc:
            self._state_failed(exc)

    def _state_failed(self, exc: OSError) -> None:
        self._state_errors += 1
        if self._state_errors == 1 or self._state_errors % 1000 == 0:
            self._complain(f"error: cannot write the state dir ({exc}); {self._state_errors} failed writes, "
                           "still serving")


def _verdict(model: Model) -> tuple:
    """What a restart after SIGKILL must serve as it was put: the status, the message and the matrices (an update
    between two judgements repeats its judgement's, with a newer window's counts)."""
    return (model.status, model.message, *(m.tobytes() for m in (model.a, model.b, model.c, model.d)))


def _describe_pipeline(cfg: ServeConfig) -> str:
    p = cfg.pipeline
    ident = p.identification
    window = (f"sliding window {p.window_blocks * p.update_s:g} s" if p.forgetting is None
              else f"forgetting factor {p.forgetting:g} per sample")
    structure = ("order and horizon chosen from the data" if ident.order == "auto" and ident.horizon is None else
                 f"order {ident.order}, horizon {ident.horizon or 'chosen from the data'}")
    physical = "" if ident.template is None else f", physical template {ident.template}" + (
        f" ({', '.join(f'{k} = {v:g}' for k, v in ident.fixed_params)} fixed)" if ident.fixed_params else "")
    return (f"identification: {window}, update every {p.update_s:g} s of vehicle time, {structure} (searched every "
            f"{p.structure_every} updates), ok models judged every {p.judge_every} updates and tracked in between"
            f"{physical}, judgements {'in a judge process' if cfg.judge == 'process' else 'inline'}"
            + (f", {len(p.overrides)} per-actuator override(s)" if p.overrides else ""))


def run_service(config: ServeConfig, stop: threading.Event, *, ready: threading.Event | None = None,
                out: TextIO = sys.stdout, err: TextIO = sys.stderr) -> int:
    """Run the service in this thread until ``stop`` is set; returns the exit status.

    ``ready`` is set once the session and its declarations are up (for in-process callers such as
    ``servoid demo``).
    """
    try:
        with Service(config, out=out, err=err) as service:
            service.run(stop, ready)
    except UsageError as exc:  # a zenoh config file servoid will not use
        print(f"{PROG}: error: {exc}", file=err, flush=True)
        return 2
    except zenoh.ZError as exc:
        print(f"{PROG}: cannot open the zenoh session: {exc}", file=err, flush=True)
        return 1
    except BrokenPipeError:  # stdout closed (``servoid serve | head``): everything is closed already
        if out is sys.stdout:
            silence_broken_stdout()
        print(f"{PROG}: output closed; stopped", file=err, flush=True)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``servoid serve``."""
    logging.basicConfig(level=logging.WARNING, format=f"{PROG}: %(levelname)s: %(message)s")
    try:
        config = from_args(argv)
    except UsageError as exc:
        return usage_failure(PROG, exc)
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # ``kill -USR1 <pid>``: every thread's stack, on stderr
    stop = threading.Event()
    with stop_on_signals(stop):
        if config.workers:
            return run_workers(list(sys.argv[1:] if argv is None else argv), config, stop)
        return run_service(config, stop)


if __name__ == "__main__":
    raise SystemExit(main())
