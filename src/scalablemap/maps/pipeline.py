"""`map build` end to end: label folders -> frames -> aligned frames -> elements -> the map document."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import Polygon

from scalablemap.formats.mapworld import ASSUMED_WINDOW, MAP_PROFILE, METRE_DECIMALS
from scalablemap.maps.align import align_drives
from scalablemap.maps.build import BuildOptions, BuiltElement, build_elements
from scalablemap.maps.faults import fault_point
from scalablemap.maps.frames import Frame, MapInputError, load_frames_report
from scalablemap.maps.mapfile import MapDocument, MapFeature, same_origin

CATEGORY_PREFIX = {"divider": "div", "ped_crossing": "ped", "boundary": "bnd"}


def dataset_origin(manifest: Path | str | None) -> dict | None:
    """The town origin recorded in the dataset.json beside a manifest (`synth --town`), else None."""
    if manifest is None:
        return None
    p = Path(manifest).parent / "dataset.json"
    try:
        meta = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    o = (meta.get("town") or {}).get("origin") if isinstance(meta, dict) else None
    return dict(o) if isinstance(o, dict) and "lat" in o and "lon" in o else None


def resolve_origin(frames: Sequence[Frame], origin: tuple[float, float] | None, manifest) -> dict:
    """The map origin: --origin, else the WGS 84 labels' own (all must agree), else the town's dataset.json."""
    label_origins = [f.origin for f in frames if f.origin is not None]
    for o in label_origins[1:]:
        if not same_origin(o, label_origins[0]):
            raise MapInputError("--labels", f"the WGS 84 labels use different map origins ({label_origins[0]} and {o})")
    if origin is not None:
        chosen = {"lat": float(origin[0]), "lon": float(origin[1]), "ellipsoid": "wgs84"}
        if label_origins and not same_origin(chosen, label_origins[0]):
            raise MapInputError("--origin", f"differs from the WGS 84 labels' origin {label_origins[0]}")
        return chosen
    if label_origins:
        o = label_origins[0]
        return {"lat": float(o["lat"]), "lon": float(o["lon"]), "ellipsoid": o.get("ellipsoid", "wgs84")}
    found = dataset_origin(manifest)
    if found is not None:
        return {"lat": float(found["lat"]), "lon": float(found["lon"]), "ellipsoid": found.get("ellipsoid", "wgs84")}
    raise MapInputError(
        "--origin", "the map needs a geographic origin: give --origin LAT,LON (or WGS 84 labels, or a town manifest)"
    )


def coverage(frames: Sequence[Frame]):
    """The area the frames saw: the union of their windows (map frame)."""
    return shapely.union_all([Polygon(f.window()) for f in frames]).simplify(0.05)


def coverage_member(area) -> dict:
    geom = shapely.geometry.mapping(area)
    return {
        "description": "union of the frames' windows (each label file's model range), map metres",
        "area_m2": round(area.area, 1),
        "map_geometry": json.loads(json.dumps(geom)),
    }


def _timestamps(e: BuiltElement, frames: Sequence[Frame]) -> dict:
    seen = sorted(e.frames, key=lambda i: (frames[i].timestamp or 0, frames[i].sample_id))
    if not seen:
        return {"first_seen": None, "last_seen": None}
    first, last = frames[seen[0]], frames[seen[-1]]
    return {
        "first_seen": first.timestamp,
        "last_seen": last.timestamp,
        "first_sample": first.sample_id,
        "last_sample": last.sample_id,
    }


def to_features(elements: Sequence[BuiltElement], frames: Sequence[Frame]) -> list[MapFeature]:
    counters: dict[str, int] = {}
    out = []
    for e in elements:
        k = counters.get(e.category, 0)
        counters[e.category] = k + 1
        props = {
            "element_id": f"{CATEGORY_PREFIX[e.category]}-{k:05d}",
            "observations": len(e.frames),
            "in_view": round(float(e.in_view), 1),
            "support": round(float(e.support), 4),
            "score": round(float(e.score), 4),
            "drives": len({frames[i].drive_id for i in e.frames}),
            **_timestamps(e, frames),
        }
        out.append(MapFeature(e.category, np.round(e.points, METRE_DECIMALS) + 0.0, e.closed, props))
    return out


def assemble(frames: Sequence[Frame], origin, manifest, opt: BuildOptions):
    """(aligned frames, the map origin, the alignment summary) of frames read from label files."""
    map_origin = resolve_origin(frames, origin, manifest)
    summary: dict = {}
    fault_point("align")
    if opt.align:
        frames, summary = align_drives(frames)
    return list(frames), map_origin, summary


def window_summary(frames: Sequence[Frame]) -> dict:
    """How many frames' label files recorded their window, and how many were read with the assumed one."""
    assumed = sum(f.window_recorded is False for f in frames)
    (x0, x1), (y0, y1) = ASSUMED_WINDOW
    return {
        "recorded": sum(f.window_recorded is True for f in frames),
        "assumed": assumed,
        "assumed_window": {"x_range": [x0, x1], "y_range": [y0, y1]},
        "note": None
        if not assumed
        else f"{assumed} label file(s) record no window (written before it was recorded): read with "
        f"{x1 - x0:g} x {y1 - y0:g} m (x {x0:g}..{x1:g}, y {y0:g}..{y1:g} m)",
    }


def to_document(elements, frames, map_origin, summary, label_dirs, manifest, opt, engine="local") -> MapDocument:
    drive_ids = sorted({f.drive_id for f in frames})
    members = {
        "map": {
            "frames": len(frames),
            "drives": drive_ids,
            "labels": [str(d) for d in label_dirs],
            "manifest": None if manifest is None else str(manifest),
            "engine": engine,
            "options": opt.to_json(),
            "tracks": {d: [np.round(f.translation, 1).tolist() for f in frames if f.drive_id == d] for d in drive_ids},
            "alignment": {"per_drive_mean_correction": summary, "units": "[east m, north m, yaw deg]"},
            "frame_windows": window_summary(frames),
            "properties": "observations: frames that saw the element; in_view: frames that had its place in "
            "view; support = observed / in view; score: fused evidence per view in [0, 1]; first_seen / "
            "last_seen: timestamps (microseconds) of the first and last frame that saw it",
        },
        "coverage": coverage_member(coverage(frames)),
    }
    return MapDocument(MAP_PROFILE, map_origin, to_features(elements, frames), members)


def build_map(
    label_dirs: Sequence[Path | str],
    *,
    manifest: Path | str | None = None,
    origin: tuple[float, float] | None = None,
    options: BuildOptions | None = None,
) -> tuple[MapDocument, list[Frame]]:
    """The map of the labelled frames, and the (aligned) frames it was built from."""
    opt = options or BuildOptions()
    frames, skipped = load_frames_report(label_dirs, manifest)
    frames, map_origin, summary = assemble(frames, origin, manifest, opt)
    elements = build_elements(frames, opt)
    doc = to_document(elements, frames, map_origin, summary, label_dirs, manifest, opt)
    return with_skipped(doc, skipped), frames


MAX_SKIPPED_LISTED = 100


def with_skipped(doc: MapDocument, skipped: Sequence[tuple[str, str]]) -> MapDocument:
    """Record in the map what the build passed over: {"count", "files": [{"path", "why"}] (the first 100)}."""
    listed = [{"path": p, "why": why} for p, why in list(skipped)[:MAX_SKIPPED_LISTED]]
    doc.members["map"]["skipped"] = {"count": len(skipped), "files": listed}
    return doc
