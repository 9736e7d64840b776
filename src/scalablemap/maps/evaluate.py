"""`map eval`: a built map scored per frame window (MapTR chamfer AP) and as a whole against a town truth.

Window scores: for each frame, the map is clipped to that frame's 120 x 30 m window at the frame's TRUE pose
(truth-poses.jsonl beside the manifest, else the manifest's pose), brought into that ego frame and scored against
the frame's own ground truth (the manifest's `vectors`) with the project's chamfer AP (the same thresholds and
distance bands as `scalablemap eval`); a map shifted by pose error pays for it. The per-frame labels are scored on
the same windows, side by side. A line of the map clipped to a window is one prediction per piece, with the
element's fused score; a crossing is clipped as a polygon.

Whole-map figures, per category, over the area the drives saw (the union of the windows at the true poses):
- a map element is a true positive when the mean distance from its points to the truth of its category is at
  most 1.0 m and it is not a duplicate (over half of its points near truth that a better-scored map element
  already covers); precision = TP / map elements;
- a truth element is recalled when the mean distance from its points to the true-positive map elements is at
  most 1.0 m; recall = recalled / truth elements;
- length covered: the share of the truth's length within 1.0 m of a map element of its category.
Elements are clipped to the seen area first (pieces shorter than 1 m dropped).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from scalablemap.evaluation.chamfer import evaluate, greedy_tpfp, resample_polylines, voc_area_ap
from scalablemap.formats.mapworld import ELEMENT_MATCH_M as MATCH_M
from scalablemap.geometry import CLASSES as CATS
from scalablemap.maps.frames import WINDOW_X, WINDOW_Y, Frame, MapInputError, manifest_samples, pose_to_2d
from scalablemap.maps.mapfile import MapFeature, read_map, read_town, same_origin
from scalablemap.shapes import GT_MARGIN_M, clip_lines, clip_polygon


def read_truth_poses(path: Path) -> dict[str, dict]:
    out = {}
    for i, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not raw.strip():
            continue
        try:
            d = json.loads(raw)
            out[str(d["sample_id"])] = d["ego_pose"]
        except (ValueError, KeyError, TypeError):
            raise MapInputError(f"{path} line {i}", "expected {sample_id, ego_pose}") from None
    return out


def window_frames(manifest: Path, truth_poses: Path | None) -> list[Frame]:
    """The manifest's frames at their TRUE poses (no elements)."""
    tp_path = truth_poses or Path(manifest).parent / "truth-poses.jsonl"
    if truth_poses is not None and not tp_path.exists():
        raise MapInputError("--truth-poses", f"{tp_path} does not exist")
    poses = read_truth_poses(tp_path) if tp_path.exists() else {}
    frames = []
    for line_no, s in manifest_samples(manifest):
        pose = poses.get(s.sample_id) or (s.ego_pose.model_dump() if s.ego_pose is not None else None)
        if pose is None:
            raise MapInputError(f"{manifest} line {line_no}", "a frame without ego_pose cannot be placed")
        t, yaw = pose_to_2d(pose, f"{manifest} line {line_no}")
        frames.append(Frame(s.sample_id, s.drive_id or "drive", None, t, yaw))
    return frames


def clip_feature(f: MapFeature, frame: Frame) -> list[dict]:
    """One map (or truth) element cut to a frame's window, in its ego frame: THE routine that cuts both sides of
    `map eval`, by the ground truth's rules (`scalablemap.data.gt`): a divider's parts are each an instance; a
    boundary is cut to the window shrunk by the GT margin and its parts that meet end to end are one (a kerb
    ring's start is no cut); a crossing is clipped as a polygon."""
    ego = frame.to_ego(f.points)
    score = float(f.properties.get("score", 1.0))
    if f.category == "ped_crossing" and f.closed:
        parts = [np.asarray(p.exterior.coords) for p in clip_polygon(ego, WINDOW_X, WINDOW_Y)]
        return [{"category": f.category, "points": p, "closed": True, "score": score} for p in parts]
    if f.category == "boundary":
        parts = clip_lines(ego, WINDOW_X, WINDOW_Y, margin=-GT_MARGIN_M, merge=True)
    else:
        parts = clip_lines(ego, WINDOW_X, WINDOW_Y, merge=False)
    return [{"category": f.category, "points": p, "closed": False, "score": score} for p in parts]


def map_windows(features: Sequence[MapFeature], frames: Sequence[Frame]) -> dict[str, list[dict]]:
    """sample_id -> the elements clipped to that frame's window (`clip_feature`), in its ego frame."""
    geoms = [LineString(f.points) for f in features]
    tree = shapely.STRtree(geoms) if geoms else None
    out = {}
    for fr in frames:
        preds = []
        if tree is not None:
            for k in sorted(int(i) for i in tree.query(Polygon(fr.window()), predicate="intersects")):
                preds.extend(clip_feature(features[k], fr))
        out[fr.sample_id] = preds
    return out


