"""The service's GeoJSON profile, `scalablemap-ego/1`: the one encoder and decoder (numpy only).

Profile (RFC 7946 syntax, NOT WGS 84): a FeatureCollection whose positions are [x, y] in the nuScenes ego frame,
metres (x forward, y left), rounded to `decimals` by the service (3 = millimetres) so identical predictions
serialise to identical bytes.
- open elements -> LineString, vertices in the element's order (its direction);
- closed elements -> Polygon with one ring, first position repeated last, wound counter-clockwise (the RFC 7946
  exterior rule, in the right-handed x-forward/y-left plane); a closed element of fewer than three distinct
  points stays a LineString;
- properties: `category` (decoders also take `class`: a name or a class index), `score` in [0, 1], `query_id`,
  `class_scores` ({category: score}, every class's score for that query); `closed: true` marks a closed
  LineString; any other property is kept by the decoder;
- answer contract `ANSWER_CONTRACT` (the `model` member's `contract`): 2 = one element per query, with its best
  category; an answer without it (contract 1) took the top k over query x class, so a query could come twice;
- `id` = rank (0 = best score);
- foreign members: `profile`, `frame` (EGO_FRAME), `model`, `sample_id`; with an ego pose also `global_frame` and
  `global_features` (the same features in the request's global frame, [x, y, z] metres, via the ego pose; still
  not WGS 84; for that see below). The service appends `timing` last unless asked not to.
- every number is finite: an element with a non-finite score or position (in either frame, after rounding) is
  left out of both feature lists, and `dropped_non_finite` (after `features`, only when > 0) counts them.

WGS 84 (profile `scalablemap-wgs84/1`, the `[geo]` extra): `to_wgs84(doc, G)` (G a `scalablemap.geo.GeoReference`:
the sample's ego pose and the map origin) returns the same features as RFC 7946 GeoJSON in [lon, lat] degrees
(served as application/geo+json), with the CRS and the georeference in the FeatureCollection's `properties`;
`feature_collection(..., georeference=G)` is the same. `is_wgs84(doc)` is the one test for such a document;
`decode_feature_collection` takes one too and converts it back to ego metres with the georeference the document
records (`from_wgs84`), so render, eval and the label-folder reader read either. This module owns both profiles;
`scalablemap.geo` is only the georeferencing and imports nothing of it. The ego frame stays the default.

Decoding reads `features` only (ego metres); a Polygon contributes its exterior ring (holes are ignored), a z is
dropped, a closed element's first point is repeated at its end. Every error is a `GeoJSONError` naming the field,
e.g. `features[2].properties.score: score must be in [0, 1], got 1.5`.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scalablemap.geo import GeoError, GeoReference
from scalablemap.geometry import CLASSES, EGO_FRAME, ego_to_global, orient_ring

GEOJSON_PROFILE = "scalablemap-ego/1"
MEDIA_TYPE = "application/geo+json"
"""The media type of RFC 7946 GeoJSON (RFC 7946 section 12)."""
WGS84_PROFILE = "scalablemap-wgs84/1"
CRS_NAME = "OGC:CRS84"
"""WGS 84 longitude, latitude (degrees), the only CRS of RFC 7946 (which has no `crs` member: it is named in
the FeatureCollection's `properties` only, for people)."""
DECIMALS = 9
"""Decimals of degrees written: 1e-9 degrees is 0.11 mm of latitude (8 would be 1.1 mm; centimetres need 7)."""
EGO_FRAME_NAME = "ego"
KNOWN_PROPERTIES = frozenset({"category", "class", "score", "query_id", "closed"})
ANSWER_CONTRACT = 2
"""What a prediction's elements are, recorded as `model.contract` in every answer of the service and both
labelers: 2 = each decoder query once, with its best category and score and every class's score in
`properties.class_scores`. Answers without the member (contract 1, before it was recorded) took the top k over
query x class (the MapTR evaluation protocol), so one query could appear twice under two categories."""


def answer_contract(doc: Any) -> int:
    """The answer contract of a prediction document (its `model.contract`; 1 when it has none)."""
    model = doc.get("model") if isinstance(doc, Mapping) else None
    value = model.get("contract") if isinstance(model, Mapping) else None
    return value if isinstance(value, int) and not isinstance(value, bool) else 1


_TOP_MEMBERS = ("type", "features", "frame", "model", "sample_id")


class GeoJSONError(ValueError):
    """A document that does not follow the profile; `field` is the path of the offending member
    (`features[2].geometry.coordinates[0]`, or "" for the whole document), `message` the problem."""

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}" if field else message)


