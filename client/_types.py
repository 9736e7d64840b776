"""Typed results of the client: `MapPrediction` (one sample's vectorized map), `PredictedElement`, `ModelInfo`.

Frame: every coordinate is in the nuScenes ego frame (x forward, y left, z up, metres, origin at the rear axle on
the ground); `MapPrediction.frame` carries the server's description of it. Closed elements (ped crossings,
closed boundary rings) list their ring with the first point repeated at the end.

Wire format (the service's GeoJSON profile, serving-notes §7): a FeatureCollection whose coordinates are ego
metres, with the foreign members `frame`, `model` and `sample_id`; each Feature is a LineString (open element) or a
Polygon (closed element, exterior ring only), with `properties` holding `category` (or `class`: a name or a
class index), `score`, optional `query_id` and `closed`.
"""

from __future__ import annotations

import copy
import json
import math
import re
from pathlib import Path
from typing import Any, Optional, Union

from pydantic import BaseModel, ConfigDict, Field

from scalablemap.geometry import CLASSES, EGO_FRAME
from scalablemap.schema import MapElement

_KNOWN_PROPS = {"category", "class", "score", "query_id", "closed"}


class PredictedElement(MapElement):
    """One predicted element: category, score in [0, 1], points [(x, y), ...] in ego metres, closed flag,
    the decoder query it came from (if the server says), and any other properties the server sent."""

    model_config = ConfigDict(extra="ignore")

    query_id: Optional[int] = None
    id: Optional[Union[int, str]] = None  # the Feature's `id` (the service: rank, 0 = best score)
    properties: dict[str, Any] = Field(default_factory=dict)


class ModelInfo(BaseModel):
    """What `GET /v1/model` (and a prediction's `model` member) says about the model; unknown keys are kept."""

    model_config = ConfigDict(extra="allow", protected_namespaces=())

    name: Optional[str] = None
    version: Optional[str] = None
    preset: Optional[str] = None
    checkpoint_sha256: Optional[str] = None
    config_sha256: Optional[str] = None
    classes: Optional[list[str]] = None
    camera_order: Optional[list[str]] = None
    frame: Optional[dict[str, Any]] = None
    x_range: Optional[tuple[float, float]] = None
    y_range: Optional[tuple[float, float]] = None


class MapPrediction(BaseModel):
    """The vectorized map of one sample, in the ego frame (see `frame`)."""

    model_config = ConfigDict(extra="forbid", protected_namespaces=())

    elements: list[PredictedElement]
    frame: dict[str, Any] = Field(default_factory=lambda: dict(EGO_FRAME))
    model: Optional[dict[str, Any]] = None
    sample_id: Optional[str] = None
    request_id: Optional[str] = None
    server: Optional[str] = None
    timings: dict[str, float] = Field(default_factory=dict)
    elapsed_ms: Optional[float] = None
    extra: dict[str, Any] = Field(default_factory=dict, repr=False)

    # --- construction ------------------------------------------------------------------------------------------
    @classmethod
    def from_geojson(cls, doc: Union[dict, str, bytes], **fields) -> "MapPrediction":
        """Parse the service's FeatureCollection (dict or JSON text). Raises ValueError with the offending feature."""
        if isinstance(doc, (str, bytes, bytearray)):
            doc = json.loads(doc)
        if not isinstance(doc, dict):
            raise ValueError(f"prediction must be a JSON object, got {type(doc).__name__}")
        if doc.get("type") != "FeatureCollection":
            raise ValueError(f"prediction must be a GeoJSON FeatureCollection, got type={doc.get('type')!r}")
        feats = doc.get("features")
        if not isinstance(feats, list):
            raise ValueError("FeatureCollection has no 'features' list")
        elements = [_parse_feature(f, i) for i, f in enumerate(feats)]
        frame = doc.get("frame")
        if frame is not None and not isinstance(frame, dict):
            raise ValueError("'frame' must be an object")
        model = doc.get("model")
        if model is not None and not isinstance(model, dict):
            model = {"name": str(model)}
        sid = doc.get("sample_id")
        extra = {k: v for k, v in doc.items() if k not in ("type", "features", "frame", "model", "sample_id")}
        return cls(
            elements=elements,
            frame=frame if frame is not None else dict(EGO_FRAME),
            model=model,
            sample_id=None if sid is None else str(sid),
            extra=extra,
            **fields,
        )

    @classmethod
    def from_file(cls, path: Union[str, Path]) -> "MapPrediction":
        p = Path(path)
        try:
            return cls.from_geojson(p.read_bytes())
        except (ValueError, OSError) as e:
            raise ValueError(f"{p}: not a valid prediction file: {e}") from e

    # --- views -------------------------------------------------------------------------------------------------
    @property
    def model_info(self) -> Optional[ModelInfo]:
        return None if self.model is None else ModelInfo.model_validate(self.model)

    def filter(self, score_threshold: float = 0.0, categories=None) -> "MapPrediction":
        """A copy keeping the elements with score >= score_threshold (and in `categories`, if given)."""
        keep = [
            e
            for e in self.elements
            if e.score >= score_threshold and (categories is None or e.category in categories)
        ]
        return self.model_copy(update={"elements": keep})

    def to_geojson(self) -> dict:
        """The FeatureCollection (ego metres, foreign members frame/model/sample_id), as the service sends it."""
        doc: dict[str, Any] = {"type": "FeatureCollection"}
        doc.update(copy.deepcopy(self.extra))
        doc["frame"] = copy.deepcopy(self.frame)
        if self.model is not None:
            doc["model"] = copy.deepcopy(self.model)
        doc["sample_id"] = self.sample_id
        doc["features"] = [_element_feature(e) for e in self.elements]
        return doc

    def to_json(self, indent: Optional[int] = None) -> str:
        return json.dumps(self.to_geojson(), indent=indent, allow_nan=False)

    def render(self, path: Union[str, Path, None] = None, **kwargs) -> Optional[bytes]:
        """BEV picture (see `scalablemap.client.render.render_bev`): PNG bytes, or None after saving to `path`."""
        from scalablemap.client.render import render_bev, to_png

        img = render_bev(self, **kwargs)
        if path is None:
            return to_png(img)
        img.save(str(path), format="PNG")
        return None


