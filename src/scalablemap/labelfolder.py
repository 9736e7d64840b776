"""The label folder that `scalablemap label` writes (either engine) and that eval and the map builder read.

A label folder holds one `<safe_name(sample_id)>.geojson` per finished sample (the service's ego-frame profile,
or RFC 7946 WGS 84 with `--crs wgs84`), `index.jsonl` (one line per finished sample), `failures.jsonl` (the
latest run's failures) and a lock file. This module owns that layout: the reader (every reader in the project,
evaluation and the map builder, goes through it) and the writer's file rules (names, atomic writes, the index,
the lock, the folder's frame), which both labelers use through `scalablemap.labeling`.

One folder holds one frame: `folder_frame` says which, and a labeler refuses to resume a folder in another one.
It also holds one answer contract (`folder_contract`): a labeler refuses to resume a folder written before
answers had one element per query.

Frames: an ego-frame document is in the nuScenes ego frame (x forward, y left, z up, metres, origin at the rear
axle on the ground); a WGS 84 document records its georeference (origin and ego pose) and is converted back to
ego metres by `LabelRecord.decoded()`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import unicodedata
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

INDEX_NAME = "index.jsonl"
FAILURES_NAME = "failures.jsonl"
LOCK_NAME = ".label.lock"
SUFFIX = ".geojson"
TEMP_RE = re.compile(r"^\..+\.tmp$")
EGO, WGS84 = "ego", "wgs84"


class LabelFolderError(ValueError):
    """A label folder (or one file in it) that cannot be read; the message names the path and the problem."""

    def __init__(self, path: Path | str, message: str):
        self.path = str(path)
        self.message = message
        super().__init__(f"{path}: {message}")


def document_frame(doc: Any) -> str:
    """ "wgs84" for a WGS 84 document (`scalablemap.formats.geojson.is_wgs84`), else "ego"."""
    from scalablemap.formats.geojson import is_wgs84

    return WGS84 if is_wgs84(doc) else EGO


@dataclass(frozen=True)
class LabelRecord:
    """One labelled sample: its id, file and parsed GeoJSON document (as written)."""

    sample_id: str
    path: Path
    document: dict

    @property
    def frame(self) -> str:
        return document_frame(self.document)

    @property
    def ego_pose(self) -> dict | None:
        """The sample's ego pose (ego -> global, {"translation", "rotation"}) as the document records it: the
        ego profile's `global_frame.ego_pose`, or a WGS 84 document's `properties.georeference.ego_pose`."""
        doc = self.document
        gf = doc.get("global_frame")
        if isinstance(gf, dict) and isinstance(gf.get("ego_pose"), dict):
            return gf["ego_pose"]
        props = doc.get("properties")
        if isinstance(props, dict) and isinstance(props.get("georeference"), dict):
            pose = props["georeference"].get("ego_pose")
            return pose if isinstance(pose, dict) else None
        return None

    @property
    def origin(self) -> dict | None:
        """A WGS 84 document's map origin ({"lat", "lon", "ellipsoid", ...}), else None."""
        props = self.document.get("properties")
        if isinstance(props, dict) and isinstance(props.get("georeference"), dict):
            o = props["georeference"].get("origin")
            return o if isinstance(o, dict) else None
        return None

    def decoded(self):
        """The elements in ego metres (`scalablemap.formats.geojson.DecodedCollection`); a WGS 84 document is
        converted back with its own georeference (needs the `[geo]` extra). Raises LabelFolderError."""
        from scalablemap.formats.geojson import GeoJSONError, decode_feature_collection

        try:
            return decode_feature_collection(self.document)
        except GeoJSONError as e:
            raise LabelFolderError(self.path, f"not a label document: {e}") from None


def index_entries(folder: Path | str) -> list[dict]:
    """The parseable 'ok' lines of the folder's index.jsonl (a torn or foreign line is skipped), in order."""
    return _ok_lines(Path(folder) / INDEX_NAME)


def index_lines(folder: Path | str) -> tuple[list[dict], list[int]]:
    """(the 'ok' lines of the folder's index.jsonl, the numbers of the lines that are not JSON objects): for a
    reader that names what it ignored. Other statuses (a failure line) are neither."""
    return _ok_lines(Path(folder) / INDEX_NAME, bad=True)


def _ok_lines(path: Path, bad: bool = False):
    out: list[dict] = []
    garbage: list[int] = []
    if path.is_file():
        for n, raw in enumerate(path.read_bytes().splitlines(), 1):
            try:
                doc = json.loads(raw)
            except ValueError:
                doc = None
            if not isinstance(doc, dict):
                if raw.strip():
                    garbage.append(n)
                continue
            if doc.get("status") == "ok" and isinstance(doc.get("sample_id"), str):
                out.append(doc)
    return (out, garbage) if bad else out


