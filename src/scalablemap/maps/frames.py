"""Label folders (and a manifest) -> frames in the map frame.

A `Frame` is one labelled sample: its id, drive, timestamp, its pose (ego -> map: x east, y north, metres) and
its elements in the ego frame (x forward, y left, metres). The pose comes from the label document (the ego
profile's `global_frame`, or a WGS 84 document's georeference) or from the manifest line of the same sample;
drive ids and timestamps come from the manifest. Every problem is a `MapInputError` naming the path and what
is wrong.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from scalablemap.formats.manifest import ManifestError, read_manifest
from scalablemap.geometry import quat_to_rot
from scalablemap.labelfolder import LabelFolderError, LabelRecord

WINDOW_X = (-60.0, 60.0)  # the per-frame perception window (the long range of the model), ego metres
WINDOW_Y = (-15.0, 15.0)


class MapInputError(ValueError):
    """Input the map tools cannot use; `where` is the path (or option), `message` the problem."""

    def __init__(self, where: str | Path, message: str):
        self.where = str(where)
        self.message = message
        super().__init__(f"{where}: {message}")


@dataclass(frozen=True)
class Element:
    category: str
    score: float
    points: np.ndarray  # (P, 2) ego metres (closed rings repeat the first point)
    closed: bool


@dataclass
class Frame:
    sample_id: str
    drive_id: str
    timestamp: int | None
    translation: np.ndarray  # (2,) ego origin in the map frame, metres
    yaw: float  # radians, ego x axis from the map's east axis, counter-clockwise
    elements: list[Element] = field(default_factory=list)
    origin: dict | None = None  # a WGS 84 label's map origin ({"lat", "lon", ...}), else None

    def rotation(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s], [s, c]])

    def to_map(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) ego metres -> (N, 2) map metres."""
        return np.asarray(points, dtype=np.float64) @ self.rotation().T + self.translation

    def to_ego(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) map metres -> (N, 2) ego metres."""
        return (np.asarray(points, dtype=np.float64) - self.translation) @ self.rotation()

    def window(self) -> np.ndarray:
        """The frame's perception window (120 x 30 m) as a closed (5, 2) map-frame ring."""
        (x0, x1), (y0, y1) = WINDOW_X, WINDOW_Y
        return self.to_map(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]))

    def with_pose(self, translation, yaw: float) -> Frame:
        return replace(self, translation=np.asarray(translation, dtype=np.float64), yaw=float(yaw))


def pose_to_2d(pose: dict, where: str) -> tuple[np.ndarray, float]:
    """An ego pose {"translation", "rotation" (w, x, y, z)} -> ((2,) map xy, yaw); MapInputError if malformed."""
    try:
        t = np.asarray(pose["translation"], dtype=np.float64).reshape(3)
        R = quat_to_rot(np.asarray(pose["rotation"], dtype=np.float64).reshape(4))
    except (KeyError, TypeError, ValueError) as e:
        raise MapInputError(where, f"ego_pose must be {{translation [x, y, z], rotation [w, x, y, z]}} ({e})") from None
    if not (np.isfinite(t).all() and np.isfinite(R).all()):
        raise MapInputError(where, "ego_pose has non-finite numbers")
    return t[:2].copy(), math.atan2(R[1, 0], R[0, 0])


@dataclass(frozen=True)
class ManifestInfo:
    sample_id: str
    drive_id: str | None
    timestamp: int | None
    ego_pose: dict | None
    line_no: int


def manifest_samples(path: Path | str) -> list[tuple[int, object]]:
    """(line number, ManifestSample) of every line; a bad, unreadable or empty manifest is a MapInputError."""
    try:
        out = list(read_manifest(path))
    except ManifestError as e:
        raise MapInputError(e.path, str(e).split(": ", 1)[-1]) from None
    except OSError as e:
        raise MapInputError(path, f"cannot read the manifest: {e.strerror or e}") from None
    if not out:
        raise MapInputError(path, "the manifest has no samples")
    return out


def read_manifest_info(path: Path | str) -> dict[str, ManifestInfo]:
    """sample_id -> drive, timestamp and pose of every manifest line."""
    out: dict[str, ManifestInfo] = {}
    for line_no, s in manifest_samples(path):
        pose = s.ego_pose.model_dump() if s.ego_pose is not None else None
        out[s.sample_id] = ManifestInfo(s.sample_id, s.drive_id, s.timestamp, pose, line_no)
    return out


