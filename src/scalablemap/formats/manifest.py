"""The dataset manifest, `manifest.jsonl`: one `scalablemap.schema.ManifestSample` JSON object per line.

The one reader and writer of the format (torch-free). Lines are read one at a time, so a manifest of any size is
never held in memory; blank lines are skipped; line numbers are 1-based. Image paths in a line are relative to
the manifest's folder (resolving them is the caller's business). Coordinates are in the nuScenes ego frame.

Every problem is a `ManifestError` naming the file, the line and the field, e.g.
`data/manifest.jsonl line 3, field cameras.CAM_FRONT.intrinsics: ...`.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from pydantic import ValidationError

from scalablemap.schema import ManifestSample

MANIFEST_NAME = "manifest.jsonl"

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


def parse_manifest_line(text: str | bytes, path: PathLike = "<string>", line_no: int = 1) -> ManifestSample:
    """One manifest line -> ManifestSample; raises ManifestError naming path, line and the first bad field."""
    if isinstance(text, (bytes, bytearray)):
        try:
            text = bytes(text).decode("utf-8")
        except UnicodeDecodeError as e:
            raise ManifestError(path, line_no, None, f"not UTF-8 ({e.reason} at byte {e.start})") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise ManifestError(path, line_no, None, f"invalid JSON ({e.msg} at column {e.colno})") from None
    if not isinstance(obj, dict):
        raise ManifestError(path, line_no, None, f"expected a JSON object, got {type(obj).__name__}")
    sid = obj.get("sample_id")
    sid = sid if isinstance(sid, str) else None
    try:
        return ManifestSample.model_validate(obj)
    except ValidationError as e:
        errs = e.errors(include_url=False)
        first = errs[0]
        more = f" (and {len(errs) - 1} more error(s))" if len(errs) > 1 else ""
        raise ManifestError(
            path, line_no, field_path(first.get("loc", ())) or None, f"{first.get('msg', 'invalid value')}{more}", sid
        ) from None


def manifest_path(path: PathLike) -> Path:
    """The manifest file of `path`: the path itself, or `<path>/manifest.jsonl` for a dataset folder."""
    p = Path(path)
    return p / MANIFEST_NAME if p.is_dir() else p


def iter_manifest_lines(path: PathLike) -> Iterator[ManifestLine]:
    """Every non-blank line as a ManifestLine (the sample, or that line's error): an error does not stop it.
    Repeated sample ids are not checked here (`read_manifest` does)."""
    p = manifest_path(path)
    with p.open("rb") as f:
        for line_no, raw in enumerate(f, start=1):
            if not raw.strip():
                continue
            try:
                yield ManifestLine(line_no, parse_manifest_line(raw, p, line_no))
            except ManifestError as e:
                yield ManifestLine(line_no, None, e)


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
    """Number of non-blank lines, streaming (for progress / ETA)."""
    n = 0
    with manifest_path(path).open("rb") as f:
        tail = b""
        while True:
            buf = f.read(chunk)
            if not buf:
                break
            lines = (tail + buf).split(b"\n")
            tail = lines.pop()
            n += sum(1 for ln in lines if ln.strip())
    return n + (1 if tail.strip() else 0)


def find_sample(path: PathLike, *, sample_id: str | None = None, line_no: int | None = None) -> ManifestSample:
    """One sample of a manifest, by sample id or by 1-based line number; KeyError when there is none."""
    if (sample_id is None) == (line_no is None):
        raise ValueError("give exactly one of sample_id and line_no")
    p = manifest_path(path)
    with p.open("rb") as f:
        for n, raw in enumerate(f, start=1):
            if line_no is not None:
                if n == line_no:
                    if not raw.strip():
                        raise ManifestError(p, n, None, "blank line")
                    return parse_manifest_line(raw, p, n)
                continue
            if sample_id.encode("utf-8", "surrogatepass") in raw or b"\\" in raw:  # cheap pre-filter
                try:
                    doc = json.loads(raw)
                except ValueError:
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
