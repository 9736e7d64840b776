"""Allocator tuning: applied on glibc, switchable off, harmless to call twice."""

import subprocess
import sys

import pytest


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_tune_malloc_applies_once_and_can_be_disabled():
    code = "from scalablemap._malloc import tune_malloc; print(tune_malloc(), tune_malloc())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() in (["True", "True"], ["False", "False"])  # False only on a non-glibc libc
    off = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        env={"SCALABLEMAP_MALLOC_TUNING": "0", "PATH": "/usr/bin:/bin"},
    )
    assert off.stdout.split() == ["False", "False"]


_TRIM_CODE = """
import ctypes, json
from scalablemap._malloc import trim, tune_malloc

def rss():
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) * 1024 for l in f if l.startswith("VmRSS:"))

tuned = tune_malloc()
base = rss()
blocks = [ctypes.create_string_buffer(1024 * 1024) for _ in range(300)]  # 300 MiB from the heap (< mmap threshold)
for b in blocks:
    ctypes.memset(b, 1, len(b))
held = rss()
del blocks, b
freed = rss()
ok = trim()
print(json.dumps({"tuned": tuned, "base": base, "held": held, "freed": freed, "trimmed": rss(), "ok": ok}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_trim_gives_freed_heap_memory_back():
    """With the tuning's 1 GiB trim threshold, freed heap memory stays resident; trim() returns it to the OS."""
    import json

    out = subprocess.run([sys.executable, "-c", _TRIM_CODE], capture_output=True, text=True, check=True)
    r = json.loads(out.stdout)
    if not r["tuned"]:
        pytest.skip("not glibc")
    mib = 1024 * 1024
    assert r["held"] - r["base"] > 250 * mib, r
    assert r["freed"] - r["base"] > 250 * mib, r  # the tuning keeps it: RSS stays at the high-water mark
    assert r["ok"] is True
    assert r["trimmed"] - r["base"] < 50 * mib, r  # given back
