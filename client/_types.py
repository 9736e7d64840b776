"""Typed results of the client: `MapPrediction` (one sample's vectorized map), `PredictedElement`, `ModelInfo`.

Frame: every coordinate is in the nuScenes ego frame (x forward, y left, z up, metres, origin at the rear axle on
the ground); `MapPrediction.frame` carries the server's description of it. Closed elements (ped crossings,
closed boundary rings) list their ring with the first point repeated at the end.

Wire format (the service's GeoJSON profile, docs/service.md, "Response"): a FeatureCollection whose coordinates are ego
metres, with the foreign members `frame`, `model` and `sample_id`; each Feature is a LineString (open element) or a
Polygon (closed element, exterior ring only), with `properties` holding `category` (or `class`: a name or a
class index), `score`, optional `query_id` and `closed`. Both directions go through
`scalablemap.formats.geojson`, the profile's one owner.
"""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from scalablemap.formats import geojson as G
from scalablemap.geometry import EGO_FRAME
from scalablemap.schema import MapElement


class PredictedElement(MapElement):
    """One predicted element: category, score in [0, 1], points [(x, y), ...] in ego metres, closed flag,
    the decoder query it came from (if the server says), and any other properties the server sent."""

    model_config = ConfigDict(extra="ignore")

    query_id: int | None = None
    id: int | str | None = None  # the Feature's `id` (the service: rank, 0 = best score)
    properties: dict[str, Any] = Field(default_factory=dict)


class ModelInfo(BaseModel):
    """What `GET /v1/model` (and a prediction's `model` member) says about the model; unknown keys are kept."""

    model_config = ConfigDict(extra="allow", protected_namespaces=())

    name: str | None = None
    version: str | None = None
    preset: str | None = None
    checkpoint_sha256: str | None = None
    config_sha256: str | None = None
    classes: list[str] | None = None
    camera_order: list[str] | None = None
    frame: dict[str, Any] | None = None
    x_range: tuple[float, float] | None = None
    y_range: tuple[float, float] | None = None
    input_size: Any = None  # {"height", "width"}: what every camera is resized to (light uploads)


class MapPrediction(BaseModel):
    """The vectorized map of one sample, in the ego frame (see `frame`)."""

    model_config = ConfigDict(extra="forbid", protected_namespaces=())

    elements: list[PredictedElement]
    frame: dict[str, Any] = Field(default_factory=lambda: dict(EGO_FRAME))
    model: dict[str, Any] | None = None
    sample_id: str | None = None
    request_id: str | None = None
    server: str | None = None
    timings: dict[str, float] = Field(default_factory=dict)
    elapsed_ms: float | None = None
    extra: dict[str, Any] = Field(default_factory=dict, repr=False)

    # --- construction ------------------------------------------------------------------------------------------
    @classmethod
    def from_geojson(cls, doc: dict | str | bytes, **fields) -> MapPrediction:
        """Parse the service's FeatureCollection (dict or JSON text). Raises ValueError with the offending feature."""
        if isinstance(doc, (str, bytes, bytearray)):
            doc = json.loads(doc)
        decoded = G.decode_feature_collection(doc)
        elements = [PredictedElement(**e) for e in decoded.elements]
        frame = decoded.frame
        model = decoded.model
        if model is not None and not isinstance(model, dict):
            model = {"name": str(model)}
        sid = decoded.sample_id
        extra = decoded.members
        return cls(
            elements=elements,
            frame=frame if frame is not None else dict(EGO_FRAME),
            model=model,
            sample_id=None if sid is None else str(sid),
            extra=extra,
            **fields,
        )

    @classmethod
    def from_file(cls, path: str | Path) -> MapPrediction:
        p = Path(path)
        try:
            return cls.from_geojson(p.read_bytes())
        except (ValueError, OSError) as e:
            raise ValueError(f"{p}: not a valid prediction file: {e}") from e

    # --- views -------------------------------------------------------------------------------------------------
    @property
    def model_info(self) -> ModelInfo | None:
        return None if self.model is None else ModelInfo.model_validate(self.model)

    def filter(self, score_threshold: float = 0.0, categories=None) -> MapPrediction:
        """A copy keeping the elements with score >= score_threshold (and in `categories`, if given)."""
        keep = [
            e for e in self.elements if e.score >= score_threshold and (categories is None or e.category in categories)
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

    def to_json(self, indent: int | None = None) -> str:
        return json.dumps(self.to_geojson(), indent=indent, allow_nan=False)

    def render(self, path: str | Path | None = None, **kwargs) -> bytes | None:
        """BEV picture (see `scalablemap.client.render.render_bev`): PNG bytes, or None after saving to `path`."""
        from scalablemap.client.render import render_bev, to_png

        img = render_bev(self, **kwargs)
        if path is None:
            return to_png(img)
        img.save(str(path), format="PNG")
        return None


def _element_feature(e: PredictedElement) -> dict:
    """One element as the profile's Feature (positions as given, `properties.closed` kept for a round trip)."""
    el = {
        "category": e.category,
        "score": e.score,
        "points": e.points,
        "closed": e.closed,
        "query_id": e.query_id,
        "properties": e.properties,
    }
    return G.encode_feature(el, id=e.id, closed_property=True)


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
