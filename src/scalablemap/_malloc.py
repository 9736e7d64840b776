"""glibc allocator tuning for CPU inference and training (no effect elsewhere).

PyTorch's CPU kernels allocate and free multi-megabyte activation buffers on every forward pass. With glibc's
defaults those buffers fall above the dynamic mmap threshold or get trimmed back to the OS, so every pass pays
fresh page faults (the kernel zeroes each page). Raising the mmap threshold to its maximum (32 MiB) and the trim
threshold keeps freed buffers in the heap for the next pass. This is what TorchServe and Intel's guides do
with jemalloc/tcmalloc; mallopt gets most of it without an extra library. Set SCALABLEMAP_MALLOC_TUNING=0 to
disable. Called once, before torch allocates, by the `scalablemap` command line.

The high trim threshold also means glibc never gives freed heap memory back on its own: a service that once
held a large upload would keep that RSS for good. `trim()` (glibc's `malloc_trim(0)`) returns the free pages
of every arena to the OS; the service calls it after large requests, at most once a second, in a background
thread (service/runtime.py `MemoryTrimmer`), so RSS follows the memory in use while the forward pass still
reuses its buffers between trims.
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
_libc = None


def _glibc():
    """glibc through ctypes, or None (not Linux, not glibc)."""
    global _libc
    if _libc is None:
        if not sys.platform.startswith("linux"):
            _libc = False
        else:
            try:
                lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
                _libc = lib if hasattr(lib, "mallopt") and hasattr(lib, "malloc_trim") else False
            except OSError:
                _libc = False
    return _libc or None


def tune_malloc() -> bool:
    """Apply the tuning once; returns True when glibc accepted it."""
    global _done
    if _done:
        return True
    if os.environ.get("SCALABLEMAP_MALLOC_TUNING", "1") in ("0", "false", "no") or not sys.platform.startswith("linux"):
        return False
    libc = _glibc()
    if libc is None:  # not glibc (musl, macOS): nothing to do
        return False
    ok = bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    _done = ok
    return ok


def trim() -> bool:
    """Return the free memory of every malloc arena to the OS (glibc `malloc_trim(0)`); True when some was.
    False without glibc (nothing done). Independent of the tuning: it runs whenever glibc is there."""
    libc = _glibc()
    if libc is None:
        return False
    return bool(libc.malloc_trim(0))
