"""The dataset manifest, `manifest.jsonl`: one `scalablemap.schema.ManifestSample` JSON object per line.

The one reader and writer of the format (torch-free). Lines are read one at a time, so a manifest of any size is
never held in memory; blank lines are skipped; line numbers are 1-based. Image paths in a line are relative to
the manifest's folder (resolving them is the caller's business). Coordinates are in the nuScenes ego frame.

Every problem is a `ManifestError` naming the file, the line and the field, e.g.
`data/manifest.jsonl line 3, field cameras.CAM_FRONT.intrinsics: ...`. Hostile lines are errors of their own
line, never of the reader: invalid UTF-8, invalid or too deeply nested JSON, a string with a lone surrogate
(`"\\ud800"` is valid JSON but not Unicode text), a line longer than `MAX_LINE_BYTES` (skipped without being held
in memory).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from pydantic import ValidationError

from scalablemap.schema import ManifestSample

MANIFEST_NAME = "manifest.jsonl"
MAX_LINE_BYTES = 16 * 1024 * 1024  # a longer line is that line's error (and is never held in memory)

PathLike = str | Path


class ManifestError(ValueError):
    """An invalid manifest (or dataset file): `path`, `line_no` (1-based, None for the whole file), `field` (dotted
    path inside the line, list indices in brackets, or None), `message`; `sample_id` when the line had one."""

    def __init__(
        self,
        path: PathLike,
        line_no: int | None,
        field: str | None,
        message: str,
        sample_id: str | None = None,
    ):
        self.path = str(path)
        self.line_no = line_no
        self.field = field or None
        self.message = message
        self.sample_id = sample_id
        where = self.path if line_no is None else f"{self.path} line {line_no}"
        if self.field:
            where += f", field {self.field}"
        super().__init__(f"{where}: {message}")

    @property
    def reason(self) -> str:
        """The problem without its location (the same as `message`)."""
        return self.message


@dataclass(frozen=True)
class ManifestLine:
    """One non-blank line: its number and either the sample or the error that line has."""

    line_no: int
    sample: ManifestSample | None
    error: ManifestError | None = None


def field_path(loc: Iterable) -> str:
    """A pydantic error location as a field path: ("vectors", 1, "category") -> "vectors[1].category"."""
    out = ""
    for p in loc:
        out += f"[{p}]" if isinstance(p, int) else (("." if out else "") + str(p))
    return out


def _unencodable_field(obj) -> str | None:
    """The field path of the first string (value or key) in a parsed JSON document that is not valid Unicode
    (a lone surrogate), or None. Iterative: any nesting depth is safe."""
    stack: list[tuple[object, tuple]] = [(obj, ())]
    while stack:
        cur, loc = stack.pop()
        if isinstance(cur, str):
            try:
                cur.encode("utf-8")
            except UnicodeEncodeError:
                return field_path(loc) or "(the whole line)"
        elif isinstance(cur, dict):
            for k, v in cur.items():
                try:
                    k.encode("utf-8")
                except UnicodeEncodeError:
                    return field_path((*loc, k.encode("utf-8", "backslashreplace").decode("ascii", "replace")))
                stack.append((v, (*loc, k)))
        elif isinstance(cur, list):
            stack.extend((v, (*loc, i)) for i, v in enumerate(cur))
    return None


def parse_manifest_line(text: str | bytes, path: PathLike = "<string>", line_no: int = 1) -> ManifestSample:
    """One manifest line -> ManifestSample; raises ManifestError naming path, line and the first bad field."""
    if isinstance(text, (bytes, bytearray)):
        try:
            text = bytes(text).decode("utf-8")
        except UnicodeDecodeError as e:
            raise ManifestError(path, line_no, None, f"not UTF-8 ({e.reason} at byte {e.start})") from None
        maybe_surrogate = "\\u" in text  # decoded UTF-8 has none; only a JSON escape can make one
    else:
        maybe_surrogate = True
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise ManifestError(path, line_no, None, f"invalid JSON ({e.msg} at column {e.colno})") from None
    except RecursionError:
        raise ManifestError(path, line_no, None, "invalid JSON (nested too deeply)") from None
    except ValueError as e:  # e.g. an integer with more digits than Python converts
        raise ManifestError(path, line_no, None, f"invalid JSON ({str(e)[:200]})") from None
    if not isinstance(obj, dict):
        raise ManifestError(path, line_no, None, f"expected a JSON object, got {type(obj).__name__}")
    sid = obj.get("sample_id")
    sid = sid if isinstance(sid, str) else None
    if maybe_surrogate:
        bad = _unencodable_field(obj)
        if bad is not None:
            raise ManifestError(
                path, line_no, bad, "not valid Unicode text (a lone surrogate such as \\ud800 in a string)", sid
            )
    try:
        return ManifestSample.model_validate(obj)
    except ValidationError as e:
        errs = e.errors(include_url=False)
        first = errs[0]
        more = f" (and {len(errs) - 1} more error(s))" if len(errs) > 1 else ""
        raise ManifestError(
            path, line_no, field_path(first.get("loc", ())) or None, f"{first.get('msg', 'invalid value')}{more}", sid
        ) from None
    except RecursionError:
        raise ManifestError(path, line_no, None, "nested too deeply", sid) from None


def manifest_path(path: PathLike) -> Path:
    """The manifest file of `path`: the path itself, or `<path>/manifest.jsonl` for a dataset folder."""
    p = Path(path)
    return p / MANIFEST_NAME if p.is_dir() else p


def _raw_lines(f, max_line_bytes: int) -> Iterator[tuple[int, bytes | None, int]]:
    """(line_no, raw line, length) for every non-blank line of a binary file; raw is None for a line longer than
    `max_line_bytes`, which is read past in pieces, never held whole."""
    line_no = 0
    while True:
        raw = f.readline(max_line_bytes + 1)
        if not raw:
            return
        line_no += 1
        if len(raw) > max_line_bytes and not raw.endswith(b"\n"):
            size, content = len(raw), bool(raw.strip())
            while True:
                piece = f.readline(1 << 20)
                size += len(piece)
                content = content or bool(piece.strip())
                if not piece or piece.endswith(b"\n"):
                    break
            if content:
                yield line_no, None, size
            continue
        if raw.strip():
            yield line_no, raw, len(raw)


def iter_manifest_lines(path: PathLike, *, max_line_bytes: int | None = None) -> Iterator[ManifestLine]:
    """Every non-blank line as a ManifestLine (the sample, or that line's error): an error does not stop it.
    Repeated sample ids are not checked here (`read_manifest` does). A line longer than `max_line_bytes`
    (default `MAX_LINE_BYTES`) is an error of its own."""
    p = manifest_path(path)
    cap = MAX_LINE_BYTES if max_line_bytes is None else max_line_bytes
    with p.open("rb") as f:
        for line_no, raw, size in _raw_lines(f, cap):
            if raw is None:
                err = ManifestError(p, line_no, None, f"line of {size} bytes is longer than the limit of {cap} bytes")
                yield ManifestLine(line_no, None, err)
                continue
            try:
                yield ManifestLine(line_no, parse_manifest_line(raw, p, line_no))
            except ManifestError as e:
                yield ManifestLine(line_no, None, e)
            except Exception as e:  # never the reader's end: whatever else a line triggers is that line's error
                yield ManifestLine(
                    line_no, None, ManifestError(p, line_no, None, f"unreadable line ({type(e).__name__})")
                )


def read_manifest(path: PathLike) -> Iterator[tuple[int, ManifestSample]]:
    """Stream (line_no, ManifestSample) from a manifest.jsonl (or a dataset folder holding one).

    Raises ManifestError at the first invalid line, at a repeated sample id, or when the file does not exist.
    """
    p = manifest_path(path)
    if not p.is_file():
        raise ManifestError(p, None, None, "manifest file not found")
    seen: dict[str, int] = {}
    for ml in iter_manifest_lines(p):
        if ml.error is not None:
            raise ml.error
        sid = ml.sample.sample_id
        if sid in seen:
            raise ManifestError(
                p, ml.line_no, "sample_id", f"duplicate sample_id {sid!r} (first on line {seen[sid]})", sid
            )
        seen[sid] = ml.line_no
        yield ml.line_no, ml.sample


def count_manifest_lines(path: PathLike, chunk: int = 1 << 20) -> int:
    """Number of non-blank lines, streaming in chunks (for progress / ETA); a line of any length costs no memory."""
    n = 0
    content = False  # the current (unfinished) line has a non-whitespace byte
    with manifest_path(path).open("rb") as f:
        while True:
            buf = f.read(chunk)
            if not buf:
                break
            pieces = buf.split(b"\n")
            for piece in pieces[:-1]:
                if content or piece.strip():
                    n += 1
                content = False
            content = content or bool(pieces[-1].strip())
    return n + (1 if content else 0)


def find_sample(path: PathLike, *, sample_id: str | None = None, line_no: int | None = None) -> ManifestSample:
    """One sample of a manifest, by sample id or by 1-based line number; KeyError when there is none."""
    if (sample_id is None) == (line_no is None):
        raise ValueError("give exactly one of sample_id and line_no")
    p = manifest_path(path)
    with p.open("rb") as f:
        for n, raw, size in _raw_lines(f, MAX_LINE_BYTES):
            if line_no is not None:
                if n == line_no:
                    if raw is None:
                        raise ManifestError(p, n, None, f"line of {size} bytes is longer than the limit")
                    return parse_manifest_line(raw, p, n)
                if n > line_no:
                    raise ManifestError(p, line_no, None, "blank line")
                continue
            if raw is None:
                continue
            if sample_id.encode("utf-8", "surrogatepass") in raw or b"\\" in raw:  # cheap pre-filter
                try:
                    doc = json.loads(raw)
                except (ValueError, RecursionError):
                    continue
                if isinstance(doc, dict) and doc.get("sample_id") == sample_id:
                    return parse_manifest_line(raw, p, n)
    what = f"line {line_no}" if line_no is not None else f"sample_id {sample_id!r}"
    raise KeyError(f"{p}: no {what}")


def sample_to_json(sample) -> str:
    """One compact JSON line (no newline) for a ManifestSample or a dict (validated first)."""
    if not isinstance(sample, ManifestSample):
        sample = ManifestSample.model_validate(sample)
    return sample.model_dump_json(exclude_none=True)


def write_manifest_lines(f, samples: Iterable) -> int:
    """Write ManifestSamples (or dicts) as lines to an open text file; returns the number written."""
    n = 0
    for s in samples:
        f.write(sample_to_json(s) + "\n")
        n += 1
    return n


def write_manifest(path: PathLike, samples: Iterable) -> int:
    """Write ManifestSamples (or dicts) to a manifest.jsonl (or a dataset folder's), atomically (a temp file
    beside it, then rename); returns the number of lines written."""
    p = manifest_path(path)
    tmp = p.with_suffix(p.suffix + ".tmp")
    with tmp.open("w", encoding="utf-8") as f:
        n = write_manifest_lines(f, samples)
    tmp.replace(p)
    return n


__all__ = [
    "MANIFEST_NAME",
    "MAX_LINE_BYTES",
    "ManifestError",
    "ManifestLine",
    "count_manifest_lines",
    "field_path",
    "find_sample",
    "iter_manifest_lines",
    "manifest_path",
    "parse_manifest_line",
    "read_manifest",
    "sample_to_json",
    "write_manifest",
    "write_manifest_lines",
]