def label_windows(
    label_dirs: Sequence[Path], frames: Sequence[Frame], allow_missing: bool, manifest
) -> tuple[dict, dict]:
    """(sample_id -> the per-frame labels' elements, {"missing_samples", "skipped"}). Labels of samples the
    manifest lacks are refused (naming the towns); manifest frames without labels are an error that counts
    them unless `allow_missing`; damaged files are skipped and named, as `map build` does."""
    from scalablemap.maps.frames import LabelSkipped, ReadResult, label_jobs, read_checked, settle

    ids = {f.sample_id for f in frames}
    jobs, passed = label_jobs(label_dirs)
    results = []
    for j in jobs:
        try:
            rec, els = read_checked(j)
        except LabelSkipped as e:
            results.append(ReadResult(j.path, None, skipped=e.message))
            continue
        results.append(ReadResult(j.path, rec.sample_id, elements=els, in_manifest=rec.sample_id in ids))
    skipped = settle(results, manifest, ids)
    preds: dict[str, list[dict]] = {}
    for r in results:
        if r.skipped is None and r.sample_id not in preds:
            preds[r.sample_id] = r.elements
    missing = len(ids) - len(preds)
    if missing and not allow_missing:
        first = next(f.sample_id for f in frames if f.sample_id not in preds)
        why = f"; {len(skipped)} damaged file(s) skipped, first: {skipped[0][0]}: {skipped[0][1]}" if skipped else ""
        raise MapInputError(
            "--labels", f"{missing} of the manifest's {len(ids)} frames have no label (first: {first!r}{why}); "
            "give every frame's labels, or --allow-missing to score those frames as empty"
        )  # fmt: skip
    return preds, {"missing_samples": missing, "skipped": [{"path": p, "why": w} for p, w in passed + skipped]}


def _clip_to_area(features: Sequence[MapFeature], area, category: str) -> list[tuple[np.ndarray, float]]:
    """(points sampled every 0.5 m, score) of each piece of the category's features inside `area`."""
    out = []
    for f in features:
        if f.category != category:
            continue
        part = LineString(f.points).intersection(area)
        for g in getattr(part, "geoms", [part]):
            if g.geom_type == "LineString" and g.length >= 1.0:
                n = max(int(np.ceil(g.length / 0.5)), 2)
                pts = np.asarray([g.interpolate(t, normalized=True).coords[0] for t in np.linspace(0, 1, n)])
                out.append((pts[:, :2], float(f.properties.get("score", 1.0))))
    return out


def _distances(points: np.ndarray, others: list[np.ndarray]) -> np.ndarray:
    if not others:
        return np.full(len(points), np.inf)
    tree = shapely.STRtree([LineString(o) for o in others])
    _, d = tree.query_nearest(shapely.points(points), return_distance=True, all_matches=False)
    return d


def category_figures(truth: list, built: list) -> dict:
    truth_pts = [t for t, _ in truth]
    order = sorted(range(len(built)), key=lambda k: -built[k][1])
    tp, tp_lines = 0, []
    covered = [np.zeros(len(t), bool) for t in truth_pts]
    for k in order:
        pts = built[k][0]
        if not truth_pts or _distances(pts, truth_pts).mean() > MATCH_M:
            continue
        near_claimed = _claimed_fraction(pts, truth_pts, covered)
        if near_claimed > 0.5:
            continue  # a duplicate of a better-scored element
        tp += 1
        tp_lines.append(pts)
        for t, cov in zip(truth_pts, covered):
            cov |= _distances(t, [pts]) <= MATCH_M
    recalled = sum(_distances(t, tp_lines).mean() <= MATCH_M for t in truth_pts)
    all_built = [b for b, _ in built]
    lengths = [_length(t) for t in truth_pts]
    near = [(_distances(t, all_built) <= MATCH_M).mean() * L for t, L in zip(truth_pts, lengths)]
    return {
        "precision": tp / len(built) if built else float("nan"),
        "recall": recalled / len(truth_pts) if truth_pts else float("nan"),
        "map_elements": len(built),
        "truth_elements": len(truth_pts),
        "length_covered": float(sum(near) / sum(lengths)) if lengths else float("nan"),
        "truth_length_m": round(float(sum(lengths)), 1),
    }


def _claimed_fraction(pts, truth_pts, covered) -> float:
    """The share of `pts` whose nearest truth point is already covered by an accepted element."""
    allp = np.concatenate(truth_pts)
    cov = np.concatenate(covered)
    tree = shapely.STRtree(shapely.points(allp))
    _, j = tree.query_nearest(shapely.points(pts), all_matches=False)
    return float(cov[j].mean())