# --- encoding ------------------------------------------------------------------------------------------------------
def encode_geometry(points, closed: bool, decimals: int | None = None) -> dict:
    """One element's points (P, 2) or (P, 3) -> a LineString or (closed, >= 4 positions) a counter-clockwise
    Polygon ring. `decimals`: round the positions (None keeps them)."""
    p = np.asarray(points, dtype=np.float64)
    if decimals is not None:
        p = np.round(p, decimals)
    p = p + 0.0  # turns -0.0 into 0.0
    if closed:
        if not np.array_equal(p[0], p[-1]):
            p = np.concatenate([p, p[:1]], axis=0)
        if len(p) >= 4:
            return {"type": "Polygon", "coordinates": [orient_ring(p, clockwise=False).tolist()]}
    return {"type": "LineString", "coordinates": p.tolist()}


def encode_feature(
    element: Mapping,
    *,
    id: Any | None = None,
    decimals: int | None = None,
    score_decimals: int | None = None,
    closed_property: bool = False,
    transform: Callable[[np.ndarray], np.ndarray] | None = None,
) -> dict:
    """One element {"category", "score", "points", "closed", optional "query_id" and "properties" (kept, first)}
    -> a Feature. `closed_property` adds `properties.closed` (so a closed LineString says so); `transform` maps
    the (P, 2) points first (e.g. into the global frame)."""
    pts = np.asarray(element["points"], dtype=np.float64)
    if transform is not None:
        pts = transform(pts)
    closed = bool(element.get("closed", False))
    props: dict[str, Any] = dict(element.get("properties") or {})
    score = float(element["score"])
    props["category"] = element["category"]
    props["score"] = score if score_decimals is None else round(score, score_decimals)
    if element.get("query_id") is not None:
        props["query_id"] = int(element["query_id"])
    if element.get("class_scores") is not None:
        props["class_scores"] = {
            str(k): float(v) if score_decimals is None else round(float(v), score_decimals)
            for k, v in element["class_scores"].items()
        }
    if closed_property:
        props["closed"] = closed
    feat: dict[str, Any] = {"type": "Feature"}
    if id is not None:
        feat["id"] = id
    feat["geometry"] = encode_geometry(pts, closed, decimals)
    feat["properties"] = props
    return feat


def encode_features(
    elements: Iterable[Mapping], *, decimals: int | None = 3, transform=None, closed_property: bool = False
) -> list[dict]:
    """Elements, best first -> Features with `id` = rank and the score rounded to 6 decimals."""
    return [
        encode_feature(
            el, id=rank, decimals=decimals, score_decimals=6, closed_property=closed_property, transform=transform
        )
        for rank, el in enumerate(elements)
    ]


def global_frame(ego_pose) -> dict:
    """The `global_frame` member for an ego pose (`scalablemap.schema.Pose`, ego -> global)."""
    return {
        "name": "global",
        "description": "the client's global (map) frame, via the request's ego_pose (ego -> global); "
        "positions [x, y, z] metres; ego points lie on the ground (ego z = 0)",
        "units": "metres",
        "ego_pose": {"translation": list(ego_pose.translation), "rotation": list(ego_pose.rotation)},
    }