def scan_folder(folder: Path | str) -> tuple[list[Path], list[tuple[Path, str]]]:
    """(the finished sample files of a label folder, sorted by name; the entries passed over, with why): a
    symbolic link that leads out of the folder (or nowhere) is never followed. Raises LabelFolderError for a
    path that is not a folder."""
    folder = Path(folder)
    if not folder.exists():
        raise LabelFolderError(folder, "no such label folder")
    if not folder.is_dir():
        raise LabelFolderError(folder, "not a folder (expected a label folder written by `scalablemap label`)")
    root = folder.resolve()
    files, passed = [], []
    for p in sorted(folder.iterdir()):
        if p.suffix != SUFFIX or TEMP_RE.match(p.name):
            continue
        if p.is_symlink():
            target = p.resolve()
            if target.parent != root or not target.is_file():
                passed.append((p, f"a symbolic link out of the folder (to {target}): not followed"))
                continue
        if p.is_file():
            files.append(p)
    return files, passed


def label_files(folder: Path | str) -> list[Path]:
    """The finished sample files of a label folder, sorted by name (never a link out of it, `scan_folder`).
    Raises LabelFolderError for a path that is not a folder."""
    return scan_folder(folder)[0]


def read_record(path: Path, sample_id: str | None = None) -> LabelRecord:
    """One sample file -> LabelRecord; the id is the document's `sample_id`, else `sample_id`, else the stem."""
    try:
        doc = json.loads(path.read_bytes())
    except (OSError, ValueError) as e:
        raise LabelFolderError(path, f"cannot read a GeoJSON document: {e}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("features"), list):
        raise LabelFolderError(path, "not a label document: expected a FeatureCollection with a features list")
    sid = doc.get("sample_id")
    if not isinstance(sid, str) or not sid:
        sid = sample_id or path.stem
    return LabelRecord(sid, path, doc)


def iter_records(folder: Path | str) -> Iterator[LabelRecord]:
    """Every finished sample of the folder, in file-name order (the index names a file's sample when the
    document does not)."""
    by_file = {e.get("file"): e["sample_id"] for e in index_entries(folder)}
    for path in label_files(folder):
        yield read_record(path, by_file.get(path.name))


def read_label_folder(folder: Path | str, *, allow_empty: bool = False) -> list[LabelRecord]:
    """All records of a label folder; an empty one is an error (naming the folder) unless `allow_empty`."""
    records = list(iter_records(folder))
    if not records and not allow_empty:
        raise LabelFolderError(folder, f"no labelled samples (*{SUFFIX}) in this folder; run `scalablemap label`")
    return records


def is_label_folder(path: Path | str) -> bool:
    """True for a folder holding an index.jsonl or at least one sample file."""
    p = Path(path)
    return p.is_dir() and ((p / INDEX_NAME).is_file() or any(q.suffix == SUFFIX for q in p.iterdir()))


# --- the writer's rules: names, atomic files, the index, the lock ---------------------------------------------------
_SAFE_CHARS = re.compile(r"[^A-Za-z0-9._-]+")
_WINDOWS_RESERVED = {
    "CON",
    "PRN",
    "AUX",
    "NUL",
    "CONIN$",
    "CONOUT$",
    *(f"COM{i}" for i in range(10)),
    *(f"LPT{i}" for i in range(10)),
}
_MAX_STEM = 120
_HASH_SEP = "~"  # never produced by the sanitiser, so a name with it always carries a hash


def safe_name(sample_id: str) -> str:
    """A file stem for a sample id that cannot escape the output folder and stays readable.

    Keeps [A-Za-z0-9._-]; accents are dropped; everything else (path separators, '..' runs, control characters,
    spaces, non-ASCII) becomes '_'; no leading '.' or '-', no Windows reserved names, at most 120 characters. When
    this changed the id, or the id has upper-case letters (case-insensitive file systems), `~` + 12 hex digits of
    the id's sha256 are appended, so distinct ids give distinct names (ids that need no change have no '~').
    """
    if not isinstance(sample_id, str) or not sample_id:
        raise ValueError("sample_id must be a non-empty string")
    norm = unicodedata.normalize("NFKD", sample_id)
    norm = "".join(c for c in norm if not unicodedata.combining(c))  # é -> e: keep it readable
    stem = _SAFE_CHARS.sub("_", norm)
    stem = re.sub(r"\.{2,}", "_", stem)  # no '..' anywhere
    stem = stem.lstrip(".-_") or "sample"
    stem = stem.rstrip(". ") or "sample"
    if stem.split(".")[0].upper() in _WINDOWS_RESERVED:
        stem = "_" + stem
    stem = stem[:_MAX_STEM]
    if stem != sample_id or any(c.isupper() for c in sample_id):
        stem += _HASH_SEP + hashlib.sha256(sample_id.encode("utf-8", "surrogatepass")).hexdigest()[:12]
    return stem


def output_path(out_dir: Path, sample_id: str) -> Path:
    """The file of one sample in a label folder: `<safe_name(sample_id)>.geojson`, always directly inside it."""
    p = Path(out_dir) / (safe_name(sample_id) + SUFFIX)
    assert p.parent == Path(out_dir)  # guaranteed by safe_name; cheap belt and braces
    return p


def write_atomic(path: Path, data: bytes, *, fsync_dir: bool = True) -> None:
    """Write `data` to `path` atomically: a temp file in the same folder, fsync, os.replace (, fsync the folder)."""
    tmp = path.parent / f".{path.name}.{os.getpid()}.{os.urandom(4).hex()}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    if fsync_dir and hasattr(os, "O_DIRECTORY"):
        dfd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def remove_temp_files(out_dir: Path) -> int:
    """Delete temp files left by an interrupted run (`.<name>.<pid>.<rand>.tmp`). Returns how many."""
    n = 0
    for entry in os.scandir(out_dir):
        if entry.is_file(follow_symlinks=False) and TEMP_RE.match(entry.name):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(entry.path)
                n += 1
    return n


def load_index(path: Path) -> set[str]:
    """Sample ids with an 'ok' line in the index. A last line without its newline (a crash mid-write) is cut off
    the file first; other unparseable lines are ignored."""
    path = Path(path)
    if not path.exists():
        return set()
    with path.open("rb+") as f:
        data = f.read()
        if data and not data.endswith(b"\n"):
            cut = data.rfind(b"\n") + 1
            f.truncate(cut)
    return {e["sample_id"] for e in _ok_lines(path)}


@contextlib.contextmanager
def folder_lock(out_dir: Path):
    """An exclusive lock on a label folder for one run (released by the OS even on SIGKILL); LabelFolderError
    when another process holds it."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows: no lock
        yield
        return
    f = (Path(out_dir) / LOCK_NAME).open("a")
    try:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise LabelFolderError(out_dir, f"is being labelled by another process (lock {LOCK_NAME})") from None
        yield
    finally:
        f.close()


# --- one frame per folder ---------------------------------------------------------------------------------------
FRAME_WORDS = {EGO: "the ego frame (x forward, y left, metres)", WGS84: "WGS 84 [lon, lat] degrees"}


def folder_frame(folder: Path | str) -> str | None:
    """The frame of a label folder's finished samples: "ego" or "wgs84", None when it has none, "mixed" when its
    index (the `crs` of its lines) or its first file says both. A sample file without an index line (a crash)
    counts through its document."""
    folder = Path(folder)
    if not folder.is_dir():
        return None
    frames = {e["crs"] for e in index_entries(folder) if e.get("crs") in (EGO, WGS84)}
    files = label_files(folder)
    if files:
        with contextlib.suppress(LabelFolderError):
            frames.add(read_record(files[0]).frame)
    if not frames:
        return None
    return frames.pop() if len(frames) == 1 else "mixed"


def folder_origin(folder: Path | str) -> tuple[float, float] | None:
    """(lat, lon) of the map origin of a WGS 84 folder's first sample file, None when it has none."""
    files = label_files(folder)
    if not files:
        return None
    try:
        o = read_record(files[0]).origin
        return (float(o["lat"]), float(o["lon"])) if o else None
    except (LabelFolderError, KeyError, TypeError, ValueError):
        return None


def folder_contract(folder: Path | str) -> int | None:
    """The answer contract (`scalablemap.formats.geojson.answer_contract`) of a label folder's first sample
    file: 1 for labels written before answers had one element per query, None when the folder has none."""
    from scalablemap.formats.geojson import answer_contract

    files = label_files(folder)
    if not files:
        return None
    try:
        return answer_contract(read_record(files[0]).document)
    except LabelFolderError:
        return None


def clear_folder(folder: Path | str) -> int:
    """Remove what a labeler wrote in `folder` (its sample files, index, failures and temp files; nothing else,
    the lock stays). Returns how many sample files were removed."""
    folder = Path(folder)
    files = label_files(folder)
    for p in files:
        p.unlink()
    for name in (INDEX_NAME, FAILURES_NAME):
        with contextlib.suppress(FileNotFoundError):
            (folder / name).unlink()
    remove_temp_files(folder)
    return len(files)


__all__ = [
    "EGO",
    "FAILURES_NAME",
    "FRAME_WORDS",
    "INDEX_NAME",
    "LOCK_NAME",
    "SUFFIX",
    "TEMP_RE",
    "WGS84",
    "LabelFolderError",
    "LabelRecord",
    "clear_folder",
    "document_frame",
    "folder_contract",
    "folder_frame",
    "folder_lock",
    "folder_origin",
    "index_entries",
    "index_lines",
    "is_label_folder",
    "iter_records",
    "label_files",
    "load_index",
    "output_path",
    "read_label_folder",
    "read_record",
    "remove_temp_files",
    "safe_name",
    "scan_folder",
    "write_atomic",
]
