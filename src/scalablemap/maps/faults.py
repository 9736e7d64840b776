"""Named fault points of `map build`, for the crash-safety tests (off unless the environment asks).

`SCALABLEMAP_MAP_FAULT=<point>` kills the process with SIGKILL when it reaches that point: `read` (reading the
label files), `align`, `tiles` (tracing the tiles), `write` (the map written to its temporary file, not yet
renamed), or, on Ray, `ray-read` / `ray-tile` inside a worker task. With `SCALABLEMAP_MAP_FAULT_ONCE=<file>` the
fault fires only in the process that first creates that file (one lost Ray worker, then the retry runs).
"""

from __future__ import annotations

import os
import signal

ENV = "SCALABLEMAP_MAP_FAULT"
ONCE_ENV = "SCALABLEMAP_MAP_FAULT_ONCE"
POINTS = ("read", "align", "tiles", "write", "ray-read", "ray-tile")


def fault_point(name: str) -> None:
    """SIGKILL this process when the environment names this point (see the module docstring)."""
    if os.environ.get(ENV) != name:
        return
    once = os.environ.get(ONCE_ENV)
    if once:
        try:
            os.close(os.open(once, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
        except FileExistsError:
            return
    os.kill(os.getpid(), signal.SIGKILL)
