"""Child processes that must not outlive their parent (the shards of ``serve --workers``, the judge process)."""

from __future__ import annotations

import ctypes
import signal


def die_with_parent() -> None:
    """In a child (a shard before exec, the judge process): SIGTERM when the parent process dies, however it
    dies (Linux ``prctl``), so that no child outlives it; elsewhere a shard stops when its stdout pipe breaks."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


_PR_SET_PDEATHSIG = 1
