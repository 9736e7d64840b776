"""Label folders (and a manifest) -> frames in the map frame.

A `Frame` is one labelled sample: its id, drive, timestamp, its pose (ego -> map: x east, y north, metres) and
its elements in the ego frame (x forward, y left, metres). The pose comes from the label document (the ego
profile's `global_frame`, or a WGS 84 document's georeference) or from the manifest line of the same sample;
drive ids and timestamps come from the manifest. Every problem is a `MapInputError` naming the path and what
is wrong.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from scalablemap.formats.manifest import ManifestError, read_manifest
from scalablemap.formats.mapworld import ASSUMED_WINDOW, label_window
from scalablemap.geometry import quat_to_rot
from scalablemap.labelfolder import LabelFolderError, LabelRecord

# The window of a frame that no label file describes (a manifest's frame, a simulated one), ego metres; a frame
# read from a label file has the window that file records (scalablemap.formats.mapworld.label_window).
WINDOW_X, WINDOW_Y = ASSUMED_WINDOW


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
    window_x: tuple[float, float] = WINDOW_X  # the frame window (the labelling model's range), ego metres
    window_y: tuple[float, float] = WINDOW_Y
    window_recorded: bool | None = None  # read from a label file: did it record its window (else assumed)?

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
        """The frame's perception window (window_x x window_y) as a closed (5, 2) map-frame ring."""
        (x0, x1), (y0, y1) = self.window_x, self.window_y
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
        where = e.path if e.line_no is None else f"{e.path} line {e.line_no}"
        raise MapInputError(where + (f", field {e.field}" if e.field else ""), e.message) from None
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


# --- reading label files: what is skipped (counted, named) and what is refused -----------------------------------
MAX_FILE_BYTES = 32 * 2**20  # a label file larger than this is not read (a frame's labels are a few kB)
MAX_POINTS = 10_000  # per element (the model writes at most a few hundred)
MAX_ELEMENTS = 5_000  # per file
MAX_EGO_M = 1_000.0  # an ego-frame point farther than this from the ego is no observation of the frame's window
_TOWN_ID = re.compile(r"^(town-\d+(?:-e\d+)?)-d\d+-f\d+$")


class LabelSkipped(MapInputError):
    """One label file the map tools pass over (counted and named in the summary), not a reason to stop."""


@dataclass(frozen=True)
class LabelJob:
    path: str
    index_id: str | None  # the sample id the folder's index gives the file
    folder_frame: str | None  # "ego" or "wgs84": the frame the folder's index records, None when it records none


@dataclass
class ReadResult:
    path: str
    sample_id: str | None
    frame: Frame | None = None
    skipped: str | None = None  # why the file is passed over
    elements: list | None = None  # the decoded elements (ego), for readers that need no pose
    in_manifest: bool = True  # False: a sample the manifest lacks (refused by `settle`)


def town_of(sample_id: str) -> str | None:
    """'town-7-e5' of 'town-7-e5-d00-f003' (a town's sample ids name their town and edits seed), else None."""
    m = _TOWN_ID.match(sample_id)
    return m.group(1) if m else None


def _checked_elements(rec: LabelRecord) -> list[dict]:
    """The decoded elements of a record, within the limits; LabelSkipped naming the problem otherwise."""
    try:
        decoded = rec.decoded()
    except LabelFolderError as e:
        raise LabelSkipped(e.path, e.message) from None
    except ImportError as e:
        raise MapInputError(rec.path, f"a WGS 84 label file needs the [geo] extra: {e}") from None
    els = decoded.elements
    if len(els) > MAX_ELEMENTS:
        raise LabelSkipped(rec.path, f"{len(els)} elements, more than {MAX_ELEMENTS} in one frame")
    for k, el in enumerate(els):
        pts = np.asarray(el["points"], dtype=np.float64)
        if len(pts) > MAX_POINTS:
            raise LabelSkipped(rec.path, f"element {k} has {len(pts)} points, more than {MAX_POINTS}")
        if len(pts) and not (np.isfinite(pts).all() and np.abs(pts).max() <= MAX_EGO_M):
            raise LabelSkipped(rec.path, f"element {k} has a point beyond {MAX_EGO_M:.0f} m of the ego (or not finite)")
    return els


def _raw_points(ft) -> int:
    """How many positions a raw feature's geometry holds (a Polygon: its first ring), before any decoding."""
    geom = ft.get("geometry") if isinstance(ft, dict) else None
    coords = geom.get("coordinates") if isinstance(geom, dict) else None
    if not isinstance(coords, list):
        return 0
    if geom.get("type") == "Polygon" and coords and isinstance(coords[0], list):
        coords = coords[0]
    return len(coords)


