"""The judge process of ``servoid serve`` (``--judge process``, the default): where the service's
judgements and structure searches run, beside the worker that takes batches.

A judgement costs tens of milliseconds and a structure search over a hundred (docs/resources.md, "Time");
in the worker, every other stream's batches and models would queue behind it. In one child process at
a lower priority (niceness :data:`NICENESS`) the worker preempts it whenever batches arrive, and the
judge has the CPU the batches leave. The worker hands it a window's frozen sums and gets the model back
(:class:`concurrent.futures.ProcessPoolExecutor`, one process); which stream it judges next, and what the
streams publish meanwhile, the pipeline decides (:mod:`servoid.service.pipeline`; docs/architecture.md,
"Judgements"). A judge that dies is replaced at the next judgement; the judgement it was running is
reported as an ``error`` model and counted (``judge_errors``).
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import Executor, ProcessPoolExecutor

from servoid.edge.process import die_with_parent

#: Niceness added in the judge process: its share of a busy core against the worker's is about 1:10.
NICENESS = 10


def _start_judge() -> None:
    die_with_parent()
    os.nice(NICENESS)


class JudgeProcess(Executor):
    """One judge process (:meth:`start`, or at the first judgement), started again when it died."""

    def __init__(self) -> None:
        self._pool: ProcessPoolExecutor | None = None

    def _new(self) -> ProcessPoolExecutor:
        # spawn, not fork: the service process runs zenoh's threads
        return ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_start_judge)

    def start(self) -> None:
        """Start the process now rather than at the first judgement (it takes a second to import)."""
        self.submit(os.getpid)

    def submit(self, fn, /, *args, **kwargs):
        if self._pool is None:
            self._pool = self._new()
        try:
            return self._pool.submit(fn, *args, **kwargs)
        except RuntimeError:  # BrokenProcessPool: the judge died (killed, out of memory); start another
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new()
            return self._pool.submit(fn, *args, **kwargs)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = True) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=wait, cancel_futures=cancel_futures)
            self._pool = None