def feature_collection(
    elements: list,
    *,
    model_info: dict | None,
    sample_id: str | None = None,
    ego_pose=None,
    decimals: int | None = 3,
    closed_property: bool = False,
    georeference=None,
) -> dict:
    """The profile's FeatureCollection of post-processed elements ({"category", "score", "points" (P, 2) ego
    metres, "closed", "query_id"}, best first). `model_info` is copied into `model`; an `ego_pose` adds
    `global_frame` and `global_features`. With `georeference` (a `scalablemap.geo.GeoReference`) the answer is the
    WGS 84 document instead (`to_wgs84` of the ego one; `ego_pose` is then not needed)."""
    if georeference is not None:
        ego = feature_collection(
            elements, model_info=model_info, sample_id=sample_id, decimals=decimals, closed_property=closed_property
        )
        return to_wgs84(ego, georeference)
    to_global = None
    if ego_pose is not None:
        t, q = ego_pose.translation, ego_pose.rotation

        def to_global(p):
            return ego_to_global(p, t, q)

    kept = [el for el in elements if finite_element(el, decimals, to_global)]
    doc = {
        "type": "FeatureCollection",
        "profile": GEOJSON_PROFILE,
        "frame": EGO_FRAME,
        "model": model_info,
        "sample_id": sample_id,
        "features": encode_features(kept, decimals=decimals, closed_property=closed_property),
    }
    if len(kept) < len(elements):
        doc["dropped_non_finite"] = len(elements) - len(kept)
    if to_global is not None:
        doc["global_frame"] = global_frame(ego_pose)
        doc["global_features"] = encode_features(
            kept, decimals=decimals, closed_property=closed_property, transform=to_global
        )
    return doc


def finite_element(element: Mapping, decimals: int | None = 3, transform=None) -> bool:
    """Whether every number the element would be written with is finite: its score and its points, rounded to
    `decimals`, in the ego frame and (with `transform`) the global one. A non-finite number has no JSON form
    (orjson would write null, the stdlib NaN), so `feature_collection` leaves such an element out (counted in
    `dropped_non_finite`) rather than failing the whole answer."""
    try:
        score = float(element["score"])
        pts = np.asarray(element["points"], dtype=np.float64)
    except (TypeError, ValueError):
        return False
    if not math.isfinite(score) or not np.isfinite(pts).all():
        return False
    with np.errstate(all="ignore"):  # overflow in the transform or the rounding is the finding, not a warning
        for p in (pts,) if transform is None else (pts, np.asarray(transform(pts), dtype=np.float64)):
            if not np.isfinite(p if decimals is None else np.round(p, decimals)).all():
                return False
    return True


def dumps(doc: dict) -> bytes:
    """Deterministic bytes (orjson, insertion-ordered keys), as the service sends them."""
    import orjson  # the serve extra; the client and the stand-in use the stdlib json module

    return orjson.dumps(doc)


# --- decoding: value rules (shared with the evaluation's elements form) ---------------------------------------------
def positions(value: Any, field: str, min_points: int = 2) -> list[list[float]]:
    """A list of at least `min_points` positions [x, y] or [x, y, z] of finite numbers -> [[x, y], ...]."""
    if not isinstance(value, list) or len(value) < min_points:
        raise GeoJSONError(field, f"expected a list of at least {min_points} [x, y] positions")
    out = []
    for i, p in enumerate(value):
        if not isinstance(p, (list, tuple)) or len(p) not in (2, 3):
            raise GeoJSONError(f"{field}[{i}]", "expected a position [x, y] or [x, y, z]")
        xy = []
        for c in p[:2]:
            if isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c):
                raise GeoJSONError(f"{field}[{i}]", f"coordinates must be finite numbers, got {p!r}")
            xy.append(float(c))
        out.append(xy)
    return out


def category(value: Any, field: str) -> str:
    """A class name of `CLASSES`, or its index."""
    if isinstance(value, int) and not isinstance(value, bool):
        if not 0 <= value < len(CLASSES):
            raise GeoJSONError(field, f"class index {value} out of range 0..{len(CLASSES) - 1}")
        return CLASSES[value]
    if not isinstance(value, str) or value not in CLASSES:
        raise GeoJSONError(field, f"unknown category {value!r}; expected one of {list(CLASSES)}")
    return value


