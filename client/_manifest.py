"""Streaming reader of a dataset manifest (`manifest.jsonl`, one `ManifestSample` per line), torch-free.

Lines are read one at a time, so a manifest of any size is never held in memory. Blank lines are skipped. Image
paths are relative to the manifest's folder (absolute paths are kept).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional, Union

from pydantic import ValidationError

from scalablemap.schema import ManifestSample


class ManifestError(ValueError):
    """An invalid manifest line; the message names the file, the line and the field."""

    def __init__(self, path: Path, line_no: int, message: str, sample_id: Optional[str] = None):
        super().__init__(f"{path}:{line_no}: {message}")
        self.path = path
        self.line_no = line_no
        self.reason = message
        self.sample_id = sample_id


@dataclass(frozen=True)
class ManifestLine:
    line_no: int
    sample: Optional[ManifestSample]
    error: Optional[ManifestError] = None


def _describe(e: ValidationError) -> str:
    errs = e.errors()
    parts = []
    for err in errs[:3]:
        loc = ".".join(str(x) for x in err.get("loc", ())) or "(line)"
        parts.append(f"{loc}: {err.get('msg')}")
    more = f" (+{len(errs) - 3} more)" if len(errs) > 3 else ""
    return "; ".join(parts) + more


def parse_manifest_line(path: Path, line_no: int, text: str) -> ManifestSample:
    try:
        doc = json.loads(text)
    except ValueError as e:
        raise ManifestError(path, line_no, f"not valid JSON: {e}") from e
    sid = doc.get("sample_id") if isinstance(doc, dict) else None
    if not isinstance(doc, dict):
        raise ManifestError(path, line_no, "a manifest line must be a JSON object")
    try:
        return ManifestSample.model_validate(doc)
    except ValidationError as e:
        raise ManifestError(path, line_no, _describe(e), sample_id=sid if isinstance(sid, str) else None) from e


def iter_manifest_lines(path: Union[str, Path]) -> Iterator[ManifestLine]:
    """Yield every non-blank line as a ManifestLine (sample, or the error that line has): errors do not stop."""
    p = Path(path)
    with p.open("rb") as f:
        for line_no, raw in enumerate(f, start=1):
            if not raw.strip():
                continue
            try:
                try:
                    text = raw.decode("utf-8")
                except UnicodeDecodeError as e:
                    raise ManifestError(p, line_no, f"not UTF-8: {e}") from e
                yield ManifestLine(line_no, parse_manifest_line(p, line_no, text))
            except ManifestError as e:
                yield ManifestLine(line_no, None, e)


def read_manifest(path: Union[str, Path]) -> Iterator[tuple[int, ManifestSample]]:
    """Yield (line_no, ManifestSample); raises ManifestError at the first invalid line."""
    for ml in iter_manifest_lines(path):
        if ml.error is not None:
            raise ml.error
        yield ml.line_no, ml.sample


def count_manifest_lines(path: Union[str, Path], chunk: int = 1 << 20) -> int:
    """Number of non-blank lines, streaming (for progress/ETA)."""
    n = 0
    with Path(path).open("rb") as f:
        tail = b""
        while True:
            buf = f.read(chunk)
            if not buf:
                break
            lines = (tail + buf).split(b"\n")
            tail = lines.pop()
            n += sum(1 for ln in lines if ln.strip())
    return n + (1 if tail.strip() else 0)


def find_sample(path: Union[str, Path], *, sample_id: Optional[str] = None,
                line_no: Optional[int] = None) -> ManifestSample:
    """One sample of a manifest, by sample id or by 1-based line number."""
    if (sample_id is None) == (line_no is None):
        raise ValueError("give exactly one of sample_id and line_no")
    p = Path(path)
    with p.open("r", encoding="utf-8") as f:
        for n, text in enumerate(f, start=1):
            if line_no is not None:
                if n == line_no:
                    if not text.strip():
                        raise ManifestError(p, n, "blank line")
                    return parse_manifest_line(p, n, text)
                continue
            if sample_id in text or "\\" in text:  # cheap pre-filter (escaped ids are parsed anyway)
                try:
                    doc = json.loads(text)
                except ValueError:
                    continue
                if isinstance(doc, dict) and doc.get("sample_id") == sample_id:
                    return parse_manifest_line(p, n, text)
    what = f"line {line_no}" if line_no is not None else f"sample_id {sample_id!r}"
    raise KeyError(f"{p}: no {what}")


def resolve_image_paths(sample: ManifestSample, manifest_path: Union[str, Path]) -> dict[str, Path]:
    """camera -> image path, relative paths taken from the manifest's folder."""
    root = Path(manifest_path).resolve().parent
    return {cam: (Path(rel) if Path(rel).is_absolute() else root / rel) for cam, rel in sample.images.items()}


__all__ = ["ManifestError", "ManifestLine", "count_manifest_lines", "find_sample", "iter_manifest_lines",
           "read_manifest", "resolve_image_paths"]
