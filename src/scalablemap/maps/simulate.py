"""Simulated labels of a known map, for the map tools' tests and benchmarks (no model, no rendering).

A frame at a pose "sees" the truth clipped to its window (Frame.window_x x window_y, by default 120 x 30 m) in
its ego frame (x forward, y left, metres), with the errors a per-frame model makes: lateral noise growing with
range, misses, a few short false positives and scores in [0.4, 0.9]. The frames are written as a label folder (the ego-frame profile with the
pose in `global_frame`, as `scalablemap label` writes), so the map tools read them through their public path.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scalablemap.formats.mapworld import window_member, yaw_quaternion
from scalablemap.maps.frames import Element, Frame
from scalablemap.maps.mapfile import MapFeature
from scalablemap.shapes import clip_lines, clip_polygon


@dataclass(frozen=True)
class LabelNoise:
    sigma: float = 0.15  # metres of lateral noise at the ego
    sigma_per_m: float = 0.01  # more per metre of range
    miss: float = 0.15  # probability of missing an element piece
    false_positive: float = 0.3  # expected short false dividers per frame


def observe(frame: Frame, truth: Sequence[MapFeature], rng: np.random.Generator, noise: LabelNoise) -> list[Element]:
    """What a per-frame model reports of `truth` from `frame`'s pose."""
    out = []
    for f in truth:
        ego = frame.to_ego(f.points)
        if f.category == "ped_crossing":
            parts = [np.asarray(p.exterior.coords) for p in clip_polygon(ego, frame.window_x, frame.window_y)]
        else:
            parts = clip_lines(ego, frame.window_x, frame.window_y, merge=False, min_length=1.0)
        for part in parts:
            if rng.random() < noise.miss:
                continue
            sd = noise.sigma + noise.sigma_per_m * np.abs(part[:, :1])
            pts = part + rng.normal(0.0, 1.0, part.shape) * sd
            if f.category == "ped_crossing":
                pts[-1] = pts[0]
            out.append(Element(f.category, float(rng.uniform(0.4, 0.9)), pts, f.category == "ped_crossing"))
    for _ in range(rng.poisson(noise.false_positive)):
        x, y = rng.uniform(-50, 50), rng.uniform(-14, 14)
        a = rng.uniform(0, math.pi)
        seg = np.array([[x, y], [x + 8 * math.cos(a), y + 8 * math.sin(a)]])
        out.append(Element("divider", float(rng.uniform(0.3, 0.6)), seg, False))
    return out


def label_document(frame: Frame) -> dict:
    """A frame as the ego-frame label profile (with `global_frame.ego_pose`)."""
    feats = []
    for k, el in enumerate(frame.elements):
        pts = np.round(el.points, 3).tolist()
        geom = {"type": "Polygon", "coordinates": [pts]} if el.closed else {"type": "LineString", "coordinates": pts}
        feats.append(
            {
                "type": "Feature",
                "id": k,
                "geometry": geom,
                "properties": {"category": el.category, "score": round(el.score, 4)},
            }
        )
    pose = {
        "translation": [float(frame.translation[0]), float(frame.translation[1]), 0.0],
        "rotation": yaw_quaternion(frame.yaw),
    }
    return {
        "type": "FeatureCollection",
        "profile": "scalablemap-ego/1",
        "sample_id": frame.sample_id,
        "features": feats,
        "global_frame": {"name": "global", "units": "metres", "ego_pose": pose},
        "model": {"preset": "simulated", **window_member(frame.window_x, frame.window_y)},
    }


def write_label_folder(folder: Path | str, frames: Sequence[Frame]) -> Path:
    from scalablemap.labelfolder import INDEX_NAME, SUFFIX

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / INDEX_NAME).open("w", encoding="utf-8") as index:
        for f in frames:
            name = f.sample_id + SUFFIX
            (folder / name).write_text(json.dumps(label_document(f)), encoding="utf-8")
            index.write(json.dumps({"sample_id": f.sample_id, "file": name, "status": "ok", "crs": "ego"}) + "\n")
    return folder


def drive_along(
    line: np.ndarray,
    drive_id: str,
    n: int,
    step: float,
    start: float = 0.0,
    offset: float = -1.75,
    reverse: bool = False,
    t0: int = 0,
) -> list[Frame]:
    """`n` frames every `step` metres along `line` (from `start`), `offset` metres left of it, 2 Hz."""
    from shapely.geometry import LineString

    g = LineString(line[::-1] if reverse else line)
    out = []
    for k in range(n):
        s = min(start + k * step, g.length - 0.1)
        p = np.array(g.interpolate(s).coords[0][:2])
        q = np.array(g.interpolate(min(s + 1.0, g.length)).coords[0][:2])
        d = q - p
        yaw = math.atan2(d[1], d[0])
        left = np.array([-math.sin(yaw), math.cos(yaw)])
        sid = f"{drive_id}-f{k:03d}"
        out.append(Frame(sid, drive_id, t0 + k * 500_000, p + offset * left, yaw))
    return out
