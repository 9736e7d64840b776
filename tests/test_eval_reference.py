"""`evaluate` and `scalablemap eval --predictions` against an independent, deliberately plain implementation.

The reference below shares no code with scalablemap.evaluation: resampling with shapely's `interpolate`, distances
with scipy's `cdist`, the buffer gate by testing every pair's buffers, matching and AP with Python loops. Scores are
distinct random numbers (tie order is implementation-defined).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.distance import cdist
from shapely.geometry import LineString, Polygon
from shapely.ops import linemerge

from scalablemap.evaluation import evaluate
from scalablemap.geometry import CAMERA_ORDER, nuscenes_rig

CLASSES = ["divider", "ped_crossing", "boundary"]
THRESHOLDS = [0.5, 1.0, 1.5]


# ------------------------------------------------------------------------------------------------ the reference


def ref_resample(points, n=100):
    ls = LineString(points)
    return np.array([ls.interpolate(d).coords[0] for d in np.linspace(0, ls.length, n)])


def ref_chamfer(a, b):
    D = cdist(a, b, "euclidean")
    return (D.min(axis=1).mean() + D.min(axis=0).mean()) / 2


def ref_buffer(points):
    return LineString(points).buffer(2.0, cap_style="flat", join_style="mitre")


def ref_sample_class(preds, gts):
    """preds: list of (score, points), gts: list of points -> list of (score, [tp flag per threshold])."""
    P = [(s, ref_resample(p)) for s, p in preds if len(p) >= 2]
    G = [ref_resample(g) for g in gts]
    if not G:
        return [(s, [False] * len(THRESHOLDS)) for s, _ in P]
    M = [[-100.0] * len(G) for _ in P]
    for i, (_, p) in enumerate(P):
        for j, g in enumerate(G):
            if ref_buffer(p).intersects(ref_buffer(g)):
                M[i][j] = -ref_chamfer(p, g)
    best = [max(row) for row in M]
    arg = [row.index(max(row)) for row in M]
    order = sorted(range(len(P)), key=lambda i: -P[i][0])
    flags = [[False] * len(THRESHOLDS) for _ in P]
    for t, thr in enumerate(THRESHOLDS):
        covered = [False] * len(G)
        for i in order:
            if best[i] >= -thr and not covered[arg[i]]:
                covered[arg[i]] = True
                flags[i][t] = True
    return [(P[i][0], flags[i]) for i in range(len(P))]


def ref_ap(dets, n_gt):
    """dets: list of (score, is_tp) -> VOC area AP (float32 eps), NaN without GT."""
    if n_gt == 0:
        return math.nan
    dets = sorted(dets, key=lambda d: -d[0])
    eps = float(np.finfo(np.float32).eps)
    tp = fp = 0
    rec, prec = [0.0], [0.0]
    for _, is_tp in dets:
        tp += is_tp
        fp += not is_tp
        rec.append(tp / max(n_gt, eps))
        prec.append(tp / max(tp + fp, eps))
    rec.append(1.0)
    prec.append(0.0)
    for i in range(len(prec) - 2, -1, -1):
        prec[i] = max(prec[i], prec[i + 1])
    return sum((rec[i + 1] - rec[i]) * prec[i + 1] for i in range(len(rec) - 1) if rec[i + 1] != rec[i])


def ref_evaluate(gts, preds):
    """gts/preds: {sid: [element dicts]} -> (mAP over classes with GT, {cls: [AP per threshold]})."""
    aps = {}
    for c in CLASSES:
        per_thr = [[] for _ in THRESHOLDS]
        n_gt = 0
        for sid, g_elems in gts.items():
            G = [closed_points(e) for e in g_elems if e["category"] == c]
            P = [(e["score"], closed_points(e)) for e in preds.get(sid, []) if e["category"] == c]
            n_gt += len(G)
            for score, flags in ref_sample_class(P, G):
                for t in range(len(THRESHOLDS)):
                    per_thr[t].append((score, flags[t]))
        aps[c] = [ref_ap(per_thr[t], n_gt) for t in range(len(THRESHOLDS))]
    with_gt = [np.mean(v) for v in aps.values() if not math.isnan(v[0])]
    return (float(np.mean(with_gt)) if with_gt else math.nan), aps


def closed_points(e):
    pts = [tuple(p) for p in e["points"]]
    if e.get("closed") and pts[0] != pts[-1]:
        pts.append(pts[0])
    return pts


def ref_band(elements, lo, hi):
    """Clip elements (as lines) to lo <= |x| <= hi with shapely; every piece becomes an element."""
    region = Polygon([(lo, -1e4), (hi, -1e4), (hi, 1e4), (lo, 1e4)]).union(
        Polygon([(-hi, -1e4), (-lo, -1e4), (-lo, 1e4), (-hi, 1e4)])
    )
    out = []
    for e in elements:
        geom = LineString(closed_points(e)).intersection(region)
        if geom.geom_type == "MultiLineString":
            geom = linemerge(geom)
        parts = list(geom.geoms) if hasattr(geom, "geoms") else [geom]
        for g in parts:
            if g.geom_type == "LineString" and g.length > 0:
                out.append(dict(e, points=[list(c) for c in g.coords], closed=False))
    return out


# ------------------------------------------------------------------------------------------------ random scenes


def random_scene(rng, n_gt, n_pred):
    """GT inside the long range (x-monotone lines on one side of the ego, and squares); predictions are noisy copies,
    duplicates, shifted copies and random lines, with distinct scores. Each element crosses a band edge at most once
    per band, so band clipping yields at most one piece per element and band (no score ties)."""

    def mono_line(x0, side):
        k = int(rng.integers(2, 7))
        xs = side * np.sort(rng.uniform(x0 + 0.1, min(x0 + rng.uniform(1, 25), 59.9), k))  # strictly monotone
        ys = np.clip(rng.uniform(-14, 14) + np.cumsum(rng.normal(0, 1.0, k)), -14.9, 14.9)
        pts = np.stack([xs, ys], 1)
        return pts[np.argsort(pts[:, 0])]

    gts = []
    for _ in range(n_gt):
        c = CLASSES[int(rng.integers(0, 3))]
        if c == "ped_crossing":
            x, y, s = rng.uniform(1, 55), rng.uniform(-13, 10), rng.uniform(1.0, 4.0)
            x *= rng.choice([-1, 1])
            ring = [[x, y], [x + s, y], [x + s, y + s], [x, y + s]]
            gts.append({"category": c, "points": ring + [ring[0]], "closed": True})
        else:
            gts.append({"category": c, "points": mono_line(rng.uniform(0, 50), rng.choice([-1, 1])).tolist()})
    preds = []
    for _ in range(n_pred):
        kind = rng.random()
        if gts and kind < 0.7:
            g = gts[int(rng.integers(0, len(gts)))]
            pts = np.asarray(g["points"]) + rng.normal(0, rng.choice([0.05, 0.3, 0.8]), (len(g["points"]), 2))
            if kind < 0.15:
                pts = pts + rng.uniform(-1.5, 1.5, 2)
            c = g["category"] if rng.random() < 0.9 else CLASSES[int(rng.integers(0, 3))]
            closed = bool(g.get("closed", False))
            if closed:
                pts = pts[:-1]  # rely on closed=True to repeat the first point
            pts = pts[np.argsort(pts[:, 0])] if not closed else pts
            preds.append({"category": c, "points": pts.tolist(), "closed": closed})
        elif gts and kind < 0.8:
            # A short collinear continuation past a GT end: CD can be below 1.5 m while the flat-capped buffers
            # stay apart, so the buffer gate decides (the spec's collinear-gap case).
            g = np.asarray(gts[int(rng.integers(0, len(gts)))]["points"])
            a, b = g[-2], g[-1]
            u = (b - a) / max(np.linalg.norm(b - a), 1e-9)
            start = b + u * rng.uniform(0.01, 0.3)
            pts = np.stack([start, start + u * rng.uniform(0.3, 1.5)])
            preds.append({"category": CLASSES[int(rng.integers(0, 3))], "points": pts.tolist()})
        else:
            c = CLASSES[int(rng.integers(0, 3))]
            preds.append({"category": c, "points": mono_line(rng.uniform(0, 50), rng.choice([-1, 1])).tolist()})
    return gts, preds


def random_dataset(seed, n_samples=8):
    rng = np.random.default_rng(seed)
    gts, preds = {}, {}
    for i in range(n_samples):
        g, p = random_scene(rng, int(rng.integers(0, 9)), int(rng.integers(0, 14)))
        gts[f"s{i}"] = g
        if i % 5 != 4:  # some samples have no prediction line at all
            preds[f"s{i}"] = p
    n = sum(len(v) for v in preds.values())
    scores = rng.permutation(n) / max(n, 1) * 0.98 + 0.01 + rng.uniform(0, 1e-3, n)
    k = 0
    for v in preds.values():
        for e in v:
            e["score"] = float(scores[k])
            k += 1
    return gts, preds


# ------------------------------------------------------------------------------------------------ tests


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_evaluate_matches_reference(seed):
    gts, preds = random_dataset(seed)
    ref_map, ref_aps = ref_evaluate(gts, preds)
    r = evaluate(gts, preds, bands=())
    for c in CLASSES:
        got = [r["AP"][c][str(t)] for t in THRESHOLDS]
        np.testing.assert_allclose(got, ref_aps[c], atol=1e-6, rtol=0, equal_nan=True)
    assert r["mAP"] == pytest.approx(ref_map, abs=1e-6, nan_ok=True)
    # The data exercises matches and misses, not just one regime.
    assert 0.0 < r["mAP"] < 1.0


@pytest.mark.parametrize("seed", [10, 11])
def test_bands_match_reference(seed):
    gts, preds = random_dataset(seed, n_samples=6)
    r = evaluate(gts, preds)
    for lo, hi in ((0, 30), (30, 60)):
        bg = {k: ref_band(v, lo, hi) for k, v in gts.items()}
        bp = {k: ref_band(v, lo, hi) for k, v in preds.items()}
        ref_map, _ = ref_evaluate(bg, bp)
        assert r["bands"][f"{lo}-{hi}"] == pytest.approx(ref_map, abs=1e-6, nan_ok=True)


def test_float32_curves_stay_within_tolerance():
    gts, preds = random_dataset(7)
    a = evaluate(gts, preds, bands=())
    b = evaluate(gts, preds, bands=(), ap_dtype=np.float32)
    assert b["mAP"] == pytest.approx(a["mAP"], abs=1e-6)


@pytest.mark.parametrize("fmt", ["elements", "geojson"])
def test_cli_predictions_matches_reference(tmp_path, fmt):
    from scalablemap.cli import main

    gts, preds = random_dataset(21)
    rig = nuscenes_rig()["cameras"]
    data = tmp_path / "ds"
    data.mkdir()
    with (data / "manifest.jsonl").open("w") as f:
        for sid, vectors in gts.items():
            f.write(
                json.dumps(
                    {
                        "sample_id": sid,
                        "images": {c: f"{sid}/{c}.jpg" for c in CAMERA_ORDER},
                        "cameras": {c: rig[c] for c in CAMERA_ORDER},
                        "vectors": vectors,
                    }
                )
                + "\n"
            )
    pf = tmp_path / "p.jsonl"
    with pf.open("w") as f:
        for sid in gts:  # every sample gets a line (an empty one when it has no prediction): eval needs them all
            els = preds.get(sid, [])
            if fmt == "elements":
                f.write(json.dumps({"sample_id": sid, "elements": els}) + "\n")
                continue
            feats = []
            for e in els:
                if e.get("closed"):
                    geom = {"type": "Polygon", "coordinates": [e["points"] + [e["points"][0]]]}
                else:
                    geom = {"type": "LineString", "coordinates": e["points"]}
                feats.append(
                    {
                        "type": "Feature",
                        "geometry": geom,
                        "properties": {"category": e["category"], "score": e["score"]},
                    }
                )
            f.write(json.dumps({"type": "FeatureCollection", "sample_id": sid, "features": feats}) + "\n")
    out = tmp_path / "m.json"
    assert main(["eval", "--data", str(data), "--predictions", str(pf), "--json", str(out)]) == 0
    m = json.loads(out.read_text())
    ref_map, ref_aps = ref_evaluate(gts, preds)
    assert m["mAP"] == pytest.approx(ref_map, abs=1e-6)
    for c in CLASSES:
        for t, ref in zip(THRESHOLDS, ref_aps[c]):
            if math.isnan(ref):
                assert m["AP"][c][str(t)] is None
            else:
                assert m["AP"][c][str(t)] == pytest.approx(ref, abs=1e-6)