def _length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def whole_map(built: Sequence[MapFeature], truth: Sequence[MapFeature], area) -> dict:
    per = {c: category_figures(_clip_to_area(truth, area, c), _clip_to_area(built, area, c)) for c in CATS}
    tp = sum(v["precision"] * v["map_elements"] for v in per.values() if v["map_elements"])
    n_map = sum(v["map_elements"] for v in per.values())
    n_truth = sum(v["truth_elements"] for v in per.values())
    rec = sum(v["recall"] * v["truth_elements"] for v in per.values() if v["truth_elements"])
    return {
        "precision": tp / n_map if n_map else float("nan"),
        "recall": rec / n_truth if n_truth else float("nan"),
        "per_class": per,
        "area_seen_m2": round(float(area.area), 1),
        "match_distance_m": MATCH_M,
    }


def _summary(res: dict) -> dict:
    return {
        "mAP": res["mAP"],
        "AP": {k: v["mean"] for k, v in res["AP"].items()},
        "AP_by_threshold": res["AP"],
        "bands": res["bands"],
        "samples": res["samples"],
        "num_pred": res["num_pred"],
        "num_gt": res["num_gt"],
    }


def evaluate_map(map_path, truth_path, manifest, *, labels=None, truth_poses=None, allow_missing=False) -> dict:
    """`map eval`: every input is read and checked first (the map, the truth, the manifest, the labels), then
    scored: window scores of the map (and of the labels), whole-map figures and GlobalMapNet's global AP."""
    built, truth = read_map(map_path), read_town(truth_path)
    if not same_origin(built.origin, truth.origin):
        raise MapInputError(map_path, f"the map's origin {built.origin} is not the truth's {truth.origin}")
    frames = window_frames(Path(manifest), truth_poses)
    _same_town(truth, frames, truth_path, manifest)
    preds, label_info = label_windows(labels, frames, allow_missing, manifest) if labels else (None, None)
    if labels and not preds:
        raise MapInputError("--labels", "no labelled sample of the manifest in these folders")
    gts = {k: [{"category": e["category"], "points": e["points"], "closed": e["closed"]} for e in v]
           for k, v in map_windows(truth.features, frames).items()}  # fmt: skip
    report: dict = {
        "frames": len(frames),
        "frame": "scores in the frames' ego windows at their true poses; the map and the truth cut by one "
        "routine (maps.evaluate.clip_feature)",
    }
    report["map"] = _summary(evaluate(gts, map_windows(built.features, frames)))
    if preds is not None:
        report["per_frame"] = _summary(evaluate(gts, preds))
        report["per_frame"].update(label_info)
        report["gain"] = report["map"]["mAP"] - report["per_frame"]["mAP"]
    area = shapely.union_all([Polygon(f.window()) for f in frames])
    report["map"]["whole_map"] = whole_map(built.features, truth.features, area)
    report["gap"] = global_ap(built.features, truth.features, area)
    return report


def _same_town(truth, frames, truth_path, manifest) -> None:
    """A town truth and a manifest of another town (or of its edited version) are refused, naming both."""
    from scalablemap.maps.frames import town_of

    t = truth.members.get("town") if isinstance(truth.members.get("town"), dict) else {}
    if "seed" not in t:
        return
    name = f"town-{t['seed']}" + (f"-e{t['edits_seed']}" if t.get("edits_seed") is not None else "")
    towns = {town_of(f.sample_id) for f in frames} - {None}
    if towns and towns != {name}:
        raise MapInputError(manifest, f"frames of {', '.join(sorted(towns))}, but {truth_path} is {name}")


# --- GlobalMapNet's protocol: the global map against the global truth -----------------------------------------------
GAP_POINTS = 200  # points per instance after resampling (GlobalMapNet's INTERP_NUM)
GAP_THRESHOLDS = {"0.5/1.0/1.5": (0.5, 1.0, 1.5), "1.0/1.5/2.0": (1.0, 1.5, 2.0)}
GAP_CLIPPING = (
    "the built map and the town truth are both cut to the union of the frames' 120 x 30 m windows at their true "
    "poses; every part of a cut element is one instance (a crossing's outline is a polyline); one sample per map"
)


def _area_parts(features: Sequence[MapFeature], area, category: str) -> tuple[list[np.ndarray], np.ndarray]:
    """(the parts of the category's elements inside `area`, each (V, 2); their scores)."""
    lines, scores = [], []
    for f in features:
        if f.category != category:
            continue
        part = LineString(f.points).intersection(area)
        for g in getattr(part, "geoms", [part]):
            if g.geom_type == "LineString" and g.length > 0:
                lines.append(np.asarray(g.coords, dtype=np.float64)[:, :2])
                scores.append(float(f.properties.get("score", 1.0)))
    return lines, np.asarray(scores, dtype=np.float64)


