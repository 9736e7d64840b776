"""Reading and writing predictions (JSONL files, concatenated GeoJSON documents, label folders), numpy only.

A prediction file holds one JSON object per sample: one per line (JSONL), or documents simply written one after
another (`cat labels/*.geojson > all.geojson`; the labeler's files end without a newline). A label folder
written by `scalablemap label` (either engine, ego or WGS 84 files) is read through `scalablemap.labelfolder`.
Each object is in either form:

1. elements form (what `scalablemap eval --save-predictions` writes):
   `{"sample_id": "...", "elements": [{"category", "score", "points": [[x, y], ...], "closed"}]}`;
2. the service's response, a FeatureCollection in ego metres:
   `{"type": "FeatureCollection", "sample_id": "...", "features": [{"type": "Feature", "geometry":
   {"type": "LineString" | "Polygon", "coordinates": ...}, "properties": {"category", "score"}}]}`.
   Only `features` is read (the service keeps ego-frame features there; any geo-referenced copy lives in another
   member). A Polygon contributes its exterior ring (closed; holes are ignored); a LineString is closed when its
   `properties.closed` says so. Positions may carry a z, which is dropped. `properties.class` is accepted as an
   alias of `category`. A top-level `frame` whose `name` is not "ego" is rejected. The decoding, and the value
   rules both forms share, are the GeoJSON profile's one owner, `scalablemap.formats.geojson`.

Every error names the file, the line and the field, e.g. `preds.jsonl:3: features[2].properties.score: ...`.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from scalablemap.formats import geojson as G


class PredictionFileError(ValueError):
    """A malformed prediction file; the message is `file:line: field: problem`."""

    def __init__(self, path, line_no: int, field: str, message: str):
        self.path, self.line_no, self.field = str(path), line_no, field
        where = f"{field}: " if field else ""
        super().__init__(f"{path}:{line_no}: {where}{message}")


def _parse_elements(obj: dict) -> list[dict]:
    """The elements form; the values follow the GeoJSON profile's rules (`scalablemap.formats.geojson`)."""
    elements = obj["elements"]
    if not isinstance(elements, list):
        raise G.GeoJSONError("elements", "expected a list")
    out = []
    for i, el in enumerate(elements):
        f = f"elements[{i}]"
        if not isinstance(el, dict):
            raise G.GeoJSONError(f, "expected an object")
        for key in ("category", "score", "points"):
            if key not in el:
                raise G.GeoJSONError(f"{f}.{key}", "missing")
        out.append(
            {
                "category": G.category(el["category"], f"{f}.category"),
                "score": G.score(el["score"], f"{f}.score"),
                "points": G.positions(el["points"], f"{f}.points"),
                "closed": G.closed_flag(el.get("closed", False), f"{f}.closed"),
            }
        )
    return out


def _parse_features(obj: dict) -> list[dict]:
    """The service's FeatureCollection, decoded by the profile's one decoder."""
    decoded = G.decode_feature_collection(obj)
    return [
        {"category": e["category"], "score": e["score"], "points": e["points"], "closed": e["closed"]}
        for e in decoded.elements
    ]


def parse_prediction_object(obj: Any, path="<string>", line_no: int = 1) -> tuple[str, list[dict]]:
    """One parsed JSON document -> (sample_id, elements as dicts {category, score, points (list), closed})."""

    def fail(field: str, message: str):
        raise PredictionFileError(path, line_no, field, message)

    if not isinstance(obj, dict):
        fail("", "expected a JSON object")
    sid = obj.get("sample_id")
    if not isinstance(sid, str) or not sid:
        fail("sample_id", "missing or not a non-empty string")
    try:
        if "elements" in obj:
            return sid, _parse_elements(obj)
        if obj.get("type") == "FeatureCollection" or "features" in obj:
            return sid, _parse_features(obj)
    except G.GeoJSONError as e:
        fail(e.field, e.message)
    fail("", "expected an 'elements' list or a GeoJSON FeatureCollection with 'features'")
    raise AssertionError  # unreachable: fail raises


