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

from scalablemap.evaluation.chamfer import evaluate
from scalablemap.formats.mapworld import ELEMENT_MATCH_M as MATCH_M
from scalablemap.geometry import CLASSES as CATS
from scalablemap.maps.frames import WINDOW_X, WINDOW_Y, Frame, MapInputError, manifest_samples, pose_to_2d
from scalablemap.maps.mapfile import MapFeature, read_map, read_town, same_origin
from scalablemap.shapes import clip_lines, clip_polygon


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


def window_frames(manifest: Path, truth_poses: Path | None) -> tuple[list[Frame], dict[str, list]]:
    """Frames at their TRUE poses (no elements) and sample_id -> ground-truth vectors (ego)."""
    tp_path = truth_poses or Path(manifest).parent / "truth-poses.jsonl"
    poses = read_truth_poses(tp_path) if tp_path.exists() else {}
    if truth_poses is not None and not tp_path.exists():
        raise MapInputError("--truth-poses", f"{tp_path} does not exist")
    frames, gts = [], {}
    for line_no, s in manifest_samples(manifest):
        pose = poses.get(s.sample_id) or (s.ego_pose.model_dump() if s.ego_pose is not None else None)
        if pose is None:
            raise MapInputError(f"{manifest} line {line_no}", "a frame without ego_pose cannot be placed")
        if s.vectors is None:
            raise MapInputError(f"{manifest} line {line_no}", "no ground truth (vectors) to score against")
        t, yaw = pose_to_2d(pose, f"{manifest} line {line_no}")
        frames.append(Frame(s.sample_id, s.drive_id or "drive", None, t, yaw))
        gts[s.sample_id] = [v.model_dump() for v in s.vectors]
    return frames, gts


def _clip_feature(f: MapFeature, frame: Frame) -> list[dict]:
    ego = frame.to_ego(f.points)
    score = float(f.properties.get("score", 1.0))
    if f.category == "ped_crossing" and f.closed:
        parts = [np.asarray(p.exterior.coords) for p in clip_polygon(ego, WINDOW_X, WINDOW_Y)]
        return [{"category": f.category, "points": p, "closed": True, "score": score} for p in parts]
    parts = clip_lines(ego, WINDOW_X, WINDOW_Y, merge=False)
    return [{"category": f.category, "points": p, "closed": False, "score": score} for p in parts]


def map_windows(features: Sequence[MapFeature], frames: Sequence[Frame]) -> dict[str, list[dict]]:
    """sample_id -> the map's elements clipped to that frame's window, in its ego frame."""
    geoms = [LineString(f.points) for f in features]
    tree = shapely.STRtree(geoms) if geoms else None
    out = {}
    for fr in frames:
        preds = []
        if tree is not None:
            for k in tree.query(Polygon(fr.window()), predicate="intersects"):
                preds.extend(_clip_feature(features[int(k)], fr))
        out[fr.sample_id] = preds
    return out


def label_windows(label_dirs: Sequence[Path], gts: dict) -> tuple[dict[str, list[dict]], int]:
    from scalablemap.labelfolder import LabelFolderError, read_label_folder

    preds: dict[str, list[dict]] = {}
    for d in label_dirs:
        try:
            records = read_label_folder(d)
        except LabelFolderError as e:
            raise MapInputError(e.path, e.message) from None
        for rec in records:
            if rec.sample_id in gts and rec.sample_id not in preds:
                preds[rec.sample_id] = rec.decoded().elements
    return preds, len(gts) - len(preds)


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


def evaluate_map(map_path, truth_path, manifest, *, labels=None, truth_poses=None) -> dict:
    built, truth = read_map(map_path), read_town(truth_path)
    if not same_origin(built.origin, truth.origin):
        raise MapInputError(map_path, f"the map's origin {built.origin} is not the truth's {truth.origin}")
    frames, gts = window_frames(Path(manifest), truth_poses)
    report: dict = {"frames": len(frames), "frame": "scores in the frames' ego windows at their true poses"}
    report["map"] = _summary(evaluate(gts, map_windows(built.features, frames)))
    if labels:
        preds, missing = label_windows(labels, gts)
        if not preds:
            raise MapInputError("--labels", "no labelled sample of the manifest in these folders")
        report["per_frame"] = _summary(evaluate(gts, preds))
        report["per_frame"]["missing_samples"] = missing
        report["gain"] = report["map"]["mAP"] - report["per_frame"]["mAP"]
    area = shapely.union_all([Polygon(f.window()) for f in frames])
    report["map"]["whole_map"] = whole_map(built.features, truth.features, area)
    return report


def format_report(r: dict) -> str:
    lines = [f"{r['frames']} frames; scores are fractions (0-1), chamfer AP on the frames' windows at true poses"]
    rows = [("map", r["map"])] + ([("per_frame", r["per_frame"])] if "per_frame" in r else [])
    lines.append(f"{'':10s} {'mAP':>7s} " + " ".join(f"{c:>13s}" for c in CATS))
    for name, s in rows:
        lines.append(f"{name:10s} {s['mAP']:7.4f} " + " ".join(f"{s['AP'].get(c, float('nan')):13.4f}" for c in CATS))
    if "gain" in r:
        lines.append(f"map - per_frame mAP: {r['gain']:+.4f}")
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