def score(value: Any, field: str) -> float:
    """A finite number in [0, 1]."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise GeoJSONError(field, f"score must be a finite number, got {value!r}")
    if not 0.0 <= value <= 1.0:
        raise GeoJSONError(field, f"score must be in [0, 1], got {value!r}")
    return float(value)


def closed_flag(value: Any, field: str) -> bool:
    if not isinstance(value, bool):
        raise GeoJSONError(field, f"closed must be true or false, got {value!r}")
    return value


def close_ring(points: list[list[float]]) -> list[list[float]]:
    """The project's convention: a closed element repeats its first point at the end."""
    return points if points[0] == points[-1] else [*points, list(points[0])]


# --- decoding: documents -------------------------------------------------------------------------------------------
@dataclass
class DecodedCollection:
    """A decoded FeatureCollection: the elements (dicts {"category", "score", "points" [[x, y], ...] ego metres,
    "closed", "query_id", "id", "properties" (the other properties)}, in document order), the `frame`, `model` and
    `sample_id` members as sent, and every other top-level member (`profile`, `global_frame`, ...) in order."""

    elements: list[dict]
    frame: dict | None = None
    model: Any = None
    sample_id: Any = None
    members: dict = field(default_factory=dict)


def decode_feature(feat: Any, index: int) -> dict:
    """One Feature of `features` -> an element dict (see DecodedCollection); errors name `features[index]...`."""
    f = f"features[{index}]"
    if not isinstance(feat, dict):
        raise GeoJSONError(f, "expected a Feature object")
    if "type" in feat and feat["type"] != "Feature":
        raise GeoJSONError(f"{f}.type", f"expected 'Feature', got {feat['type']!r}")
    geom, props = feat.get("geometry"), feat.get("properties")
    if props is None:
        props = {}
    if not isinstance(geom, dict):
        raise GeoJSONError(f"{f}.geometry", "expected a geometry object")
    if not isinstance(props, dict):
        raise GeoJSONError(f"{f}.properties", "expected an object with category and score")
    gtype, coords = geom.get("type"), geom.get("coordinates")
    if gtype == "LineString":
        pts = positions(coords, f"{f}.geometry.coordinates")
        closed = closed_flag(props.get("closed", False), f"{f}.properties.closed")
    elif gtype == "Polygon":
        if not isinstance(coords, list) or not coords:
            raise GeoJSONError(f"{f}.geometry.coordinates", "expected a list of rings")
        pts = positions(coords[0], f"{f}.geometry.coordinates[0]", min_points=4)
        if pts[0] != pts[-1]:
            raise GeoJSONError(f"{f}.geometry.coordinates[0]", "a Polygon ring must end at its first position")
        closed = True
    else:
        raise GeoJSONError(f"{f}.geometry.type", f"expected LineString or Polygon, got {gtype!r}")
    if closed:
        pts = close_ring(pts)
    cat_key = "category" if "category" in props else "class"
    if cat_key not in props:
        raise GeoJSONError(f"{f}.properties.category", "missing")
    if "score" not in props:
        raise GeoJSONError(f"{f}.properties.score", "missing")
    qid = props.get("query_id")
    if qid is not None and (isinstance(qid, bool) or not isinstance(qid, int)):
        raise GeoJSONError(f"{f}.properties.query_id", f"expected an integer, got {qid!r}")
    fid = feat.get("id")
    return {
        "category": category(props[cat_key], f"{f}.properties.{cat_key}"),
        "score": score(props["score"], f"{f}.properties.score"),
        "points": pts,
        "closed": closed,
        "query_id": qid,
        "id": fid if isinstance(fid, (int, str)) and not isinstance(fid, bool) else None,
        "properties": {k: v for k, v in props.items() if k not in KNOWN_PROPERTIES},
    }


