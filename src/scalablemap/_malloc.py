"""glibc allocator tuning for CPU inference and training (no effect elsewhere).

PyTorch's CPU kernels allocate and free multi-megabyte activation buffers on every forward pass. With glibc's
defaults those buffers fall above the dynamic mmap threshold or get trimmed back to the OS, so every pass pays
fresh page faults (the kernel zeroes each page). Raising the mmap threshold to its maximum (32 MiB) and the trim
threshold keeps freed buffers in the heap for the next pass. This is what TorchServe and Intel's guides do
with jemalloc/tcmalloc; mallopt gets most of it without an extra library. Set SCALABLEMAP_MALLOC_TUNING=0 to
disable. Called once, before torch allocates, by the `scalablemap` command line.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's maximum on 64-bit
TRIM_THRESHOLD = 1024 * 1024 * 1024

_done = False


def tune_malloc() -> bool:
    """Apply the tuning once; returns True when glibc accepted it."""
    global _done
    if _done:
        return True
    if os.environ.get("SCALABLEMAP_MALLOC_TUNING", "1") in ("0", "false", "no") or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
            libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD)
        )
    except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to do
        return False
    _done = ok
    return ok
