"""OpenBLAS, numpy's linear algebra: how many threads it runs.

Read once, when numpy loads: call before anything imports numpy. ``servoid serve`` runs one thread
per process — its matrices are small and many (a thread pool costs more than it saves there), and a
second BLAS thread would take the core of the other shard (docs/resources.md, "Time").
"""

from __future__ import annotations

import os


def single_threaded() -> None:
    """One BLAS thread for this process and its children, unless the user set a count."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
