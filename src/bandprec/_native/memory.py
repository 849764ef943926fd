"""The process's allocator keeps freed memory for reuse (glibc), instead of returning it to the OS.

A backward allocates and frees a few dozen arrays of 0.1–3 MB (the knot Jacobian, the band of H,
the step check's copies). glibc hands such memory back to the OS on every free, so each call faults
it in again: ≈ 4 300 page faults per B = 16, T = 225 UR10 forward + backward, 43 ms against 28 ms
without them on the development machine (docs/layer.md, "Memory"; ``python tests/test_memory.py``).
:func:`keep_freed_memory` raises glibc's thresholds (``mallopt``): allocations up to 32 MB come
from the heap (glibc's own dynamic limit) and up to 256 MB of freed heap is kept per malloc arena
(threads may have arenas of their own). It changes the whole process's allocator, so importing
bandprec does not call it: the ``bandprec`` command does, and a program of one's own calls
``bandprec.keep_freed_memory()`` once (``BANDPREC_KEEP_MEMORY=0`` makes the call do nothing); elsewhere than
glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

__all__ = ["MMAP_THRESHOLD", "TRIM_THRESHOLD", "keep_freed_memory"]

#: Allocations above this come from mmap (and go back to the OS when freed): glibc's own largest dynamic value.
MMAP_THRESHOLD = 32 * 2**20
#: Freed heap memory beyond this is returned to the OS.
TRIM_THRESHOLD = 256 * 2**20
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's malloc.h


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds (module docstring); whether it was done.

    Does nothing (returns False) with ``BANDPREC_KEEP_MEMORY=0`` or where the C library has no
    ``mallopt`` (not glibc).
    """
    if os.environ.get("BANDPREC_KEEP_MEMORY", "1").strip() == "0":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
