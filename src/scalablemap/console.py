"""What the commands print to a person: one form for errors, and values as words rather than Python reprs.

- `error_line(command, message)`: `scalablemap COMMAND: error: MESSAGE`, the form argparse gives a usage error,
  so every mistake reads the same whether the parser or the command found it; `usage_error` prints it on
  stderr and returns the exit status 2.
- `readable(value)`: a dict as `key value, key value` (nested ones in parentheses), a list as `a, b`, a float
  as it would be typed; never `{'lat': 42.3, ...}`.
"""

from __future__ import annotations

import sys


def error_line(command: str, message: str) -> str:
    """`scalablemap COMMAND: error: MESSAGE` (`scalablemap: error: ...` for the top level, command "")."""
    prog = f"scalablemap {command}".strip()
    return f"{prog}: error: {message}"


def usage_error(command: str, message: str) -> int:
    """Print `error_line(command, message)` on stderr; 2, the exit status of a usage error."""
    print(error_line(command, message), file=sys.stderr)
    return 2


def readable(value) -> str:
    """A value in words: {'lat': 42.3365, 'lon': -71.06} -> 'lat 42.3365, lon -71.06'."""
    if isinstance(value, dict):
        parts = []
        for k, v in value.items():
            text = readable(v)
            parts.append(f"{k} ({text})" if isinstance(v, dict) and v else f"{k} {text}")
        return ", ".join(parts) if parts else "none"
    if isinstance(value, (list, tuple)):
        return ", ".join(readable(v) for v in value) if value else "none"
    if isinstance(value, float):
        return repr(value)
    return str(value)


__all__ = ["error_line", "readable", "usage_error"]
