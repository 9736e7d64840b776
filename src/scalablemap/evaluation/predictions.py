"""Reading and writing prediction files (JSONL, one sample per line), numpy only.

Each non-blank line is one JSON object, in either form:

1. elements form (what `scalablemap eval --save-predictions` writes):
   `{"sample_id": "...", "elements": [{"category", "score", "points": [[x, y], ...], "closed"}]}`;
2. the service's response, a FeatureCollection in ego metres:
   `{"type": "FeatureCollection", "sample_id": "...", "features": [{"type": "Feature", "geometry":
   {"type": "LineString" | "Polygon", "coordinates": ...}, "properties": {"category", "score"}}]}`.
   Only `features` is read (the service keeps ego-frame features there; any geo-referenced copy lives in another
   member). A Polygon contributes its exterior ring (closed; holes are ignored); a LineString is closed when its
   `properties.closed` says so. Positions may carry a z, which is dropped. `properties.class` is accepted as an
   alias of `category`. A top-level `frame` whose `name` is not "ego" is rejected.

Every error names the file, the line and the field, e.g. `preds.jsonl:3: features[2].properties.score: ...`.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from scalablemap.geometry import CLASSES


class PredictionFileError(ValueError):
    """A malformed prediction file; the message is `file:line: field: problem`."""

    def __init__(self, path, line_no: int, field: str, message: str):
        self.path, self.line_no, self.field = str(path), line_no, field
        where = f"{field}: " if field else ""
        super().__init__(f"{path}:{line_no}: {where}{message}")


def _points(value: Any, field: str, fail, min_points: int = 2) -> list[list[float]]:
    if not isinstance(value, list) or len(value) < min_points:
        fail(field, f"expected a list of at least {min_points} [x, y] positions")
    out = []
    for i, p in enumerate(value):
        if not isinstance(p, (list, tuple)) or len(p) not in (2, 3):
            fail(f"{field}[{i}]", "expected a position [x, y] or [x, y, z]")
        xy = []
        for c in p[:2]:
            if isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c):
                fail(f"{field}[{i}]", f"coordinates must be finite numbers, got {p!r}")
            xy.append(float(c))
        out.append(xy)
    return out


def _category(value: Any, field: str, fail) -> str:
    if value not in CLASSES:
        fail(field, f"unknown category {value!r}; expected one of {list(CLASSES)}")
    return value


def _score(value: Any, field: str, fail) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        fail(field, f"score must be a finite number, got {value!r}")
    if not 0.0 <= value <= 1.0:
        fail(field, f"score must be in [0, 1], got {value!r}")
    return float(value)


def _closed(value: Any, field: str, fail) -> bool:
    if not isinstance(value, bool):
        fail(field, f"closed must be true or false, got {value!r}")
    return value


def _parse_elements(obj: dict, fail) -> list[dict]:
    elements = obj["elements"]
    if not isinstance(elements, list):
        fail("elements", "expected a list")
    out = []
    for i, el in enumerate(elements):
        f = f"elements[{i}]"
        if not isinstance(el, dict):
            fail(f, "expected an object")
        for key in ("category", "score", "points"):
            if key not in el:
                fail(f"{f}.{key}", "missing")
        out.append(
            {
                "category": _category(el["category"], f"{f}.category", fail),
                "score": _score(el["score"], f"{f}.score", fail),
                "points": _points(el["points"], f"{f}.points", fail),
                "closed": _closed(el.get("closed", False), f"{f}.closed", fail),
            }
        )
    return out


def _parse_features(obj: dict, fail) -> list[dict]:
    frame = obj.get("frame")
    if isinstance(frame, dict) and frame.get("name", "ego") != "ego":
        fail("frame.name", f"features must be in the ego frame, got {frame.get('name')!r}")
    features = obj.get("features")
    if not isinstance(features, list):
        fail("features", "expected a list of features")
    out = []
    for i, feat in enumerate(features):
        f = f"features[{i}]"
        if not isinstance(feat, dict):
            fail(f, "expected a Feature object")
        geom, props = feat.get("geometry"), feat.get("properties")
        if not isinstance(geom, dict):
            fail(f"{f}.geometry", "expected a geometry object")
        if not isinstance(props, dict):
            fail(f"{f}.properties", "expected an object with category and score")
        gtype, coords = geom.get("type"), geom.get("coordinates")
        if gtype == "LineString":
            pts = _points(coords, f"{f}.geometry.coordinates", fail)
            closed = _closed(props.get("closed", False), f"{f}.properties.closed", fail)
        elif gtype == "Polygon":
            if not isinstance(coords, list) or not coords:
                fail(f"{f}.geometry.coordinates", "expected a list of rings")
            pts = _points(coords[0], f"{f}.geometry.coordinates[0]", fail, min_points=4)
            if pts[0] != pts[-1]:
                fail(f"{f}.geometry.coordinates[0]", "a Polygon ring must end at its first position")
            closed = True
        else:
            fail(f"{f}.geometry.type", f"expected LineString or Polygon, got {gtype!r}")
        cat_key = "category" if "category" in props else "class"
        if cat_key not in props:
            fail(f"{f}.properties.category", "missing")
        if "score" not in props:
            fail(f"{f}.properties.score", "missing")
        out.append(
            {
                "category": _category(props[cat_key], f"{f}.properties.{cat_key}", fail),
                "score": _score(props["score"], f"{f}.properties.score", fail),
                "points": pts,
                "closed": closed,
            }
        )
    return out


def parse_prediction_line(text: str, path="<string>", line_no: int = 1) -> tuple[str, list[dict]]:
    """One JSONL line -> (sample_id, elements as dicts {category, score, points (list), closed})."""

    def fail(field: str, message: str):
        raise PredictionFileError(path, line_no, field, message)

    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        fail("", f"invalid JSON ({e.msg} at column {e.colno})")
    if not isinstance(obj, dict):
        fail("", "expected a JSON object")
    sid = obj.get("sample_id")
    if not isinstance(sid, str) or not sid:
        fail("sample_id", "missing or not a non-empty string")
    if "elements" in obj:
        return sid, _parse_elements(obj, fail)
    if obj.get("type") == "FeatureCollection" or "features" in obj:
        return sid, _parse_features(obj, fail)
    fail("", "expected an 'elements' list or a GeoJSON FeatureCollection with 'features'")
    raise AssertionError  # unreachable: fail raises


def read_predictions(path) -> dict[str, list[dict]]:
    """Read a JSONL prediction file -> {sample_id: [element dicts]}; a repeated sample_id is an error."""
    path = Path(path)
    out: dict[str, list[dict]] = {}
    first_line: dict[str, int] = {}
    with path.open("r", encoding="utf-8") as fh:
        for line_no, text in enumerate(fh, start=1):
            if not text.strip():
                continue
            sid, elements = parse_prediction_line(text, path, line_no)
            if sid in out:
                raise PredictionFileError(
                    path, line_no, "sample_id", f"{sid!r} repeats line {first_line[sid]}"
                )
            out[sid] = elements
            first_line[sid] = line_no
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


__all__ = ["PredictionFileError", "parse_prediction_line", "read_predictions", "write_predictions"]
