"""The client's view of a dataset manifest (`manifest.jsonl`, one `ManifestSample` per line), torch-free.

Reading and validating the lines is `scalablemap.formats.manifest` (re-exported here); this module adds
`resolve_image_paths`.

Lines are read one at a time, so a manifest of any size is never held in memory. Blank lines are skipped. Image
paths are relative to the manifest's folder (absolute paths are kept).
"""

from __future__ import annotations

from pathlib import Path

from scalablemap.formats.manifest import (
    ManifestError,
    ManifestLine,
    count_manifest_lines,
    find_sample,
    iter_manifest_lines,
    parse_manifest_line,
    read_manifest,
)
from scalablemap.schema import ManifestSample


def resolve_image_paths(sample: ManifestSample, manifest_path: str | Path) -> dict[str, Path]:
    """camera -> image path, relative paths taken from the manifest's folder."""
    root = Path(manifest_path).resolve().parent
    return {cam: (Path(rel) if Path(rel).is_absolute() else root / rel) for cam, rel in sample.images.items()}


__all__ = [
    "ManifestError",
    "ManifestLine",
    "count_manifest_lines",
    "find_sample",
    "iter_manifest_lines",
    "parse_manifest_line",
    "read_manifest",
    "resolve_image_paths",
]