def _record_frame(rec: LabelRecord, info: ManifestInfo | None, manifest: Path | None) -> Frame:
    pose = rec.ego_pose
    where = str(rec.path)
    if pose is None and info is not None and info.ego_pose is not None:
        pose, where = info.ego_pose, f"{manifest} line {info.line_no}"
    if pose is None:
        hint = "" if manifest is None else f" and its manifest line in {manifest} has none either"
        raise MapInputError(
            rec.path, f"sample {rec.sample_id!r} has no ego pose{hint}; give --manifest with the samples' ego_pose"
        )
    t, yaw = pose_to_2d(pose, where)
    try:
        decoded = rec.decoded()
    except LabelFolderError as e:
        raise MapInputError(e.path, e.message) from None
    except ImportError as e:
        raise MapInputError(rec.path, f"a WGS 84 label file needs the [geo] extra: {e}") from None
    elements = [
        Element(el["category"], float(el["score"]), np.asarray(el["points"], dtype=np.float64), bool(el["closed"]))
        for el in decoded.elements
        if len(el["points"]) >= 2
    ]
    drive = info.drive_id if info is not None and info.drive_id else "drive"
    ts = info.timestamp if info is not None else None
    return Frame(rec.sample_id, drive, ts, t, yaw, elements, rec.origin)


def label_jobs(label_dirs: Sequence[Path | str]) -> list[tuple[str, str | None]]:
    """(file, the sample id the folder's index gives it) of every labelled sample, folder by folder; an empty
    or missing folder is a MapInputError naming it."""
    from scalablemap.labelfolder import index_entries, label_files

    if not label_dirs:
        raise MapInputError("--labels", "give at least one label folder")
    jobs = []
    for d in label_dirs:
        try:
            files = label_files(d)
        except LabelFolderError as e:
            raise MapInputError(e.path, e.message) from None
        if not files:
            raise MapInputError(d, "no labelled samples (*.geojson) in this folder; run `scalablemap label` first")
        by_file = {e.get("file"): e["sample_id"] for e in index_entries(d)}
        jobs.extend((str(f), by_file.get(f.name)) for f in files)
    return jobs


def read_frame_file(path: str, index_id: str | None, info: dict | None, manifest) -> tuple[str, Frame | None]:
    """One label file -> (sample id, Frame); the Frame is None when a manifest is given and lacks the sample."""
    from scalablemap.labelfolder import read_record

    try:
        rec = read_record(Path(path), index_id)
    except LabelFolderError as e:
        raise MapInputError(e.path, e.message) from None
    if info is not None and rec.sample_id not in info:
        return rec.sample_id, None
    return rec.sample_id, _record_frame(rec, None if info is None else info[rec.sample_id], manifest)


def finish_frames(read: Sequence[tuple[str, Frame | None]], manifest) -> list[Frame]:
    """Drop repeats (the first folder wins), refuse samples the manifest lacks, sort by drive and time."""
    frames: dict[str, Frame] = {}
    unknown = [sid for sid, f in read if f is None]
    if unknown:
        raise MapInputError(
            manifest,
            f"the manifest does not match the labels: {len(unknown)} labelled sample(s) are not in it "
            f"(first: {', '.join(repr(s) for s in unknown[:3])})",
        )
    for sid, f in read:
        frames.setdefault(sid, f)
    return sort_frames(frames.values())


def load_frames(label_dirs: Sequence[Path | str], manifest: Path | str | None = None) -> list[Frame]:
    """Every labelled sample of the folders as a Frame, in drive then time (then id) order.

    A sample in two folders is kept once (the first folder wins). With a manifest, every labelled sample must be
    one of its lines (else the manifest does not match the labels) and drive ids / timestamps come from it."""
    jobs = label_jobs(label_dirs)
    info = read_manifest_info(manifest) if manifest is not None else None
    return finish_frames([read_frame_file(p, sid, info, manifest) for p, sid in jobs], manifest)


def sort_frames(frames: Iterable[Frame]) -> list[Frame]:
    return sorted(frames, key=lambda f: (f.drive_id, f.timestamp if f.timestamp is not None else -1, f.sample_id))


def drives(frames: Sequence[Frame]) -> dict[str, list[int]]:
    """drive_id -> indices of its frames (in order)."""
    out: dict[str, list[int]] = {}
    for i, f in enumerate(frames):
        out.setdefault(f.drive_id, []).append(i)
    return out