def read_checked(job: LabelJob) -> tuple[LabelRecord, list[dict]]:
    """One label file -> (record, decoded elements); LabelSkipped for a file to pass over."""
    from scalablemap.labelfolder import read_record

    path = Path(job.path)
    try:
        size = path.stat().st_size
    except OSError as e:
        raise LabelSkipped(path, f"cannot read: {e.strerror or e}") from None
    if size == 0:
        raise LabelSkipped(path, "an empty file")
    if size > MAX_FILE_BYTES:
        raise LabelSkipped(path, f"{size} bytes, more than {MAX_FILE_BYTES} for one frame's labels")
    try:
        rec = read_record(path, job.index_id)
    except LabelFolderError as e:
        raise LabelSkipped(e.path, e.message) from None
    for k, ft in enumerate(rec.document["features"]):  # before decoding: a huge line costs nothing to refuse
        if _raw_points(ft) > MAX_POINTS:
            raise LabelSkipped(path, f"element {k} has {_raw_points(ft)} points, more than {MAX_POINTS}")
    profile = rec.document.get("profile")
    if isinstance(profile, str) and profile.startswith(
        ("scalablemap-map/", "scalablemap-town/", "scalablemap-changes/")
    ):
        raise LabelSkipped(path, f"a {profile} file, not a frame's labels")
    if job.folder_frame is not None and rec.frame != job.folder_frame:
        raise LabelSkipped(path, f"a {rec.frame} file in a {job.folder_frame} label folder (one frame per folder)")
    return rec, _checked_elements(rec)


def _record_frame(rec: LabelRecord, els: list[dict], info: ManifestInfo | None, manifest: Path | None) -> Frame:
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
    elements = [
        Element(el["category"], float(el["score"]), np.asarray(el["points"], dtype=np.float64), bool(el["closed"]))
        for el in els
        if len(el["points"]) >= 2
    ]
    try:
        wx, wy, recorded = label_window(rec.document)
    except ValueError as e:
        raise MapInputError(rec.path, str(e)) from None
    drive = info.drive_id if info is not None and info.drive_id else "drive"
    ts = info.timestamp if info is not None else None
    return Frame(rec.sample_id, drive, ts, t, yaw, elements, rec.origin, wx, wy, recorded)


def _dataset_folder(d: Path) -> bool:
    from scalablemap.labelfolder import INDEX_NAME

    return (d / "manifest.jsonl").is_file() and not (d / INDEX_NAME).is_file()


def label_jobs(label_dirs: Sequence[Path | str]) -> tuple[list[LabelJob], list[tuple[str, str]]]:
    """(a LabelJob per label file, folder by folder; what was passed over, (path, why)): links out of a folder
    and garbage index lines. An empty or missing folder, or a dataset folder, is a MapInputError naming it."""
    from scalablemap.labelfolder import EGO, INDEX_NAME, WGS84, index_lines, scan_folder

    if not label_dirs:
        raise MapInputError("--labels", "give at least one label folder")
    jobs, passed = [], []
    for d in map(Path, label_dirs):
        if d.is_dir() and _dataset_folder(d):
            raise MapInputError(d, "a dataset folder (it has manifest.jsonl), not a label folder: give the folder "
                                "that `scalablemap label` wrote")  # fmt: skip
        try:
            files, links = scan_folder(d)
        except LabelFolderError as e:
            raise MapInputError(e.path, e.message) from None
        passed += [(str(p), why) for p, why in links]
        if not files:
            raise MapInputError(d, "no labelled samples (*.geojson) in this folder; run `scalablemap label` first")
        entries, garbage = index_lines(d)
        passed += [(f"{d / INDEX_NAME} line {n}", "not a JSON object: ignored") for n in garbage]
        crs = [e.get("crs") for e in entries if e.get("crs") in (EGO, WGS84)]
        frame = max((EGO, WGS84), key=crs.count) if crs else None
        by_file = {e.get("file"): e["sample_id"] for e in entries}
        jobs.extend(LabelJob(str(f), by_file.get(f.name), frame) for f in files)
    return jobs, passed


def read_frame_file(job: LabelJob, info: dict | None, manifest) -> ReadResult:
    """One label file -> ReadResult: its Frame, or why it is skipped; the Frame is None (and nothing skipped)
    when a manifest is given and lacks the sample."""
    from scalablemap.maps.faults import fault_point

    fault_point("read")
    try:
        rec, els = read_checked(job)
    except LabelSkipped as e:
        return ReadResult(job.path, None, skipped=e.message)
    if info is not None and rec.sample_id not in info:
        return ReadResult(job.path, rec.sample_id, in_manifest=False)
    return ReadResult(
        job.path, rec.sample_id, _record_frame(rec, els, None if info is None else info[rec.sample_id], manifest)
    )


