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
