"""A small simulated world for the map tools' tests: a known town, drives, labels, a manifest (no model)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from scalablemap.data.synth import rig_cameras
from scalablemap.formats.mapworld import TOWN_PROFILE, yaw_quaternion
from scalablemap.geometry import CAMERA_ORDER
from scalablemap.maps.frames import WINDOW_X, WINDOW_Y
from scalablemap.maps.mapfile import MapDocument, MapFeature, write_document
from scalablemap.maps.simulate import LabelNoise, drive_along, observe, write_label_folder
from scalablemap.shapes import clip_lines, clip_polygon

ORIGIN = {"lat": 42.3365, "lon": -71.0577, "ellipsoid": "wgs84"}


def street(length=300.0, bend=6.0, period=90.0, y0=0.0):
    x = np.linspace(0.0, length, int(length) + 1)
    return np.stack([x, y0 + bend * np.sin(x / period)], axis=1)


def _offset(line, d):
    t = np.gradient(line, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return line + d * np.stack([-t[:, 1], t[:, 0]], axis=1)


def town_features(length=300.0) -> list[MapFeature]:
    """A two-lane street with a kerb each side, one lane divider pair and a crossing at its middle."""
    c = street(length)
    feats = []
    for k, (cat, d) in enumerate([("divider", 0.0), ("divider", 3.5), ("boundary", 7.0), ("boundary", -7.0)]):
        feats.append(MapFeature(cat, _offset(c, d), False, {"element_id": f"e{k}"}))
    xm = length / 2
    ym = float(np.interp(xm, c[:, 0], c[:, 1]))
    ring = np.array([[xm - 2, ym - 7], [xm + 2, ym - 7], [xm + 2, ym + 7], [xm - 2, ym + 7], [xm - 2, ym - 7]])
    feats.append(MapFeature("ped_crossing", ring, True, {"element_id": "e4"}))
    return feats


def frame_truth(frame, feats) -> list[dict]:
    out = []
    for f in feats:
        ego = frame.to_ego(f.points)
        if f.category == "ped_crossing":
            for p in clip_polygon(ego, WINDOW_X, WINDOW_Y):
                out.append(
                    {"category": f.category, "points": np.asarray(p.exterior.coords)[:-1].tolist(), "closed": True}
                )
        else:
            for p in clip_lines(ego, WINDOW_X, WINDOW_Y, merge=False, min_length=0.5):
                out.append({"category": f.category, "points": p.tolist(), "closed": False})
    return out


def drives(feats, n_frames=30, step=9.0):
    c = feats[0].points
    return (
        drive_along(c, "drive-00", n_frames, step, 5.0, offset=-1.75)
        + drive_along(c, "drive-01", n_frames, step, 5.0, offset=-1.75, reverse=True, t0=100_000_000)
        + drive_along(c, "drive-02", n_frames, step, 20.0, offset=-1.75, t0=200_000_000)
    )


def perturb(frames, metres, degrees, seed=0):
    """Per-drive constant offsets and yaw errors, centred over the drives (what drive-to-drive alignment can
    undo: the mean over the drives is common to all and stays in the map)."""
    rng = np.random.default_rng(seed)
    out = []
    names = sorted({f.drive_id for f in frames})
    o = rng.normal(0, metres, (len(names), 2))
    y = rng.normal(0, math.radians(degrees), len(names))
    o, y = o - o.mean(axis=0), y - y.mean()
    offs = {d: (o[k], y[k]) for k, d in enumerate(names)}
    for f in frames:
        o, dy = offs[f.drive_id]
        out.append(f.with_pose(f.translation + o, f.yaw + dy))
    return out


def write_world(root: Path, *, seed=0, noise=LabelNoise(), pose_noise=None, feats=None, frames=None):
    """root/{town.geojson, manifest.jsonl, truth-poses.jsonl, labels/}; returns (feats, true frames)."""
    root.mkdir(parents=True, exist_ok=True)
    feats = feats or town_features()
    true = frames or drives(feats)
    recorded = perturb(true, *pose_noise, seed=seed + 1) if pose_noise else true
    rng = np.random.default_rng(seed)
    labelled = []
    for t, r in zip(true, recorded):
        labelled.append(r.with_pose(r.translation, r.yaw))
        labelled[-1].elements = observe(t, feats, rng, noise)
    write_label_folder(root / "labels", labelled)
    write_document(root / "town.geojson", MapDocument(TOWN_PROFILE, ORIGIN, feats, {"town": {"seed": seed}}))
    cams = rig_cameras(None, (320, 180))
    with (root / "manifest.jsonl").open("w") as m, (root / "truth-poses.jsonl").open("w") as tp:
        for t, r in zip(true, recorded):
            pose = {"translation": [*map(float, r.translation), 0.0], "rotation": yaw_quaternion(r.yaw)}
            tpose = {"translation": [*map(float, t.translation), 0.0], "rotation": yaw_quaternion(t.yaw)}
            line = {
                "sample_id": t.sample_id,
                "images": {c: f"img/{c}.jpg" for c in CAMERA_ORDER},
                "cameras": cams,
                "ego_pose": pose,
                "vectors": frame_truth(t, feats),
                "timestamp": t.timestamp,
                "drive_id": t.drive_id,
            }
            m.write(json.dumps(line) + "\n")
            tp.write(json.dumps({"sample_id": t.sample_id, "drive_id": t.drive_id, "ego_pose": tpose}) + "\n")
    (root / "dataset.json").write_text(json.dumps({"town": {"origin": ORIGIN}}))
    return feats, true