def _refuse_unknown(unknown: list[ReadResult], manifest, known: Iterable[str]) -> None:
    if not unknown:
        return
    towns = sorted({town_of(r.sample_id) or "?" for r in unknown})
    theirs = sorted({t for t in map(town_of, known) if t})
    which = ""
    if theirs and towns != ["?"] and not set(towns) & set(theirs):
        which = f"; the labels are of {', '.join(towns)}, the manifest of {', '.join(theirs)}"
    raise MapInputError(
        unknown[0].path,
        f"sample {unknown[0].sample_id!r} is not in the manifest {manifest} ({len(unknown)} labelled sample(s) "
        f"are not: the manifest does not match the labels{which})",
    )


def _drop_duplicates(read: list[ReadResult]) -> None:
    """Two files of one folder that claim one sample: the file named after the sample (the labeler's name) is
    kept, the other skipped; when neither is, both are."""
    from scalablemap.labelfolder import safe_name

    groups: dict[tuple[str, str], list[ReadResult]] = {}
    for r in read:
        if r.skipped is None and r.sample_id is not None:
            groups.setdefault((str(Path(r.path).parent), r.sample_id), []).append(r)
    for (_, sid), rs in groups.items():
        if len(rs) < 2:
            continue
        names = [Path(r.path).name for r in rs]
        for r in rs:
            if Path(r.path).stem != safe_name(sid):
                others = ", ".join(n for n in names if n != Path(r.path).name)
                r.frame, r.skipped = None, f"claims sample {sid!r}, as {others} does: not the labeler's file for it"


def settle(read: list[ReadResult], manifest, known: Iterable[str] = ()) -> list[tuple[str, str]]:
    """Refuse labelled samples the manifest lacks (MapInputError naming the file and the towns), resolve
    duplicate files of one folder (marking the losers skipped); returns [(path, why)] of every skipped file."""
    _refuse_unknown([r for r in read if r.skipped is None and not r.in_manifest], manifest, known)
    _drop_duplicates(read)
    return [(r.path, r.skipped) for r in read if r.skipped is not None]


def finish_frames(read: Sequence[ReadResult], manifest, known: Iterable[str] = ()) -> tuple[list[Frame], list]:
    """(frames in drive and time order, [(path, why skipped)]): `settle`d, repeats across folders dropped (the
    first folder wins); MapInputError when no file was readable."""
    read = list(read)
    skipped = settle(read, manifest, known)
    frames: dict[str, Frame] = {}
    for r in read:
        if r.frame is not None:
            frames.setdefault(r.sample_id, r.frame)
    if not frames:
        raise MapInputError("--labels", f"no readable label file: all {len(read)} were skipped ({skipped[0][0]}: "
                            f"{skipped[0][1]})")  # fmt: skip
    return sort_frames(frames.values()), skipped


def load_frames_report(label_dirs: Sequence[Path | str], manifest: Path | str | None = None):
    """(every readable labelled sample of the folders as a Frame, in drive then time (then id) order; the files
    and index lines passed over, [(path, why)]).

    A sample in two folders is kept once (the first folder wins). With a manifest, every labelled sample must be
    one of its lines (else the manifest does not match the labels: refused) and drive ids / timestamps come from
    it."""
    jobs, passed = label_jobs(label_dirs)
    info = read_manifest_info(manifest) if manifest is not None else None
    frames, skipped = finish_frames([read_frame_file(j, info, manifest) for j in jobs], manifest, info or ())
    return frames, passed + skipped


def load_frames(label_dirs: Sequence[Path | str], manifest: Path | str | None = None) -> list[Frame]:
    """The frames of `load_frames_report`, without the list of what was passed over."""
    return load_frames_report(label_dirs, manifest)[0]


def sort_frames(frames: Iterable[Frame]) -> list[Frame]:
    return sorted(frames, key=lambda f: (f.drive_id, f.timestamp if f.timestamp is not None else -1, f.sample_id))


def drives(frames: Sequence[Frame]) -> dict[str, list[int]]:
    """drive_id -> indices of its frames (in order)."""
    out: dict[str, list[int]] = {}
    for i, f in enumerate(frames):
        out.setdefault(f.drive_id, []).append(i)
    return out