def _category(props: dict, where: str) -> str:
    cat = props.get("category", props.get("class", props.get("label")))
    if isinstance(cat, bool):
        raise ValueError(f"{where}: bad category {cat!r}")
    if isinstance(cat, int):
        if not 0 <= cat < len(CLASSES):
            raise ValueError(f"{where}: class index {cat} out of range 0..{len(CLASSES) - 1}")
        return CLASSES[cat]
    if cat not in CLASSES:
        raise ValueError(f"{where}: unknown category {cat!r}; expected one of {list(CLASSES)}")
    return cat


def _xy_list(coords: Any, where: str) -> list[tuple[float, float]]:
    if not isinstance(coords, list) or len(coords) < 2:
        raise ValueError(f"{where}: needs a list of at least 2 positions")
    out = []
    for j, p in enumerate(coords):
        if not isinstance(p, (list, tuple)) or not 2 <= len(p) <= 3:
            raise ValueError(f"{where}: position {j} must be [x, y] or [x, y, z]")
        x, y = float(p[0]), float(p[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"{where}: position {j} is not finite")
        out.append((x, y))
    return out


def _parse_feature(f: Any, i: int) -> PredictedElement:
    where = f"features[{i}]"
    if not isinstance(f, dict) or f.get("type") != "Feature":
        raise ValueError(f"{where}: not a GeoJSON Feature")
    props = f.get("properties") or {}
    geom = f.get("geometry")
    if not isinstance(props, dict) or not isinstance(geom, dict):
        raise ValueError(f"{where}: needs 'geometry' and 'properties' objects")
    gtype = geom.get("type")
    coords = geom.get("coordinates")
    if gtype == "LineString":
        pts = _xy_list(coords, f"{where}.geometry")
        closed = bool(props.get("closed", False))
    elif gtype == "Polygon":
        if not isinstance(coords, list) or not coords:
            raise ValueError(f"{where}.geometry: Polygon without rings")
        pts = _xy_list(coords[0], f"{where}.geometry ring 0")
        closed = True
    else:
        raise ValueError(f"{where}: geometry type {gtype!r} is not LineString or Polygon")
    if closed and pts[0] != pts[-1]:
        pts.append(pts[0])
    score = props.get("score", 1.0)
    qid = props.get("query_id")
    try:
        return PredictedElement(
            category=_category(props, where),
            score=float(score),
            points=pts,
            closed=closed,
            query_id=None if qid is None else int(qid),
            id=f.get("id") if isinstance(f.get("id"), (int, str)) and not isinstance(f.get("id"), bool) else None,
            properties={k: v for k, v in props.items() if k not in _KNOWN_PROPS},
        )
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: {e}") from e


def _element_feature(e: PredictedElement) -> dict:
    pts = [[float(x), float(y)] for x, y in e.points]
    if e.closed:
        if pts[0] != pts[-1]:
            pts.append(pts[0])
        geom = ({"type": "Polygon", "coordinates": [pts]} if len(pts) >= 4
                else {"type": "LineString", "coordinates": pts})
    else:
        geom = {"type": "LineString", "coordinates": pts}
    props: dict[str, Any] = dict(e.properties)
    props.update({"category": e.category, "score": float(e.score), "closed": bool(e.closed)})
    if e.query_id is not None:
        props["query_id"] = int(e.query_id)
    feat: dict[str, Any] = {"type": "Feature"}
    if e.id is not None:
        feat["id"] = e.id
    feat.update({"geometry": geom, "properties": props})
    return feat


# --- timing headers ------------------------------------------------------------------------------------------
_NUM = re.compile(r"^-?\d+(\.\d+)?([eE][-+]?\d+)?$")


def parse_timing_headers(headers) -> dict[str, float]:
    """Stage durations in ms from `Server-Timing` (`name;dur=1.5, other;dur=2`) and `X-Timing` (the same syntax,
    `name=1.5, other=2`, or a JSON object). Unparseable entries are skipped; X-Timing wins on conflicts."""
    out: dict[str, float] = {}
    st = headers.get("server-timing")
    if st:
        out.update(_parse_server_timing(st))
    xt = headers.get("x-timing")
    if xt:
        xt = xt.strip()
        if xt.startswith("{"):
            try:
                doc = json.loads(xt)
                for k, v in doc.items():
                    if isinstance(v, (int, float)) and not isinstance(v, bool):
                        out[str(k)] = float(v)
            except ValueError:
                pass
        else:
            out.update(_parse_server_timing(xt))
    return out


def _parse_server_timing(value: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for entry in value.split(","):
        parts = [p.strip() for p in entry.split(";")]
        head = parts[0]
        if not head:
            continue
        if "=" in head and len(parts) == 1:  # name=1.5
            name, _, num = head.partition("=")
            num = num.strip().removesuffix("ms")
            if _NUM.match(num):
                out[name.strip()] = float(num)
            continue
        for p in parts[1:]:
            k, _, v = p.partition("=")
            if k.strip().lower() == "dur" and _NUM.match(v.strip().strip('"')):
                out[head] = float(v.strip().strip('"'))
    return out


__all__ = ["MapPrediction", "ModelInfo", "PredictedElement", "parse_timing_headers"]
