"""The hygiene gate: ruff's linter and formatter are clean over the whole tree (configured in pyproject.toml).

It runs inside the README's test command, so CI (`.ci/run`) fails on a lint error or an unformatted file.
Fix with `ruff check --fix .` and `ruff format .`.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _ruff(*args: str) -> subprocess.CompletedProcess:
    try:
        import ruff  # noqa: F401  (the dev extra installs it)
    except ImportError:
        pytest.fail("ruff is not installed: pip install -c constraints.txt -e '.[dev]'")
    return subprocess.run([sys.executable, "-m", "ruff", *args], cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_ruff_check_is_clean():
    res = _ruff("check", "--no-cache", "--output-format", "concise", ".")
    assert res.returncode == 0, res.stdout[-6000:] + res.stderr[-2000:]


def test_ruff_format_is_clean():
    res = _ruff("format", "--no-cache", "--check", ".")
    assert res.returncode == 0, res.stdout[-6000:] + res.stderr[-2000:]
