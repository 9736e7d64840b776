"""The label folder that `scalablemap label` writes (either engine) and that eval and the map builder read.

A label folder holds one `<safe_name(sample_id)>.geojson` per finished sample (the service's ego-frame profile,
or RFC 7946 WGS 84 with `--crs wgs84`), `index.jsonl` (one line per finished sample), `failures.jsonl` (the
latest run's failures) and a lock file. This module is the public reader of such folders; every reader in the
project (evaluation, the map builder) goes through it, so the folder's layout has one owner.

Frames: an ego-frame document is in the nuScenes ego frame (x forward, y left, z up, metres, origin at the rear
axle on the ground); a WGS 84 document records its georeference (origin and ego pose) and is converted back to
ego metres by `LabelRecord.decoded()`.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

INDEX_NAME = "index.jsonl"
FAILURES_NAME = "failures.jsonl"
LOCK_NAME = ".label.lock"
SUFFIX = ".geojson"
TEMP_RE = re.compile(r"^\..+\.tmp$")
EGO, WGS84 = "ego", "wgs84"


class LabelFolderError(ValueError):
    """A label folder (or one file in it) that cannot be read; the message names the path and the problem."""

    def __init__(self, path: Path | str, message: str):
        self.path = str(path)
        self.message = message
        super().__init__(f"{path}: {message}")


def document_frame(doc: Any) -> str:
    """ "wgs84" for a WGS 84 document (`scalablemap.formats.geojson.is_wgs84`), else "ego"."""
    from scalablemap.formats.geojson import is_wgs84

    return WGS84 if is_wgs84(doc) else EGO


@dataclass(frozen=True)
class LabelRecord:
    """One labelled sample: its id, file and parsed GeoJSON document (as written)."""

    sample_id: str
    path: Path
    document: dict

    @property
    def frame(self) -> str:
        return document_frame(self.document)

    @property
    def ego_pose(self) -> dict | None:
        """The sample's ego pose (ego -> global, {"translation", "rotation"}) as the document records it: the
        ego profile's `global_frame.ego_pose`, or a WGS 84 document's `properties.georeference.ego_pose`."""
        doc = self.document
        gf = doc.get("global_frame")
        if isinstance(gf, dict) and isinstance(gf.get("ego_pose"), dict):
            return gf["ego_pose"]
        props = doc.get("properties")
        if isinstance(props, dict) and isinstance(props.get("georeference"), dict):
            pose = props["georeference"].get("ego_pose")
            return pose if isinstance(pose, dict) else None
        return None

    @property
    def origin(self) -> dict | None:
        """A WGS 84 document's map origin ({"lat", "lon", "ellipsoid", ...}), else None."""
        props = self.document.get("properties")
        if isinstance(props, dict) and isinstance(props.get("georeference"), dict):
            o = props["georeference"].get("origin")
            return o if isinstance(o, dict) else None
        return None

    def decoded(self):
        """The elements in ego metres (`scalablemap.formats.geojson.DecodedCollection`); a WGS 84 document is
        converted back with its own georeference (needs the `[geo]` extra). Raises LabelFolderError."""
        from scalablemap.formats.geojson import GeoJSONError, decode_feature_collection

        try:
            return decode_feature_collection(self.document)
        except GeoJSONError as e:
            raise LabelFolderError(self.path, f"not a label document: {e}") from None


def index_entries(folder: Path | str) -> list[dict]:
    """The parseable 'ok' lines of the folder's index.jsonl (a torn or foreign line is skipped), in order."""
    path = Path(folder) / INDEX_NAME
    if not path.is_file():
        return []
    out = []
    for raw in path.read_bytes().splitlines():
        try:
            doc = json.loads(raw)
        except ValueError:
            continue
        if isinstance(doc, dict) and doc.get("status") == "ok" and isinstance(doc.get("sample_id"), str):
            out.append(doc)
    return out


def label_files(folder: Path | str) -> list[Path]:
    """The finished sample files of a label folder, sorted by name. Raises LabelFolderError for a path that is
    not a folder."""
    folder = Path(folder)
    if not folder.exists():
        raise LabelFolderError(folder, "no such label folder")
    if not folder.is_dir():
        raise LabelFolderError(folder, "not a folder (expected a label folder written by `scalablemap label`)")
    return sorted(p for p in folder.iterdir() if p.suffix == SUFFIX and p.is_file() and not TEMP_RE.match(p.name))


def read_record(path: Path, sample_id: str | None = None) -> LabelRecord:
    """One sample file -> LabelRecord; the id is the document's `sample_id`, else `sample_id`, else the stem."""
    try:
        doc = json.loads(path.read_bytes())
    except (OSError, ValueError) as e:
        raise LabelFolderError(path, f"cannot read a GeoJSON document: {e}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("features"), list):
        raise LabelFolderError(path, "not a label document: expected a FeatureCollection with a features list")
    sid = doc.get("sample_id")
    if not isinstance(sid, str) or not sid:
        sid = sample_id or path.stem
    return LabelRecord(sid, path, doc)


def iter_records(folder: Path | str) -> Iterator[LabelRecord]:
    """Every finished sample of the folder, in file-name order (the index names a file's sample when the
    document does not)."""
    by_file = {e.get("file"): e["sample_id"] for e in index_entries(folder)}
    for path in label_files(folder):
        yield read_record(path, by_file.get(path.name))


def read_label_folder(folder: Path | str, *, allow_empty: bool = False) -> list[LabelRecord]:
    """All records of a label folder; an empty one is an error (naming the folder) unless `allow_empty`."""
    records = list(iter_records(folder))
    if not records and not allow_empty:
        raise LabelFolderError(folder, f"no labelled samples (*{SUFFIX}) in this folder; run `scalablemap label`")
    return records


def is_label_folder(path: Path | str) -> bool:
    """True for a folder holding an index.jsonl or at least one sample file."""
    p = Path(path)
    return p.is_dir() and ((p / INDEX_NAME).is_file() or any(q.suffix == SUFFIX for q in p.iterdir()))


__all__ = [
    "EGO",
    "FAILURES_NAME",
    "INDEX_NAME",
    "LOCK_NAME",
    "SUFFIX",
    "TEMP_RE",
    "WGS84",
    "LabelFolderError",
    "LabelRecord",
    "document_frame",
    "index_entries",
    "is_label_folder",
    "iter_records",
    "label_files",
    "read_label_folder",
    "read_record",
]
