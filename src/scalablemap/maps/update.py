"""`map build --prior MAP`: add a new build to an existing map, element by element (map frame metres).

A prior element and a new one of the same category are the same element when at least half of the shorter one's
points lie within `ELEMENT_MATCH_M` (scalablemap.formats.mapworld) of the other (crossings: centres within 2 m).
Matched: the geometry of the one seen by more frames (the longer one on a tie), observations and in-view counts added, support recomputed, first_seen /
last_seen widened, the prior's element_id kept. A prior element that the new frames had in view but did not see
keeps its observations while its in-view count grows, so its support falls; it is dropped below `min_support`
(that is how an element that disappeared leaves an updated map; `map diff` reports it). Prior elements the new
frames did not look at are kept as they were; new elements are added with fresh ids.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon

from scalablemap.formats.mapworld import ELEMENT_MATCH_M
from scalablemap.maps.build import BuildOptions
from scalablemap.maps.frames import Frame, MapInputError
from scalablemap.maps.mapfile import MapDocument, MapFeature, read_map, same_origin
from scalablemap.maps.pipeline import CATEGORY_PREFIX


def _sample(f: MapFeature) -> np.ndarray:
    line = LineString(f.points)
    n = max(int(np.ceil(line.length / 1.0)), 2)
    return np.array([line.interpolate(t, normalized=True).coords[0][:2] for t in np.linspace(0, 1, n)])


def same_element(a: MapFeature, b: MapFeature) -> bool:
    if a.category != b.category:
        return False
    if a.category == "ped_crossing":
        return float(np.linalg.norm(a.points[:-1].mean(0) - b.points[:-1].mean(0))) <= 2.0
    pa, pb = _sample(a), _sample(b)
    short, other = (pa, b) if len(pa) <= len(pb) else (pb, a)
    d = shapely.distance(shapely.points(short), LineString(other.points))
    return float((d <= ELEMENT_MATCH_M).mean()) >= 0.5


def _merged(p: MapFeature, n: MapFeature) -> MapFeature:
    po, no = int(p.properties.get("observations", 0)), int(n.properties.get("observations", 0))
    pv, nv = float(p.properties.get("in_view", po)), float(n.properties.get("in_view", no))
    geom = n if (no, len(n.points)) > (po, len(p.points)) else p
    props = dict(n.properties)
    props.update(
        element_id=p.element_id,
        observations=po + no,
        in_view=round(pv + nv, 1),
        support=round(min((po + no) / max(pv + nv, 1.0), 1.0), 4),
        score=round(
            (float(p.properties.get("score", 0)) * pv + float(n.properties.get("score", 0)) * nv) / max(pv + nv, 1e-9),
            4,
        ),
        first_seen=_pick(min, p.properties.get("first_seen"), n.properties.get("first_seen")),
        last_seen=_pick(max, p.properties.get("last_seen"), n.properties.get("last_seen")),
    )
    return MapFeature(p.category, geom.points, geom.closed, props)


def _pick(fn, a, b):
    vals = [v for v in (a, b) if v is not None]
    return fn(vals) if vals else None


def _views(f: MapFeature, windows: list[Polygon]) -> int:
    mid = Point(f.points[len(f.points) // 2]) if f.category != "ped_crossing" else Point(f.points[:-1].mean(0))
    return sum(1 for w in windows if w.contains(mid))


def merge_prior(doc: MapDocument, prior_path, frames: Sequence[Frame], opt: BuildOptions | None = None) -> MapDocument:
    """`doc` with the prior map (a path, or a MapDocument already read) merged in; the prior is only read."""
    opt = opt or BuildOptions()
    prior = prior_path if isinstance(prior_path, MapDocument) else read_map(prior_path)
    prior_path = prior.path
    if not same_origin(prior.origin, doc.origin):
        raise MapInputError(
            "--prior", f"maps of different origins: the prior's is {prior.origin}, the new one's {doc.origin}"
        )
    windows = [Polygon(f.window()) for f in frames]
    used, out = set(), []
    for p in prior.features:
        match = next((j for j, n in enumerate(doc.features) if j not in used and same_element(p, n)), None)
        if match is not None:
            used.add(match)
            out.append(_merged(p, doc.features[match]))
            continue
        views = _views(p, windows)
        obs = int(p.properties.get("observations", 0))
        in_view = float(p.properties.get("in_view", obs)) + views
        support = min(obs / max(in_view, 1.0), 1.0)
        if views == 0 or support >= opt.min_support:
            props = dict(p.properties, in_view=round(in_view, 1), support=round(support, 4))
            out.append(MapFeature(p.category, p.points, p.closed, props))
    out.extend(_fresh_ids([n for j, n in enumerate(doc.features) if j not in used], out))
    members = dict(doc.members)
    members["map"] = dict(members["map"], prior=str(prior_path))
    return MapDocument(doc.profile, doc.origin, out, members)


def _fresh_ids(new: list[MapFeature], existing: list[MapFeature]) -> list[MapFeature]:
    taken = {f.element_id for f in existing}
    counters = dict.fromkeys(CATEGORY_PREFIX, 0)
    out = []
    for f in new:
        while True:
            eid = f"{CATEGORY_PREFIX[f.category]}-{counters[f.category]:05d}"
            counters[f.category] += 1
            if eid not in taken:
                break
        taken.add(eid)
        out.append(MapFeature(f.category, f.points, f.closed, dict(f.properties, element_id=eid)))
    return out