def decode_feature_collection(doc: Any) -> DecodedCollection:
    """A profile FeatureCollection (a parsed JSON object) -> DecodedCollection. `type` may be left out; a `frame`
    must be the ego frame, or the document is `scalablemap.geo`'s WGS 84 output, converted back to ego metres.
    Raises GeoJSONError naming the field."""
    if not isinstance(doc, dict):
        raise GeoJSONError("", f"expected a JSON object, got {type(doc).__name__}")
    if "type" in doc and doc["type"] != "FeatureCollection":
        raise GeoJSONError("type", f"expected a GeoJSON FeatureCollection, got {doc['type']!r}")
    if is_wgs84(doc):  # back to ego metres with the document's own georeference (needs the [geo] extra)
        doc = from_wgs84(doc)
    frame = doc.get("frame")
    if frame is not None:
        if not isinstance(frame, dict):
            raise GeoJSONError("frame", "expected an object")
        if frame.get("name", EGO_FRAME_NAME) != EGO_FRAME_NAME:
            raise GeoJSONError("frame.name", f"features must be in the ego frame, got {frame.get('name')!r}")
    features = doc.get("features")
    if not isinstance(features, list):
        raise GeoJSONError("features", "expected a list of features")
    return DecodedCollection(
        elements=[decode_feature(ft, i) for i, ft in enumerate(features)],
        frame=frame,
        model=doc.get("model"),
        sample_id=doc.get("sample_id"),
        members={k: v for k, v in doc.items() if k not in _TOP_MEMBERS},
    )


# --- WGS 84 documents (RFC 7946) ---------------------------------------------------------------------------------------------------
WGS84_FRAME: dict = {
    "name": "wgs84",
    "description": "WGS 84 geographic coordinates (RFC 7946): positions [longitude, latitude] in degrees",
    "axes": {"x": "longitude (east)", "y": "latitude (north)"},
    "units": "degrees",
}


def _convert_geometry(geom: dict, fn, field: str, decimals: int | None) -> dict:
    """A LineString or Polygon with every position mapped by `fn` ((N, 2) -> (N, 2)); Polygon exteriors are wound
    counter-clockwise and holes clockwise in the new coordinates (RFC 7946 section 3.1.6)."""
    if not isinstance(geom, Mapping):
        raise GeoJSONError(field, "expected a geometry object")
    gtype, coords = geom.get("type"), geom.get("coordinates")

    def conv(ps):
        p = fn(np.asarray(ps, dtype=np.float64))
        if decimals is not None:
            p = np.round(p, decimals)
        return p + 0.0

    if gtype == "LineString":
        return {"type": "LineString", "coordinates": conv(positions(coords, f"{field}.coordinates")).tolist()}
    if gtype == "Polygon":
        if not isinstance(coords, list) or not coords:
            raise GeoJSONError(f"{field}.coordinates", "expected a list of rings")
        rings = []
        for k, ring in enumerate(coords):
            r = conv(positions(ring, f"{field}.coordinates[{k}]", min_points=4))
            rings.append(orient_ring(r, clockwise=k > 0).tolist())
        return {"type": "Polygon", "coordinates": rings}
    raise GeoJSONError(f"{field}.type", f"expected LineString or Polygon, got {gtype!r}")


