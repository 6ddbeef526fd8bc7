"""glibc malloc thresholds that let a registration's large temporary arrays reuse freed memory.

A registration allocates and frees many arrays of a few megabytes (the fine-matching similarities, the
refinement's window scores, the image pyramid). glibc serves allocations above its mmap threshold with fresh
pages and returns heap memory above its trim threshold to the system, so each call faults in thousands of new,
zeroed pages: on the real TUM frame 4,300 page faults a call (17 MB), 3 with the thresholds below. glibc raises both
thresholds by itself after it frees a large mapped block, but ONNX Runtime's memory arena (on:
``m23d_infer.graph.MEMORY_ARENA``) keeps the graph's blocks, so that never happens. Peak memory is unchanged
(the same arrays, reused); a process keeps up to ``2 * MMAP_THRESHOLD_BYTES`` of freed heap instead of returning it.

The first :class:`m23d_infer.Registrar` calls :func:`keep_freed_memory` once per process: Linux with glibc only, and
not when the process set ``MALLOC_MMAP_THRESHOLD_`` or ``MALLOC_TRIM_THRESHOLD_`` itself (glibc's own environment
variables win), nor after ``TUNE_MALLOC = False``. The thresholds are process-wide. ``m23d bench --mode real
--malloc off --malloc on`` measures both.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
import threading

__all__ = ["TUNE_MALLOC", "MMAP_THRESHOLD_BYTES", "keep_freed_memory"]

#: Set to False before the first Registrar to leave glibc's malloc as it is.
TUNE_MALLOC = True
#: Allocations below this are served from the heap (and a heap top up to twice this is kept when freed). Chosen by
#: page faults per call on the TUM frame: 8 MiB 2,223, 16 MiB 3, 32 and 64 MiB 2-3 (docs/BENCHMARKS.md, *Page faults*).
MMAP_THRESHOLD_BYTES = 16 << 20
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
_ENV = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")
_DONE: bool | None = None
_LOCK = threading.Lock()


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds to ``MMAP_THRESHOLD_BYTES`` and twice that, once per process.
    Returns whether the thresholds are set (False: not glibc, disabled, or the environment sets them)."""
    global _DONE
    with _LOCK:
        if _DONE is not None:
            return _DONE
        _DONE = False
        if not TUNE_MALLOC or not sys.platform.startswith("linux") or any(v in os.environ for v in _ENV):
            return False
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
        except (OSError, AttributeError):  # musl and others: no mallopt
            return False
        mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
        _DONE = bool(
            mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) and mallopt(_M_TRIM_THRESHOLD, 2 * MMAP_THRESHOLD_BYTES)
        )
        return _DONE
