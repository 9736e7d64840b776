"""`map diff`: element-level changes of a new map against a prior one (map frame: x east, y north, metres).

Vocabulary (after ArgoTweak's atomic changes): `added`, `removed`, `moved` (with `distance_m`).
- Lines (dividers, boundaries) are compared piece by piece (about `PIECE_M` metres): a prior piece whose mean
  distance to the new map's lines of its category is at most `--moved-threshold` is unchanged; otherwise, when a
  new line runs beside it (within `SEARCH_M`, roughly parallel, itself away from the prior) it has moved by the
  mean distance between the two; otherwise it was removed. New pieces away from every prior line (and not the
  new place of a moved one) were added. Consecutive pieces of one element with one verdict form one change.
- Crossings are compared whole, by centre distance.
- **Nothing unseen is called removed.** A prior piece is judged only where the new drives looked: inside the
  area seen (the union of the manifest frames' windows, or the new map's own `coverage`), shrunk by `EDGE_M`
  and in view of at least `MIN_VIEWS` frames when a manifest gives the frames. Outside it, nothing is reported.
- Each change carries its evidence: the new element's `observations` and `support` (added, moved) or the number
  of frames that had the place in view and saw nothing there (removed).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon, shape

from scalablemap.formats.mapworld import CHANGE_MATCH_M, CHANGES_PROFILE, METRE_DECIMALS
from scalablemap.geometry import CLASSES, LINE_CLASSES
from scalablemap.maps.frames import MapInputError
from scalablemap.maps.mapfile import (
    MapDocument,
    MapFeature,
    read_changes,
    read_map,
    same_origin,
    write_atomic,
    write_document,
)

PIECE_M = 5.0
SEARCH_M = 8.0
EDGE_M = 2.0
MIN_VIEWS = 2
MIN_CHANGE_M = 6.0  # shorter line changes are not reported (map noise, not edits)
EVIDENCE_VIEWS = 4  # with labels: a place is judged by them when at least this many frames had it in view
SEEN_SUPPORT = 0.6  # ... it is there when seen at least this share of the category's typical support
GONE_SUPPORT = 0.4  # ... and gone when seen at most this share of it
ADDED_M = 2.0  # metres: a new line this far from every prior line of its class is added (closer: map error)
CROSSING_MOVE_M = 5.0  # a crossing gone with a new one this close (and no other) has moved


@dataclass
class ComparedPiece:
    """A few metres of one element of either map, judged against the other map (the diff's unit of comparison;
    the build's tile `scalablemap.maps.build.Piece` is another thing)."""

    element: int  # index of its feature
    k: int  # position along the element
    points: np.ndarray
    verdict: str = "unchanged"
    distance: float = 0.0
    partner: ComparedPiece | None = None  # a moved prior piece: the new piece where it went


@dataclass
class Change:
    kind: str
    category: str
    points: np.ndarray
    closed: bool
    properties: dict = field(default_factory=dict)


def split_line(points: np.ndarray, piece: float = PIECE_M) -> list[np.ndarray]:
    line = LineString(points)
    n = max(int(round(line.length / piece)), 1)
    cuts = np.linspace(0, line.length, n + 1)
    out = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        ts = np.linspace(a, b, max(int(np.ceil((b - a) / 0.5)), 2) + 1)
        out.append(np.array([line.interpolate(t).coords[0][:2] for t in ts]))
    return out


def _tree(features: list[MapFeature], cat: str):
    idx = [i for i, f in enumerate(features) if f.category == cat]
    geoms = [LineString(features[i].points) for i in idx]
    return (shapely.STRtree(geoms) if geoms else None), idx, geoms


def _mean_dist(points: np.ndarray, geoms: list) -> float:
    if not geoms:
        return float("inf")
    return float(min(shapely.distance(shapely.points(points), g).mean() for g in geoms))


def _near(tree, geoms, idx, points, radius) -> list[int]:
    if tree is None:
        return []
    hits = tree.query(LineString(points), predicate="dwithin", distance=radius)
    return sorted(int(h) for h in hits)


def _parallel(a: np.ndarray, g) -> bool:
    """True when line g runs along piece a (their directions within 30 degrees where they are closest)."""
    da = a[-1] - a[0]
    mid = Point(a[len(a) // 2])
    s = g.project(mid)
    p0, p1 = g.interpolate(max(s - 2.0, 0)), g.interpolate(min(s + 2.0, g.length))
    db = np.array(p1.coords[0][:2]) - np.array(p0.coords[0][:2])
    na, nb = np.linalg.norm(da), np.linalg.norm(db)
    return na > 0 and nb > 0 and abs(float(np.dot(da, db))) / (na * nb) >= np.cos(np.radians(30))


@dataclass
class SeenArea:
    """Where the new drives looked: an area (map frame) and, with frames, how many had each place in view."""

    area: object
    windows: list | None = None  # the frames' window polygons (with a manifest)
    evidence: object | None = None  # scalablemap.maps.evidence.Evidence of the new frames, when their labels exist

    typical: dict = field(default_factory=dict)  # category -> median support of the prior's judged places

    def support(self, points: np.ndarray, category: str) -> float | None:
        """Observed / in view of the new frames at `points`, relative to what is typical for the category (the
        model sees some classes more often than others); None without labels or when too few frames looked."""
        if self.evidence is None:
            return None
        o, v = self.evidence.support(points, category)
        if v < EVIDENCE_VIEWS:
            return None
        return (o / v) / max(self.typical.get(category, 1.0), 0.05)

    def calibrate(self, prior: list[MapFeature]) -> None:
        """The typical support of each category over the prior's places that the new frames looked at."""
        for cat in CLASSES:
            vals = []
            for f in prior:
                if f.category != cat:
                    continue
                for p in [f.points] if cat == "ped_crossing" else split_line(f.points):
                    o, v = self.evidence.support(p, cat)
                    if v >= EVIDENCE_VIEWS:
                        vals.append(o / v)
            if vals:
                self.typical[cat] = float(np.median(vals))

    def judged(self, points: np.ndarray) -> bool:
        inner = self.area.buffer(-EDGE_M)
        if not inner.contains(LineString(points) if len(points) > 1 else Point(points[0])):
            return False
        return self.windows is None or self.views(points) >= MIN_VIEWS

    def views(self, points: np.ndarray) -> int:
        if self.windows is None:
            return -1
        mid = Point(points[len(points) // 2])
        return sum(1 for w in self.windows if w.contains(mid))


def seen_from_manifest(manifest: Path) -> SeenArea:
    from scalablemap.maps.frames import Frame, pose_to_2d, read_manifest_info

    wins = []
    for sid, info in read_manifest_info(manifest).items():
        if info.ego_pose is None:
            raise MapInputError(f"{manifest} line {info.line_no}", "a frame without ego_pose: the area seen is unknown")
        t, yaw = pose_to_2d(info.ego_pose, f"{manifest} line {info.line_no}")
        wins.append(Polygon(Frame(sid, "d", None, t, yaw).window()))
    return SeenArea(shapely.union_all(wins), wins)


def seen_from_map(doc: MapDocument) -> SeenArea:
    cov = doc.members.get("coverage")
    if not isinstance(cov, dict) or "map_geometry" not in cov:
        raise MapInputError(doc.path, "the map records no coverage (not from `map build`?): give --manifest")
    try:
        return SeenArea(shape(cov["map_geometry"]))
    except (ValueError, TypeError, AttributeError, KeyError):
        raise MapInputError(f"{doc.path} coverage.map_geometry", "not a valid polygon") from None


def classify_lines(prior: list[MapFeature], new: list[MapFeature], cat: str, thr: float, seen: SeenArea):
    """(prior pieces with verdicts, new pieces with verdicts) for one line category."""
    ptree, pidx, pgeoms = _tree(prior, cat)
    ntree, nidx, ngeoms = _tree(new, cat)
    new_pieces = [ComparedPiece(i, k, p) for i in nidx for k, p in enumerate(split_line(new[i].points))]
    for p in new_pieces:
        near = [pgeoms[j] for j in _near(ptree, pgeoms, pidx, p.points, SEARCH_M)]
        p.distance = _mean_dist(p.points, near)
        p.verdict = "unchanged" if p.distance <= max(thr, ADDED_M) else "added"
    loose = [p for p in new_pieces if p.verdict == "added"]
    loose_geoms = [LineString(p.points) for p in loose]
    ltree = shapely.STRtree(loose_geoms) if loose_geoms else None
    prior_pieces = []
    for i in pidx:
        for k, pts in enumerate(split_line(prior[i].points)):
            pc = ComparedPiece(i, k, pts)
            prior_pieces.append(pc)
            if not seen.judged(pts):
                pc.verdict = "unseen"
                continue
            near = [ngeoms[j] for j in _near(ntree, ngeoms, nidx, pts, SEARCH_M)]
            pc.distance = _mean_dist(pts, near)
            support = seen.support(pts, cat)
            if pc.distance <= thr or (support is not None and support > GONE_SUPPORT):
                continue  # the map has it, or the frames still see it there
            cands = [] if ltree is None else _near(ltree, loose_geoms, None, pts, SEARCH_M)
            cands = [c for c in cands if _parallel(pts, loose_geoms[c]) and _supported(seen, loose[c].points, cat)]
            if cands:
                best = min(cands, key=lambda c: shapely.distance(shapely.points(pts), loose_geoms[c]).mean())
                pc.verdict, pc.partner = "moved", loose[best]
                pc.distance = float(shapely.distance(shapely.points(pts), loose_geoms[best]).mean())
                loose[best].verdict = "moved_to"
            else:
                pc.verdict = "removed"
    for p in loose:
        if p.verdict == "added" and not _supported(seen, p.points, cat):
            p.verdict = "unsupported"
    return prior_pieces, new_pieces


def _supported(seen: SeenArea, points: np.ndarray, cat: str) -> bool:
    """True when the new frames saw `cat` there often enough (always, without labels: the map is the evidence)."""
    s = seen.support(points, cat)
    return s is None or s >= SEEN_SUPPORT


def _runs(pieces: list[ComparedPiece], verdict: str) -> list[list[ComparedPiece]]:
    """Consecutive pieces of one element with this verdict."""
    runs, cur = [], []
    for p in sorted(pieces, key=lambda q: (q.element, q.k)):
        if p.verdict != verdict:
            if cur:
                runs.append(cur)
            cur = []
        elif cur and cur[-1].element == p.element and cur[-1].k == p.k - 1:
            cur.append(p)
        else:
            if cur:
                runs.append(cur)
            cur = [p]
    if cur:
        runs.append(cur)
    return runs


def _run_points(run: list[ComparedPiece]) -> np.ndarray:
    return np.concatenate([run[0].points] + [p.points[1:] for p in run[1:]])


def _evidence(f: MapFeature) -> dict:
    keys = ("observations", "support", "in_view", "score", "first_seen", "last_seen")
    return {k: f.properties.get(k) for k in keys if k in f.properties}


def _length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def line_changes(prior, new, cat, thr, seen: SeenArea) -> list[Change]:
    prior_pieces, new_pieces = classify_lines(prior, new, cat, thr, seen)
    out = []
    for run in _runs(prior_pieces, "removed"):
        pts = _run_points(run)
        if _length(pts) >= MIN_CHANGE_M:
            f = prior[run[0].element]
            ev = {"observations": 0, "in_view": seen.views(pts), "support": 0.0}
            out.append(Change("removed", cat, pts, False, {"element_id": f.element_id, "evidence": ev}))
    for run in _runs(prior_pieces, "moved"):
        pts = _run_points(run)
        if _length(pts) < MIN_CHANGE_M:
            continue
        target = np.concatenate([p.partner.points for p in run if p.partner is not None])
        f = prior[run[0].element]
        partner_el = new[run[0].partner.element]
        props = {
            "element_id": f.element_id,
            "distance_m": round(float(np.mean([p.distance for p in run])), 3),
            "new_element_id": partner_el.element_id,
            "evidence": _evidence(partner_el),
            "prior_map_geometry": {"type": "LineString", "coordinates": np.round(pts, METRE_DECIMALS).tolist()},
        }
        out.append(Change("moved", cat, _order_like(target, pts), False, props))
    for run in _runs(new_pieces, "added"):
        pts = _run_points(run)
        if _length(pts) >= MIN_CHANGE_M:
            f = new[run[0].element]
            out.append(Change("added", cat, pts, False, {"element_id": f.element_id, "evidence": _evidence(f)}))
    return out


def _order_like(points: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """The points of the moved line, as one polyline projected in the order of the prior's."""
    line = LineString(ref)
    s = np.array([line.project(Point(p)) for p in points])
    return points[np.argsort(s, kind="stable")]


def _centre(f: MapFeature) -> np.ndarray:
    return np.asarray(f.points[:-1] if f.closed else f.points).mean(axis=0)


def crossing_changes(prior, new, thr, seen: SeenArea) -> list[Change]:
    pc = [f for f in prior if f.category == "ped_crossing"]
    nc = [f for f in new if f.category == "ped_crossing"]
    used: set[int] = set()
    out = []
    for f in pc:
        c = _centre(f)
        if not seen.judged(c[None]):
            continue
        d = [float(np.linalg.norm(_centre(g) - c)) for g in nc]
        j = int(np.argmin(d)) if d else -1
        if j >= 0 and d[j] <= max(thr, 2.0):
            used.add(j)
            continue
        support = seen.support(f.points, "ped_crossing")
        if support is not None and support > GONE_SUPPORT:
            continue  # the frames still see it there
        if j >= 0 and d[j] <= CROSSING_MOVE_M and j not in used:
            used.add(j)
            props = {
                "element_id": f.element_id,
                "distance_m": round(d[j], 3),
                "new_element_id": nc[j].element_id,
                "evidence": _evidence(nc[j]),
                "prior_map_geometry": {"type": "Polygon", "coordinates": [np.round(f.points, METRE_DECIMALS).tolist()]},
            }
            out.append(Change("moved", "ped_crossing", nc[j].points, True, props))
            continue
        ev = {"observations": 0, "in_view": seen.views(c[None]), "support": 0.0}
        out.append(Change("removed", "ped_crossing", f.points, True, {"element_id": f.element_id, "evidence": ev}))
    for j, g in enumerate(nc):
        if j in used:
            continue
        d = [float(np.linalg.norm(_centre(f) - _centre(g))) for f in pc]
        if (not d or min(d) > max(thr, 2.0)) and _supported(seen, g.points, "ped_crossing"):
            out.append(
                Change("added", "ped_crossing", g.points, True, {"element_id": g.element_id, "evidence": _evidence(g)})
            )
    return out


def diff_maps(prior: MapDocument, new: MapDocument, seen: SeenArea, thr: float = 1.0) -> list[Change]:
    if not same_origin(prior.origin, new.origin):
        raise MapInputError(
            new.path, f"maps of different origins: the prior's is {prior.origin}, this one's {new.origin}"
        )
    out = []
    for cat in LINE_CLASSES:
        out.extend(line_changes(prior.features, new.features, cat, thr, seen))
    out.extend(crossing_changes(prior.features, new.features, thr, seen))
    return out


# --- scoring and the command ---------------------------------------------------------------------------------------


def _judged_share(f: MapFeature, seen: SeenArea) -> bool:
    pts = f.points[:-1] if f.closed else f.points
    if f.category == "ped_crossing" or len(pts) < 2:
        return seen.judged(pts.mean(axis=0)[None])
    pieces = split_line(f.points)
    return np.mean([seen.judged(p) for p in pieces]) >= 0.5


def still_mapped(removed: MapFeature, new: MapDocument) -> bool:
    """Whether `new` still has an element of the removed one's class over it: its points lie, on average, within
    CHANGE_MATCH_M of the new map's elements of that class. Such a removal is invisible against any prior (the
    true one and one the same model built alike): the new map says the paint is still there."""
    lines = [LineString(f.points) for f in new.features if f.category == removed.category and len(f.points) >= 2]
    if not lines:
        return False
    near = shapely.distance(shapely.points(removed.points), shapely.union_all(lines))
    return float(near.mean()) <= CHANGE_MATCH_M


def score_changes(reported: list[Change], truth: MapDocument, seen: SeenArea, new: MapDocument | None = None) -> dict:
    """Precision and recall of `reported` against the known edits inside the area seen; with the new map, also how
    many known removals it still maps (`by_kind.removed.still_in_new_map`: no prior can show those)."""
    known = [f for f in truth.features if _judged_share(f, seen)]
    hit = np.zeros(len(known), bool)
    tp = 0
    for r in reported:
        ok = False
        for k, t in enumerate(known):
            if t.properties.get("change") != r.kind or t.category != r.category:
                continue
            if shapely.distance(shapely.points(r.points), LineString(t.points)).mean() <= CHANGE_MATCH_M:
                hit[k] = ok = True
        tp += ok
    by_kind = {}
    for kind in ("added", "removed", "moved"):
        rk = [r for r in reported if r.kind == kind]
        kk = [i for i, t in enumerate(known) if t.properties.get("change") == kind]
        by_kind[kind] = {"reported": len(rk), "known_in_area_seen": len(kk), "recalled": int(hit[kk].sum())}
    if new is not None:
        gone = [i for i, t in enumerate(known) if t.properties.get("change") == "removed"]
        kept = [i for i in gone if still_mapped(known[i], new)]
        by_kind["removed"]["still_in_new_map"] = len(kept)
        by_kind["removed"]["still_in_new_map_recalled"] = int(hit[kept].sum())
    return {
        "precision": tp / len(reported) if reported else float("nan"),
        "recall": float(hit.mean()) if len(known) else float("nan"),
        "reported": len(reported),
        "true_positives": tp,
        "known_in_area_seen": len(known),
        "known_total": len(truth.features),
        "by_kind": by_kind,
        "match_distance_m": CHANGE_MATCH_M,
    }


def changes_document(changes: list[Change], origin: dict, meta: dict) -> MapDocument:
    feats = []
    for i, c in enumerate(changes):
        props = {k: v for k, v in c.properties.items() if k != "prior_map_geometry"}
        extra = (
            {"prior_map_geometry": c.properties["prior_map_geometry"]} if "prior_map_geometry" in c.properties else {}
        )
        props = {"change": c.kind, **props, "change_id": f"chg-{i:05d}"}
        feats.append(MapFeature(c.category, np.round(c.points, METRE_DECIMALS) + 0.0, c.closed, props, extra))
    return MapDocument(CHANGES_PROFILE, origin, feats, {"diff": meta})


def new_frames(doc: MapDocument, labels, manifest):
    """The frames the new map was built from (its recorded label folders, or `labels`), aligned as the build
    aligned them; None when those labels are not there (the diff then judges by the map alone)."""
    from scalablemap.maps.align import align_drives
    from scalablemap.maps.frames import load_frames_report

    meta = doc.members.get("map") or {}
    dirs = labels or [Path(d) for d in meta.get("labels") or []]
    if not dirs or not all(Path(d).is_dir() for d in dirs):
        return None
    man = manifest or (Path(meta["manifest"]) if meta.get("manifest") and Path(meta["manifest"]).is_file() else None)
    frames, skipped = load_frames_report(dirs, man)
    if skipped:
        print(
            f"evidence: skipped {len(skipped)} label file(s) or index line(s), first: {skipped[0][0]}: {skipped[0][1]}"
        )
    if (meta.get("options") or {}).get("align", True):
        frames, _ = align_drives(frames)
    return frames


def diff_main(args) -> int:
    """`map diff`: every input read and checked first (both maps, the known changes, the manifest, the labels),
    then the diff; the outputs are written last, atomically (a failed command leaves none)."""
    from scalablemap.maps.evidence import Evidence

    prior, new = read_map(args.prior), read_map(args.map)
    if not same_origin(prior.origin, new.origin):
        raise MapInputError(
            new.path, f"maps of different origins: the prior's is {prior.origin}, this one's {new.origin}"
        )
    truth = read_changes(args.truth_changes) if args.truth_changes is not None else None
    seen = seen_from_manifest(args.manifest) if args.manifest is not None else seen_from_map(new)
    if isinstance(prior.members.get("coverage"), dict):  # a built prior knows only what its own drives saw
        seen.area = seen.area.intersection(seen_from_map(prior).area)
    frames = new_frames(new, args.labels, args.manifest)
    if frames is not None:
        seen.evidence = Evidence(frames)
        seen.calibrate(prior.features)
    changes = diff_maps(prior, new, seen, args.moved_threshold)
    meta = {
        "prior": str(args.prior),
        "map": str(args.map),
        "moved_threshold_m": args.moved_threshold,
        "area_seen": ("manifest windows" if args.manifest is not None else "the map's coverage")
        + (" within the prior's coverage" if isinstance(prior.members.get("coverage"), dict) else ""),
        "area_seen_m2": round(float(seen.area.area), 1),
    }
    report = score_changes(changes, truth, seen, new) if truth is not None else None
    write_document(args.out, changes_document(changes, new.origin, meta))
    if report is not None and args.json is not None:
        write_atomic(Path(args.json), (json.dumps(report, indent=2) + "\n").encode("utf-8"))
    counts = {k: sum(c.kind == k for c in changes) for k in ("added", "removed", "moved")}
    print(
        f"changes: {len(changes)} ({', '.join(f'{v} {k}' for k, v in counts.items())}) over "
        f"{seen.area.area / 1e6:.3f} km2 seen; nothing outside it is judged"
    )
    print(f"output: {args.out} (RFC 7946, WGS 84 [lon, lat] degrees; map_geometry in map metres)")
    if report is not None:
        print(
            f"against {args.truth_changes}: precision {report['precision']:.3f}, recall {report['recall']:.3f} "
            f"({report['known_in_area_seen']} of {report['known_total']} known changes in the area seen)"
        )
    return 0