def parse_prediction_line(text: str, path="<string>", line_no: int = 1) -> tuple[str, list[dict]]:
    """One JSONL line -> (sample_id, elements as dicts {category, score, points (list), closed})."""
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise PredictionFileError(path, line_no, "", f"invalid JSON ({e.msg} at column {e.colno})") from None
    return parse_prediction_object(obj, path, line_no)


def iter_documents(text: str, path="<string>"):
    """(line number, parsed object) for every JSON document in `text`: JSONL, or documents written one after
    another with or without whitespace between them (`cat labels/*.geojson`: the labeler's files end without a
    newline). Invalid JSON raises PredictionFileError naming the line."""
    decoder = json.JSONDecoder()
    pos, n, line_no, counted = 0, len(text), 1, 0
    while True:
        while pos < n and text[pos] in " \t\r\n":
            pos += 1
        if pos >= n:
            return
        line_no, counted = line_no + text.count("\n", counted, pos), pos  # counted once: linear in the text
        try:
            obj, pos = decoder.raw_decode(text, pos)
        except json.JSONDecodeError as e:
            col = e.pos - (text.rfind("\n", 0, e.pos) + 1) + 1
            raise PredictionFileError(path, e.lineno, "", f"invalid JSON ({e.msg} at column {col})") from None
        yield line_no, obj


def _read_label_folder(folder: Path) -> list[tuple[str, list[dict], str]]:
    """(sample_id, elements, where) per finished sample of a `scalablemap label` folder (either labeler, ego or
    WGS 84 files), through the folder's one reader, `scalablemap.labelfolder`."""
    from scalablemap.labelfolder import read_label_folder

    out = []
    for rec in read_label_folder(folder):
        elements = [
            {"category": e["category"], "score": e["score"], "points": e["points"], "closed": e["closed"]}
            for e in rec.decoded().elements
        ]
        out.append((rec.sample_id, elements, str(rec.path)))
    return out


def read_predictions(path) -> dict[str, list[dict]]:
    """Read predictions -> {sample_id: [element dicts]}; a repeated sample_id is an error.

    `path` is a JSONL file (either form above), a file of GeoJSON documents written one after another, or a
    label folder written by `scalablemap label` (either engine, ego-frame or WGS 84 files; WGS 84 ones are
    converted back to ego metres with their own georeference and need the `[geo]` extra)."""
    path = Path(path)
    out: dict[str, list[dict]] = {}
    first: dict[str, str] = {}
    if path.is_dir():
        for sid, elements, where in _read_label_folder(path):
            if sid in out:
                raise PredictionFileError(where, 1, "sample_id", f"{sid!r} repeats {first[sid]}")
            out[sid], first[sid] = elements, where
        return out
    text = path.read_text(encoding="utf-8")
    for line_no, obj in iter_documents(text, path):
        sid, elements = parse_prediction_object(obj, path, line_no)
        if sid in out:
            raise PredictionFileError(path, line_no, "sample_id", f"{sid!r} repeats {first[sid]}")
        out[sid], first[sid] = elements, f"line {line_no}"
    return out


def _jsonable_points(points) -> list[list[float]]:
    return [[float(x), float(y)] for x, y in np.asarray(points, dtype=np.float64)[:, :2]]


def write_predictions(path, predictions: Iterable[tuple[str, Iterable[Any]]]) -> int:
    """Write (sample_id, elements) pairs in the elements form; elements are dicts (points may be arrays).

    Returns the number of lines written.
    """
    n = 0
    with Path(path).open("w", encoding="utf-8") as fh:
        for sid, elements in predictions:
            els = []
            for el in elements:
                rec = {
                    "category": el["category"],
                    "score": float(el["score"]),
                    "points": _jsonable_points(el["points"]),
                    "closed": bool(el.get("closed", False)),
                }
                if el.get("query_id") is not None:
                    rec["query_id"] = int(el["query_id"])
                els.append(rec)
            fh.write(json.dumps({"sample_id": sid, "elements": els}) + "\n")
            n += 1
    return n


__all__ = [
    "PredictionFileError",
    "iter_documents",
    "parse_prediction_line",
    "parse_prediction_object",
    "read_predictions",
    "write_predictions",
]