def to_wgs84(doc: Mapping, georef: GeoReference, decimals: int | None = DECIMALS) -> dict:
    """An ego-frame FeatureCollection (the service's profile, or `MapPrediction.to_geojson()`) -> the same features
    as RFC 7946 WGS 84 GeoJSON: [lon, lat] degrees rounded to `decimals`, rings re-wound, `frame` WGS84_FRAME,
    `properties` with the CRS and the georeference. `global_frame`/`global_features` (map metres) are dropped."""
    if not isinstance(doc, Mapping) or not isinstance(doc.get("features"), list):
        raise GeoJSONError("features", "expected a FeatureCollection with a list of features")
    frame = doc.get("frame")
    if isinstance(frame, Mapping) and frame.get("name", "ego") != "ego":
        raise GeoJSONError("frame.name", f"features must be in the ego frame to convert, got {frame.get('name')!r}")
    features = []
    for i, feat in enumerate(doc["features"]):
        if not isinstance(feat, Mapping):
            raise GeoJSONError(f"features[{i}]", "expected a Feature object")
        out = {k: copy.deepcopy(v) for k, v in feat.items() if k != "geometry"}
        out["geometry"] = _convert_geometry(
            feat.get("geometry"), georef.ego_to_lonlat, f"features[{i}].geometry", decimals
        )
        features.append({"type": "Feature", **{k: out[k] for k in ("id", "geometry", "properties") if k in out}})
    result: dict[str, Any] = {"type": "FeatureCollection", "profile": WGS84_PROFILE, "frame": dict(WGS84_FRAME)}
    for key in ("model", "sample_id"):
        if key in doc:
            result[key] = copy.deepcopy(doc[key])
    result["properties"] = {
        "crs": CRS_NAME,
        "crs_description": "WGS 84 longitude, latitude in degrees, [lon, lat] order (RFC 7946); no altitude",
        "decimals": decimals,
        "georeference": georef.to_json(),
        "converted_from": dict(EGO_FRAME),
    }
    result["features"] = features
    for key in ("dropped_non_finite", "timing"):
        if key in doc:
            result[key] = copy.deepcopy(doc[key])
    return result


def is_wgs84(doc: Any) -> bool:
    """Whether a parsed document is this module's WGS 84 output (its `frame` or `profile` says so)."""
    if not isinstance(doc, Mapping):
        return False
    frame = doc.get("frame")
    return doc.get("profile") == WGS84_PROFILE or (isinstance(frame, Mapping) and frame.get("name") == "wgs84")


def from_wgs84(doc: Mapping, georef: GeoReference | None = None, decimals: int | None = 3) -> dict:
    """The inverse of `to_wgs84`: a WGS 84 document -> the ego-frame FeatureCollection (positions rounded to
    `decimals` metres). `georef` defaults to the one the document records in `properties.georeference`."""
    if not isinstance(doc, Mapping) or not isinstance(doc.get("features"), list):
        raise GeoJSONError("features", "expected a FeatureCollection with a list of features")
    if georef is None:
        props = doc.get("properties")
        if not isinstance(props, Mapping) or "georeference" not in props:
            raise GeoJSONError(
                "properties.georeference", "a WGS 84 document needs its georeference to be converted to the ego frame"
            )
        try:
            georef = GeoReference.from_json(props["georeference"])
        except GeoError as e:
            raise GeoJSONError(f"properties.georeference.{e.field}", e.message) from None
    features = []
    for i, feat in enumerate(doc["features"]):
        if not isinstance(feat, Mapping):
            raise GeoJSONError(f"features[{i}]", "expected a Feature object")
        geom = _convert_geometry(feat.get("geometry"), georef.lonlat_to_ego, f"features[{i}].geometry", decimals)
        out = {"type": "Feature"}
        if "id" in feat:
            out["id"] = feat["id"]
        out["geometry"] = geom
        out["properties"] = copy.deepcopy(feat.get("properties"))
        features.append(out)
    result: dict[str, Any] = {"type": "FeatureCollection", "profile": GEOJSON_PROFILE, "frame": dict(EGO_FRAME)}
    for key in ("model", "sample_id"):
        if key in doc:
            result[key] = copy.deepcopy(doc[key])
    result["features"] = features
    return result


__all__ = [
    "ANSWER_CONTRACT",
    "CRS_NAME",
    "DECIMALS",
    "GEOJSON_PROFILE",
    "MEDIA_TYPE",
    "WGS84_FRAME",
    "WGS84_PROFILE",
    "DecodedCollection",
    "GeoJSONError",
    "answer_contract",
    "category",
    "close_ring",
    "closed_flag",
    "decode_feature",
    "decode_feature_collection",
    "dumps",
    "encode_feature",
    "encode_features",
    "encode_geometry",
    "feature_collection",
    "finite_element",
    "from_wgs84",
    "global_frame",
    "is_wgs84",
    "positions",
    "score",
    "to_wgs84",
]
