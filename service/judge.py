"""The judge process of ``servoid serve`` (``--judge process``, the default): where the service's
judgements and structure searches run, beside the worker that takes batches.

A judgement costs tens of milliseconds and a structure search over a hundred (docs/resources.md, "Time");
in the worker, every other stream's batches and models would queue behind it. In one child process at
a lower priority (niceness :data:`NICENESS`) the worker preempts it whenever batches arrive, and the
judge has the CPU the batches leave. The worker hands it a window's frozen sums and gets the model back
(:class:`concurrent.futures.ProcessPoolExecutor`, one process); which stream it judges next, and what the
streams publish meanwhile, the pipeline decides (:mod:`servoid.service.pipeline`; docs/architecture.md,
"Judgements"). A judge that dies is replaced at the next judgement; the judgement it was running is
reported as an ``error`` model and counted (``judge_errors``). At a stop the judgement under way is
abandoned, not awaited: its model could not be published any more, and a judgement can take seconds on a
loaded machine (or the judge may still be importing, right after the start).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from concurrent.futures import Executor, ProcessPoolExecutor

from servoid.edge.process import die_with_parent

#: Niceness added in the judge process: its share of a busy core against the worker's is about 1:10.
NICENESS = 10


#: Seconds a stopping service waits for its terminated judge to end.
STOP_TIMEOUT_S = 5.0


def _warm_kernels() -> float:
    """In the judge process: compile or load the fit kernels (imported here, so that the service process, which
    only pickles a reference to this function, never loads numba)."""
    from servoid.core.kernels import warm

    return warm()


def _start_judge(service: int) -> None:
    die_with_parent()
    if os.getppid() != service:  # the service died while this process was starting: nobody would stop it
        os._exit(0)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the service stops it
    os.nice(NICENESS)


class JudgeProcess(Executor):
    """One judge process (:meth:`start`, or at the first judgement), started again when it died."""

    def __init__(self) -> None:
        self._pool: ProcessPoolExecutor | None = None

    def _new(self) -> ProcessPoolExecutor:
        # spawn, not fork: the service process runs zenoh's threads
        return ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_start_judge, initargs=(os.getpid(),))

    def start(self) -> None:
        """Start the process now rather than at the first judgement: it takes a second to import, and to load
        the compiled fit kernels (≈ 20 s to compile them on the first run after an install)."""
        self.submit(_warm_kernels)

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
        """Stop the judge now: queued judgements are cancelled and the one under way is abandoned (its
        future fails with ``BrokenProcessPool``). ``wait``: until the process has ended (at most
        :data:`STOP_TIMEOUT_S`)."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        # No public handle on the pool's process or its manager thread. The thread must be joined here:
        # ``shutdown(wait=False)`` forgets it, and one still closing its wakeup pipe when the interpreter
        # exits races concurrent.futures' exit hook into "OSError: Bad file descriptor" on stderr. It ends
        # once the process has; not ``is_alive()``: the thread reaps the process too, and the loser of
        # that race sees a dead process as alive.
        processes = list((getattr(pool, "_processes", None) or {}).values())
        manager = getattr(pool, "_executor_manager_thread", None)
        pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            process.terminate()
        if wait:
            for process in processes:
                process.join(STOP_TIMEOUT_S)
            if manager is not None:
                manager.join(STOP_TIMEOUT_S)