def _gap_matrix(P: np.ndarray, G: np.ndarray, p_lines, g_lines, reach: float) -> np.ndarray:
    """-CD of every pair within `reach` metres of each other, -inf elsewhere (a pair farther apart than the
    largest threshold cannot match: the chamfer distance is at least the distance between the lines)."""
    M = np.full((len(P), len(G)), -np.inf)
    if not len(P) or not len(G):
        return M
    tree = shapely.STRtree([LineString(g) for g in g_lines])
    pi, gi = tree.query([LineString(p) for p in p_lines], predicate="dwithin", distance=reach)
    for a, b in zip(pi.tolist(), gi.tolist()):
        d = np.linalg.norm(P[a][:, None, :] - G[b][None, :, :], axis=2)
        M[a, b] = -0.5 * (d.min(axis=1).mean() + d.min(axis=0).mean())
    return M


def global_ap(built: Sequence[MapFeature], truth: Sequence[MapFeature], area) -> dict:
    """GlobalMapNet's global chamfer AP (its `scene_eval`, in our frames): per class, the map's parts inside the
    area seen against the truth's, 200-point resampling, no buffer gate, greedy best-GT-once matching, VOC area
    AP at each threshold set; mAP over the classes with truth in the area."""
    out: dict = {"protocol": "GlobalMapNet global map AP (chamfer)", "clipping": GAP_CLIPPING,
                 "points_per_instance": GAP_POINTS, "thresholds": {k: list(v) for k, v in GAP_THRESHOLDS.items()}}  # fmt: skip
    per = {}
    for c in CATS:
        p_lines, scores = _area_parts(built, area, c)
        g_lines, _ = _area_parts(truth, area, c)
        P = resample_polylines(p_lines, GAP_POINTS) if p_lines else np.zeros((0, GAP_POINTS, 2))
        G = resample_polylines(g_lines, GAP_POINTS) if g_lines else np.zeros((0, GAP_POINTS, 2))
        M = _gap_matrix(P, G, p_lines, g_lines, max(max(t) for t in GAP_THRESHOLDS.values()))
        order = np.argsort(-scores, kind="stable")
        per[c] = {"num_pred": len(P), "num_gt": len(G)}
        for name, thr in GAP_THRESHOLDS.items():
            tp = greedy_tpfp(M, scores, thr)
            aps = [voc_area_ap(tp[t][order], len(G)) for t in range(len(thr))]
            per[c][name] = {"AP": float(np.mean(aps)), "AP_by_threshold": dict(zip(map(str, thr), aps))}
    for name in GAP_THRESHOLDS:
        vals = [per[c][name]["AP"] for c in CATS if per[c]["num_gt"]]
        out[name] = {"mAP": float(np.mean(vals)) if vals else float("nan"), "AP": {c: per[c][name]["AP"] for c in CATS}}
    out["per_class"] = per
    return out


def format_report(r: dict) -> str:
    lines = [f"{r['frames']} frames; scores are fractions (0-1), chamfer AP on the frames' windows at true poses"]
    rows = [("map", r["map"])] + ([("per_frame", r["per_frame"])] if "per_frame" in r else [])
    lines.append(f"{'':16s} {'mAP':>7s} " + " ".join(f"{c:>13s}" for c in CATS))
    for name, s in rows:
        lines.append(f"{name:16s} {s['mAP']:7.4f} " + " ".join(f"{s['AP'].get(c, float('nan')):13.4f}" for c in CATS))
    if "gain" in r:
        lines.append(f"map - per_frame mAP: {r['gain']:+.4f}")
    for name in GAP_THRESHOLDS:
        g = r["gap"][name]
        lines.append(f"{'gap ' + name:16s} {g['mAP']:7.4f} " + " ".join(f"{g['AP'][c]:13.4f}" for c in CATS))
    lines.append("  (gap: GlobalMapNet's global AP, the whole map against the truth inside the windows' union)")
    if "per_frame" in r:
        pf = r["per_frame"]
        if pf["missing_samples"]:
            lines.append(f"per_frame: {pf['missing_samples']} manifest frame(s) without labels scored as empty")
        if pf["skipped"]:
            lines.append(f"per_frame: {len(pf['skipped'])} label file(s) or index line(s) skipped, first: "
                         f"{pf['skipped'][0]['path']}: {pf['skipped'][0]['why']}")  # fmt: skip
    w = r["map"]["whole_map"]
    lines.append(
        f"whole map over {w['area_seen_m2'] / 1e6:.3f} km2 seen: precision {w['precision']:.3f}, recall {w['recall']:.3f}"
    )
    for c, v in w["per_class"].items():
        lines.append(
            f"  {c:13s} precision {v['precision']:.3f} recall {v['recall']:.3f} length covered "
            f"{v['length_covered']:.3f} ({v['map_elements']} map / {v['truth_elements']} truth elements)"
        )
    return "\n".join(lines)
